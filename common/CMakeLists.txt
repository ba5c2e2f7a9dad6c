# What the server and its clients both need and neither owns: reading the small files an
# operator hands them (common/small_file.h) and checking PEM files (common/pem.h). absl only;
# no gRPC, no model.
add_library(diffclone_common STATIC small_file.cc pem.cc)
target_include_directories(diffclone_common PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(diffclone_common PUBLIC absl::status absl::statusor absl::strings)
