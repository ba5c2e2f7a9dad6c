# Camera sources for diffclone_robot (OpenCV VideoCapture and image folders) and the image
# helpers it sends observations with. Only OpenCV and abseil (with common/'s status macros): the
# robot links nothing else.
add_library(diffclone_camera STATIC camera_source.cc camera_spec.cc image_codec.cc)
target_include_directories(diffclone_camera PUBLIC ${PROJECT_SOURCE_DIR})
target_include_directories(diffclone_camera SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(diffclone_camera
  PUBLIC opencv_core opencv_imgproc opencv_imgcodecs opencv_videoio absl::status absl::statusor
         absl::strings Threads::Threads
  PRIVATE diffclone_common)
