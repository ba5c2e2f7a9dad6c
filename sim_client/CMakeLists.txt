# The MuJoCo Panda pouring simulation: the environment, its renderer, the scripted expert.
# Knows nothing of the server but proto/ and client/.
add_library(diffclone_sim_core STATIC pour_env.cc renderer.cc arm_ik.cc pour_expert.cc episode.cc)
target_include_directories(diffclone_sim_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_sim_core PUBLIC mujoco::mujoco absl::status absl::statusor
                      absl::strings Eigen3::Eigen PRIVATE diffclone_common ${CMAKE_DL_LIBS})
target_compile_definitions(diffclone_sim_core PRIVATE
                           DIFFCLONE_SIM_ASSETS="${CMAKE_CURRENT_SOURCE_DIR}/assets")

# Recording, evaluation and the closed loop through the server (client/'s library). MotionStats
# reads the Franka limits from client/robot/safety_filter.h, constants only: nothing to link.
add_library(diffclone_sim_tools STATIC server_driver.cc demo_recorder.cc
            eval_report.cc motion_stats.cc rollout_video.cc)
target_link_libraries(diffclone_sim_tools PUBLIC diffclone_sim_core diffclone_client_lib
                      nlohmann_json::nlohmann_json opencv_core opencv_imgproc opencv_imgcodecs
                      opencv_videoio PRIVATE diffclone_common)
target_include_directories(diffclone_sim_tools SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})

# The simulated Panda as a RobotBridge service, for diffclone_robot.
add_library(diffclone_sim_bridge STATIC sim_robot_bridge.cc)
target_link_libraries(diffclone_sim_bridge PUBLIC diffclone_sim_core diffclone_proto
                      PRIVATE diffclone_camera diffclone_common absl::str_format)

# The fleet harness: N simulated robots in real time, each driven as diffclone_robot drives one
# (client/'s ChunkExecutor and client/robot/'s SafetyFilter).
add_library(diffclone_sim_fleet STATIC fleet.cc)
target_link_libraries(diffclone_sim_fleet PUBLIC diffclone_sim_tools diffclone_robot_core
                      nlohmann_json::nlohmann_json
                      PRIVATE diffclone_robot_safety_flags diffclone_common absl::str_format
                      Threads::Threads)

add_executable(diffclone_sim diffclone_sim.cc)
target_link_libraries(diffclone_sim PRIVATE diffclone_sim_tools diffclone_sim_bridge
                      diffclone_sim_fleet diffclone_robot_safety_flags diffclone_common
                      absl::flags absl::flags_parse absl::flags_usage absl::time)
