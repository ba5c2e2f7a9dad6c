# What several parts need and none owns: reading and writing whole files (common/file.h), the
# small files an operator hands the server and its clients (common/small_file.h), NumPy .npy
# files (common/npy.h), checking PEM files (common/pem.h), DC_RETURN_IF_ERROR and
# DC_ASSIGN_OR_RETURN (common/status_macros.h) and the image limits (common/image_limits.h).
# absl only; no gRPC, no model.
add_library(diffclone_common STATIC file.cc small_file.cc npy.cc pem.cc)
target_include_directories(diffclone_common PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_common PUBLIC absl::status absl::statusor absl::strings)
