# The inference core: tensors, layers, encoder, U-Net, schedulers, weights format. No gRPC here.
file(GLOB DIFFCLONE_MODEL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
add_library(diffclone_model STATIC ${DIFFCLONE_MODEL_SOURCES})
# The AVX-512 kernels alone are built for AVX-512; gemm.cc calls them only on CPUs that have it.
set_source_files_properties(${CMAKE_CURRENT_SOURCE_DIR}/gemm_avx512.cc PROPERTIES
                            COMPILE_OPTIONS "-mavx512f;-mavx512bw;-mavx512vl;-mavx512dq")
target_include_directories(diffclone_model PUBLIC ${PROJECT_SOURCE_DIR})
# OpenCV: decoding (imdecode) and colour conversion only. Not ${OpenCV_LIBS}, whose video I/O
# would otherwise reach the server's link line, and its image, wherever --as-needed is off.
target_link_libraries(diffclone_model
  PUBLIC Eigen3::Eigen absl::status absl::statusor absl::strings absl::str_format absl::span
         opencv_core opencv_imgproc opencv_imgcodecs nlohmann_json::nlohmann_json Threads::Threads
  PRIVATE diffclone_common ZLIB::ZLIB)
target_include_directories(diffclone_model SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
if(dnnl_FOUND)
  target_compile_definitions(diffclone_model PRIVATE DIFFCLONE_HAVE_DNNL)
  target_link_libraries(diffclone_model PRIVATE DNNL::dnnl ${OpenMP_CXX_LIBRARIES})
endif()

add_executable(diffclone_infer tools/diffclone_infer.cc)
target_link_libraries(diffclone_infer PRIVATE diffclone_model absl::flags absl::flags_parse
                      absl::flags_usage)
