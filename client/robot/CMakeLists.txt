# The thin hardware client: diffclone_robot. It links only the client library, gRPC and
# OpenCV's video I/O (through client/camera), nothing of the server or the simulation.
add_library(diffclone_robot_core STATIC safety_filter.cc bridge_client.cc session_log.cc
            robot_loop.cc replay.cc)
target_include_directories(diffclone_robot_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_robot_core PUBLIC diffclone_client_lib diffclone_camera
                      diffclone_dataset nlohmann_json::nlohmann_json absl::status absl::statusor
                      absl::strings absl::str_format absl::time
                      PRIVATE diffclone_common Threads::Threads)

# The safety filter's flags, shared with diffclone_sim's fleet harness.
add_library(diffclone_robot_safety_flags STATIC safety_flags.cc)
target_link_libraries(diffclone_robot_safety_flags PUBLIC diffclone_robot_core absl::flags
                      absl::statusor absl::strings)

add_executable(diffclone_robot diffclone_robot.cc)
target_link_libraries(diffclone_robot PRIVATE diffclone_robot_core diffclone_robot_safety_flags
                      diffclone_client_connection_flags
                      diffclone_common absl::flags absl::flags_parse
                      absl::flags_usage)
