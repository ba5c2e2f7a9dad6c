#include "client/camera/image_codec.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "client/camera/cv_image.h"
#include "common/status_macros.h"

namespace diffclone::camera {

namespace internal {

absl::StatusOr<RgbFrame> RgbFromCv(const cv::Mat& image) {
  if (image.empty()) return absl::InvalidArgumentError("empty image");
  int code = 0;
  switch (image.type()) {
    case CV_8UC1:
      code = cv::COLOR_GRAY2RGB;
      break;
    case CV_8UC3:
      code = cv::COLOR_BGR2RGB;
      break;
    case CV_8UC4:
      code = cv::COLOR_BGRA2RGB;
      break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("unsupported image type ", image.type(),
                                                     " (want 8-bit, 1, 3 or 4 channels)"));
  }
  RgbFrame frame;
  frame.width = image.cols;
  frame.height = image.rows;
  frame.rgb.resize(static_cast<size_t>(image.cols) * image.rows * 3);
  // cvtColor keeps a destination of the right size and type, so it writes into the frame.
  cv::Mat out(image.rows, image.cols, CV_8UC3, frame.rgb.data());
  cv::cvtColor(image, out, code);
  if (out.data != frame.rgb.data()) return absl::InternalError("cvtColor reallocated its output");
  return frame;
}

}  // namespace internal

absl::Status ValidateRgb(const RgbView& image) {
  if (image.width < 1 || image.height < 1 || image.width > kMaxImageSide ||
      image.height > kMaxImageSide) {
    return absl::InvalidArgumentError(absl::StrCat("image size ", image.width, "x", image.height,
                                                   " out of range (1..", kMaxImageSide, ")"));
  }
  const uint64_t want = uint64_t{3} * static_cast<uint64_t>(image.width) * image.height;
  if (image.rgb.size() != want) {
    return absl::InvalidArgumentError(absl::StrCat("a ", image.width, "x", image.height,
                                                   " RGB8 image has ", want, " bytes, got ",
                                                   image.rgb.size()));
  }
  return absl::OkStatus();
}

absl::StatusOr<RgbFrame> FromRaw(int width, int height, std::string_view rgb) {
  const auto* bytes = reinterpret_cast<const uint8_t*>(rgb.data());
  DC_RETURN_IF_ERROR(ValidateRgb({width, height, {bytes, rgb.size()}}));
  return RgbFrame{width, height, std::vector<uint8_t>(bytes, bytes + rgb.size())};
}

absl::StatusOr<RgbFrame> DecodeImage(std::string_view bytes) {
  if (bytes.empty()) return absl::InvalidArgumentError("empty image bytes");
  try {
    const cv::Mat buffer(1, static_cast<int>(bytes.size()), CV_8UC1,
                         const_cast<char*>(bytes.data()));
    const cv::Mat bgr = cv::imdecode(buffer, cv::IMREAD_COLOR | cv::IMREAD_IGNORE_ORIENTATION);
    if (bgr.empty()) {
      return absl::InvalidArgumentError(absl::StrCat("image bytes do not decode (", bytes.size(),
                                                     " bytes; want JPEG, PNG or BMP)"));
    }
    if (bgr.cols > kMaxImageSide || bgr.rows > kMaxImageSide) {
      return absl::InvalidArgumentError(
          absl::StrCat("decoded image is ", bgr.cols, "x", bgr.rows, ", over ", kMaxImageSide));
    }
    return internal::RgbFromCv(bgr);
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(
        absl::StrCat("image bytes do not decode (", bytes.size(), " bytes): ", e.what()));
  }
}

namespace {

// The size with short side `short_side`, the long side rounded (aspect kept).
cv::Size ShortSideSize(int width, int height, int short_side) {
  const int short_now = std::min(width, height);
  const double scale = static_cast<double>(short_side) / short_now;
  const auto scaled = [&](int side) {
    return side == short_now ? short_side
                             : std::max(1, static_cast<int>(std::lround(side * scale)));
  };
  return cv::Size(scaled(width), scaled(height));
}

// The short side in range, and the scaled image's long side too (checked before resizing, so a
// huge upscale is refused rather than allocated).
absl::Status CheckShortSide(const RgbView& image, int short_side) {
  if (short_side < 1 || short_side > kMaxImageSide) {
    return absl::InvalidArgumentError(
        absl::StrCat("short side ", short_side, " out of range (1..", kMaxImageSide, ")"));
  }
  const double long_side = static_cast<double>(std::max(image.width, image.height)) * short_side /
                           std::min(image.width, image.height);
  if (long_side > kMaxImageSide) {
    return absl::InvalidArgumentError(absl::StrCat("short side ", short_side, " makes a ",
                                                   image.width, "x", image.height,
                                                   " image's long side over ", kMaxImageSide));
  }
  return absl::OkStatus();
}

// `image` (validated) scaled by ShortSideSize; the view itself when it already has that size.
cv::Mat ResizeMat(const RgbView& image, int short_side) {
  const cv::Mat src = internal::WrapRgb(image);
  const cv::Size size = ShortSideSize(image.width, image.height, short_side);
  if (size.width == image.width && size.height == image.height) return src;
  cv::Mat out;
  cv::resize(src, out, size, 0, 0,
             short_side < std::min(image.width, image.height) ? cv::INTER_AREA : cv::INTER_LINEAR);
  return out;
}

}  // namespace

absl::StatusOr<RgbFrame> ResizeShortSide(const RgbView& image, int short_side) {
  DC_RETURN_IF_ERROR(ValidateRgb(image));
  DC_RETURN_IF_ERROR(CheckShortSide(image, short_side));
  try {
    const cv::Mat out = ResizeMat(image, short_side);
    RgbFrame frame{out.cols, out.rows, {}};
    frame.rgb.assign(out.datastart, out.dataend);  // Continuous: fresh or the view's own.
    return frame;
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("resize failed: ", e.what()));
  }
}

absl::StatusOr<std::string> EncodeJpeg(const RgbView& image, int quality, int short_side) {
  DC_RETURN_IF_ERROR(ValidateRgb(image));
  if (quality < 1 || quality > 100) {
    return absl::InvalidArgumentError(absl::StrCat("JPEG quality ", quality, " not in 1..100"));
  }
  if (short_side != 0) {
    DC_RETURN_IF_ERROR(CheckShortSide(image, short_side));
  }
  try {
    const cv::Mat rgb = short_side > 0 ? ResizeMat(image, short_side) : internal::WrapRgb(image);
    cv::Mat bgr;
    cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
    std::vector<uint8_t> jpeg;
    if (!cv::imencode(".jpg", bgr, jpeg, {cv::IMWRITE_JPEG_QUALITY, quality})) {
      return absl::InternalError("JPEG encoder failed");
    }
    return std::string(jpeg.begin(), jpeg.end());
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("JPEG encoding failed: ", e.what()));
  }
}

}  // namespace diffclone::camera
