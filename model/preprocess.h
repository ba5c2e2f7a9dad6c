// Image decoding and the encoder's input preprocessing, reproducing what DiffClone's encoder was
// trained with (docs: diffclone-model.md, "Image preprocessing"): PIL decode, torchvision
// Resize(256) with PIL BILINEAR, CenterCrop(224), ToTensor, Normalize(mean, std).
//
// The resize reproduces Pillow 9.4's 8-bit resampler exactly: a triangle filter whose support
// grows with the downscale factor (antialiasing), coefficients normalized per output pixel and
// quantized to 22-bit fixed point, a horizontal pass into a uint8 intermediate, then a vertical
// pass, each rounded and clipped as Pillow does.
#ifndef DIFFCLONE_MODEL_PREPROCESS_H_
#define DIFFCLONE_MODEL_PREPROCESS_H_

#include <cstdint>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "common/image_limits.h"
#include "model/model_config.h"

namespace diffclone {

// An 8-bit RGB image, interleaved (HWC), rows packed: data.size() == width * height * 3.
struct RgbImage {
  int width = 0;
  int height = 0;
  std::vector<uint8_t> data;
};

// A borrowed 8-bit RGB image (raw RGB8 frames from a camera or a request). `stride` is the
// distance between rows in bytes; 0 means packed (width * 3).
struct RgbImageView {
  const uint8_t* data = nullptr;
  int width = 0;
  int height = 0;
  int stride = 0;

  RgbImageView() = default;
  RgbImageView(const uint8_t* d, int w, int h, int s = 0)
      : data(d), width(w), height(h), stride(s) {}
  // Implicit: every function taking a view also takes an RgbImage.
  RgbImageView(const RgbImage& image)  // NOLINT(google-explicit-constructor)
      : data(image.data.data()), width(image.width), height(image.height), stride(0) {}
  int row_bytes() const { return stride > 0 ? stride : width * 3; }
  const uint8_t* row(int y) const { return data + static_cast<int64_t>(y) * row_bytes(); }
};

// Width and height read from a JPEG or PNG header without decoding the pixels.
struct ImageHeader {
  enum class Format { kJpeg, kPng };
  Format format = Format::kJpeg;
  int width = 0;
  int height = 0;
};
absl::StatusOr<ImageHeader> ProbeImage(std::string_view encoded_bytes);

// Decodes a JPEG or PNG (anything else is refused) into RGB with libjpeg-turbo and libpng
// (model/image_decode.h has the details). Grayscale becomes three equal channels, palettes are
// expanded, alpha is dropped (as PIL's convert("RGB")), EXIF orientation is ignored (as PIL's
// Image.open), CMYK JPEGs are converted as PIL does, 16-bit PNGs keep their high byte. The size
// is read from the header first and refused when it exceeds `max_pixels` or kMaxImageSide, so a
// hostile header cannot make the decoder allocate gigabytes. Truncated or corrupt data gives
// an InvalidArgument error that says which, never a crash.
absl::StatusOr<RgbImage> DecodeImage(std::string_view encoded_bytes,
                                     int64_t max_pixels = kDefaultMaxImagePixels);

// Checks a view: non-null data, sides in [1, kMaxImageSide], stride >= width * 3.
absl::Status ValidateImage(const RgbImageView& image);

// PIL's Image.resize((out_width, out_height), Image.BILINEAR) on an RGB image (Pillow 9.4).
absl::StatusOr<RgbImage> ResizeBilinearPil(const RgbImageView& image, int out_width,
                                           int out_height);

struct Size2 {
  int width = 0;
  int height = 0;
};
// torchvision 0.14 Resize(size) with an int size: the short side becomes `size`, the long side
// int(size * long / short) (truncated); a square stays square.
Size2 TorchvisionResizeSize(int width, int height, int size);

// torchvision CenterCrop offsets: int(round((in - crop) / 2.0)) with Python's round (half to
// even). When crop > in, torchvision zero-pads first by (crop - in) // 2 on the leading side:
// the offset is then -((crop - in) / 2), and pixels outside the image read as 0.
int CenterCropOffset(int in_size, int crop_size);

// Resize(config.resize) + CenterCrop(config.crop) + ToTensor: writes 3 x crop x crop floats in
// [0, 1] (CHW, RGB), value = uint8 / 255 in float32.
absl::Status PreprocessUnnormalized(const RgbImageView& image, const EncoderConfig& config,
                                    float* chw_out);

// As PreprocessUnnormalized, then Normalize: (x - mean[c]) / std[c] in float32. `chw_out` holds
// 3 x config.crop x config.crop floats: the encoder's input.
absl::Status Preprocess(const RgbImageView& image, const EncoderConfig& config, float* chw_out);

// Normalize in place, as torchvision's Normalize: (x - mean[c]) / std[c], float32.
void NormalizeChw(const EncoderConfig& config, int height, int width, float* chw);

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_PREPROCESS_H_
