add_executable(model_bench model_bench.cc)
target_link_libraries(model_bench PRIVATE diffclone_model diffclone_common absl::flags
                      absl::flags_parse absl::flags_usage)

add_executable(sim_bench sim_bench.cc)
target_link_libraries(sim_bench PRIVATE diffclone_sim_core absl::flags absl::flags_parse
                      absl::flags_usage)
