# Clients of the policy server: they share only proto/ and this folder.

# PolicyClient: action chunks from the server for robot clients (simulation, hardware).
add_library(diffclone_client_lib STATIC policy_client.cc control_stream.cc chunk_executor.cc tls.cc
            connection.cc)
target_include_directories(diffclone_client_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_client_lib
  PUBLIC diffclone_proto absl::status absl::statusor absl::strings absl::time
  PRIVATE diffclone_common Threads::Threads)

# The connection flags (TLS, --token_file, --load_balancing) the command-line clients share.
add_library(diffclone_client_connection_flags STATIC connection_flags.cc)
target_link_libraries(diffclone_client_connection_flags PUBLIC diffclone_client_lib absl::flags)

add_executable(diffclone_client cli/diffclone_client.cc)
target_link_libraries(diffclone_client PRIVATE diffclone_client_lib diffclone_client_connection_flags diffclone_proto
                      diffclone_common
                      nlohmann_json::nlohmann_json absl::flags absl::flags_parse absl::flags_usage
                      absl::strings absl::time absl::status)

add_subdirectory(loadgen)
add_subdirectory(dataset)
add_subdirectory(camera)
add_subdirectory(robot)
