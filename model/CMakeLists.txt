# The inference core: tensors, layers, encoder, U-Net, schedulers, weights format. No gRPC here.
file(GLOB DIFFCLONE_MODEL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(diffclone_model STATIC ${DIFFCLONE_MODEL_SOURCES})
# The AVX-512 kernels alone are built for AVX-512; gemm.cc calls them only on CPUs that have it.
set_source_files_properties(${CMAKE_CURRENT_SOURCE_DIR}/gemm_avx512.cc PROPERTIES
                            COMPILE_OPTIONS "-mavx512f;-mavx512bw;-mavx512vl;-mavx512dq")
target_include_directories(diffclone_model PUBLIC ${PROJECT_SOURCE_DIR})
# Image decoding (model/image_decode.cc): libjpeg-turbo and libpng, what PIL decodes with. No
# OpenCV: its Debian packages bring Mesa, LLVM and GDAL into the server's image (docs/deploy.md).
find_package(JPEG REQUIRED)
find_package(PNG REQUIRED)
target_link_libraries(diffclone_model
  PUBLIC Eigen3::Eigen absl::status absl::statusor absl::strings absl::str_format absl::span
         nlohmann_json::nlohmann_json Threads::Threads
  PRIVATE diffclone_common ZLIB::ZLIB JPEG::JPEG PNG::PNG)
if(dnnl_FOUND)
  target_compile_definitions(diffclone_model PRIVATE DIFFCLONE_HAVE_DNNL)
  target_link_libraries(diffclone_model PRIVATE DNNL::dnnl ${OpenMP_CXX_LIBRARIES})
endif()

add_executable(diffclone_infer tools/diffclone_infer.cc)
target_link_libraries(diffclone_infer PRIVATE diffclone_model diffclone_common absl::flags
                      absl::flags_parse absl::flags_usage)
