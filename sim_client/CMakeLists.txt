# The MuJoCo Panda pouring simulation: the environment now; the expert, the recorder and the
# closed-loop client through the server follow (issue 4). Knows nothing of the server but
# proto/ and client/.
add_library(diffclone_sim STATIC pour_env.cc renderer.cc)
target_include_directories(diffclone_sim PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_sim PUBLIC mujoco::mujoco absl::status absl::statusor
                      absl::strings PRIVATE ${CMAKE_DL_LIBS})
target_compile_definitions(diffclone_sim PRIVATE
                           DIFFCLONE_SIM_ASSETS="${CMAKE_CURRENT_SOURCE_DIR}/assets")
