// Images as the hardware client handles them: an owned RGB8 frame, raw frames checked for size,
// JPEG/PNG decoding (frames from a robot bridge) and JPEG encoding with an optional downscale
// (observations to the policy server, to cut bandwidth).
//
// Pixels are RGB, 3 bytes per pixel, rows top to bottom, no padding: the layout PolicyClient's
// RgbImageView sends raw and sim::Frame uses, so frames pass between them without copies.
// OpenCV (BGR inside) stays out of this header.
#ifndef DIFFCLONE_CLIENT_CAMERA_IMAGE_CODEC_H_
#define DIFFCLONE_CLIENT_CAMERA_IMAGE_CODEC_H_

#include <cstdint>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "common/image_limits.h"

namespace diffclone::camera {

// Sides are checked against kMaxImageSide (common/image_limits.h), as the model's are.

// A borrowed RGB8 image: rgb.size() == width * height * 3.
struct RgbView {
  int width = 0;
  int height = 0;
  std::span<const uint8_t> rgb{};
};

// An owned RGB8 image.
struct RgbFrame {
  int width = 0;
  int height = 0;
  std::vector<uint8_t> rgb{};  // height * width * 3 bytes.

  RgbView view() const { return {width, height, rgb}; }
  bool empty() const { return rgb.empty(); }
  // The pixel at (x, y), channel c (0 R, 1 G, 2 B); no bounds check beyond the vector's.
  uint8_t at(int x, int y, int c) const {
    return rgb[(static_cast<size_t>(y) * width + x) * 3 + c];
  }
};

// INVALID_ARGUMENT unless both sides are in [1, kMaxImageSide] and rgb holds exactly
// width * height * 3 bytes.
absl::Status ValidateRgb(const RgbView& image);

// A raw RGB8 frame (a bridge's image_width x image_height bytes), copied after ValidateRgb.
absl::StatusOr<RgbFrame> FromRaw(int width, int height, std::string_view rgb);

// JPEG, PNG or BMP bytes (anything OpenCV's imdecode reads) to RGB8. Grayscale becomes three
// equal channels, alpha is dropped and EXIF orientation ignored, as PIL (the training data's
// decoder) does. INVALID_ARGUMENT when the bytes are empty or do not decode: the robot skips
// such a frame.
absl::StatusOr<RgbFrame> DecodeImage(std::string_view bytes);

// The image scaled so that its short side is `short_side`, aspect kept (the long side rounded
// to the nearest pixel). INTER_AREA when shrinking (plain bilinear aliases on big downscales),
// bilinear when enlarging; an image already that size is copied unchanged.
absl::StatusOr<RgbFrame> ResizeShortSide(const RgbView& image, int short_side);

// Baseline JPEG of `image` at `quality` (1..100). With short_side > 0 the image is first scaled
// as ResizeShortSide does: the server resizes to the model's input anyway, so sending more
// pixels than that only costs bandwidth.
absl::StatusOr<std::string> EncodeJpeg(const RgbView& image, int quality = 90, int short_side = 0);

}  // namespace diffclone::camera

#endif  // DIFFCLONE_CLIENT_CAMERA_IMAGE_CODEC_H_
