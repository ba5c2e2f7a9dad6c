# Clients of the policy server: they share only proto/ and this folder.
add_executable(diffclone_client cli/diffclone_client.cc)
target_link_libraries(diffclone_client PRIVATE diffclone_proto nlohmann_json::nlohmann_json
                      absl::flags absl::flags_parse absl::flags_usage absl::strings absl::time
                      absl::status)

add_subdirectory(loadgen)
