# What several parts need and none owns: reading the small files an operator hands the server
# and its clients (common/small_file.h), checking PEM files (common/pem.h),
# DC_RETURN_IF_ERROR (common/status_macros.h) and the image limits (common/image_limits.h).
# absl only; no gRPC, no model.
add_library(diffclone_common STATIC small_file.cc pem.cc)
target_include_directories(diffclone_common PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_common PUBLIC absl::status absl::statusor absl::strings)
