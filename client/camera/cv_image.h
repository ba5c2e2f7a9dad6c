// Between OpenCV's images and RgbFrame, for this library's own sources (the public headers
// keep OpenCV out).
#ifndef DIFFCLONE_CLIENT_CAMERA_CV_IMAGE_H_
#define DIFFCLONE_CLIENT_CAMERA_CV_IMAGE_H_

#include <opencv2/core.hpp>

#include "absl/status/statusor.h"
#include "client/camera/image_codec.h"

namespace diffclone::camera::internal {

// An 8-bit grey, BGR or BGRA Mat (what imdecode and VideoCapture give) to a packed RGB frame,
// converted straight into the frame's buffer. May throw cv::Exception.
absl::StatusOr<RgbFrame> RgbFromCv(const cv::Mat& image);

// A CV_8UC3 header over a validated view's bytes: no copy, and not to be written through.
inline cv::Mat WrapRgb(const RgbView& image) {
  return cv::Mat(image.height, image.width, CV_8UC3, const_cast<uint8_t*>(image.rgb.data()));
}

}  // namespace diffclone::camera::internal

#endif  // DIFFCLONE_CLIENT_CAMERA_CV_IMAGE_H_
