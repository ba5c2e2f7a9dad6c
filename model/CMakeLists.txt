# The inference core: tensors, layers, encoder, U-Net, schedulers, weights format. No gRPC here.
file(GLOB DIFFCLONE_MODEL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(diffclone_model STATIC ${DIFFCLONE_MODEL_SOURCES})
target_include_directories(diffclone_model PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_model
  PUBLIC Eigen3::Eigen absl::status absl::statusor absl::strings absl::str_format absl::span
         ${OpenCV_LIBS} nlohmann_json::nlohmann_json Threads::Threads
  PRIVATE ZLIB::ZLIB)
target_include_directories(diffclone_model SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})

add_executable(diffclone_infer tools/diffclone_infer.cc)
target_link_libraries(diffclone_infer PRIVATE diffclone_model absl::flags absl::flags_parse
                      absl::flags_usage)
