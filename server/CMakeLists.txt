# The policy server: gRPC service, dynamic batcher, metrics. Knows the model library and the
# API, nothing of MuJoCo or of clients.
# The server's metrics (prometheus-cpp's core: the registry and the text format) and their
# HTTP endpoint (cpp-httplib; metrics_http.h says why not prometheus-cpp's pull library).
add_library(diffclone_metrics STATIC server_metrics.cc metrics_http.cc)
target_include_directories(diffclone_metrics PUBLIC ${PROJECT_SOURCE_DIR})
# httplib is public for its compile definitions (CPPHTTPLIB_OPENSSL_SUPPORT, ...): they change
# its class layouts, so code that uses httplib next to this library (the tests' client) must
# see the same ones as libcpp-httplib was built with.
target_link_libraries(diffclone_metrics PUBLIC absl::status absl::statusor absl::strings
                      prometheus-cpp::core PkgConfig::HTTPLIB PRIVATE Threads::Threads)

# OpenSSL (gRPC's own TLS library) checks the server's certificate and key at startup, and
# hashes the bearer tokens (auth.cc).
find_package(OpenSSL REQUIRED COMPONENTS Crypto)
add_library(diffclone_server_core STATIC
  auth.cc batcher.cc model_registry.cc policy_server.cc policy_service.cc proto_conversions.cc
  step_batching.cc step_planner.cc tls_credentials.cc wire_messages.cc)
target_include_directories(diffclone_server_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_server_core
  PUBLIC diffclone_model diffclone_proto diffclone_metrics gRPC::grpc++ absl::time
  PRIVATE diffclone_common gRPC::grpc++_reflection OpenSSL::Crypto)

add_executable(diffclone_server diffclone_server.cc)
target_link_libraries(diffclone_server PRIVATE diffclone_server_core absl::flags absl::flags_parse
                      absl::flags_usage)
