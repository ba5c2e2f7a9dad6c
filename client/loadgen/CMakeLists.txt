# diffclone_loadgen: a ghz-compatible load generator for the Policy service. The core (stats,
# ghz-format report, request building, the runner) is a library so tests can run load
# in-process against a real server.
add_library(diffclone_loadgen_core STATIC
  flag_check.cc
  ghz_report.cc
  load_runner.cc
  load_stats.cc
  request_builder.cc)
target_include_directories(diffclone_loadgen_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_loadgen_core
  PUBLIC diffclone_proto gRPC::grpc++ absl::status absl::statusor absl::strings
         absl::str_format absl::span absl::time nlohmann_json::nlohmann_json Threads::Threads
  PRIVATE diffclone_common absl::flags absl::flags_reflection absl::flat_hash_set)

add_executable(diffclone_loadgen diffclone_loadgen.cc)
# The client library for TLS, the token file and load balancing, with the command-line
# clients' shared flags (client/connection_flags.h).
target_link_libraries(diffclone_loadgen PRIVATE diffclone_loadgen_core diffclone_client_lib
                      diffclone_client_connection_flags diffclone_common absl::flags
                      absl::flags_parse absl::flags_usage)
