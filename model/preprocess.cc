#include "model/preprocess.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "common/status_macros.h"
#include "model/image_decode.h"

namespace diffclone {
namespace {

// ---------------------------------------------------------------------------------------------
// Header probing.

uint32_t ReadBe16(const unsigned char* p) { return (uint32_t{p[0]} << 8) | p[1]; }
uint32_t ReadBe32(const unsigned char* p) {
  return (uint32_t{p[0]} << 24) | (uint32_t{p[1]} << 16) | (uint32_t{p[2]} << 8) | p[3];
}

constexpr unsigned char kPngSignature[8] = {0x89, 'P', 'N', 'G', 0x0D, 0x0A, 0x1A, 0x0A};

absl::StatusOr<ImageHeader> ProbePng(const unsigned char* p, size_t n) {
  // Signature, then the IHDR chunk: length (13), "IHDR", width, height, ...
  if (n < 8 + 8 + 13) {
    return absl::InvalidArgumentError(
        absl::StrCat("PNG data truncated: ", n, " bytes, shorter than the signature and IHDR"));
  }
  if (ReadBe32(p + 8) != 13 || std::memcmp(p + 12, "IHDR", 4) != 0) {
    return absl::InvalidArgumentError("corrupt PNG: the first chunk is not a 13-byte IHDR");
  }
  const uint32_t w = ReadBe32(p + 16);
  const uint32_t h = ReadBe32(p + 20);
  if (w == 0 || h == 0 || w > 0x7fffffffu || h > 0x7fffffffu) {
    return absl::InvalidArgumentError(absl::StrCat("corrupt PNG: invalid size ", w, "x", h));
  }
  ImageHeader header;
  header.format = ImageHeader::Format::kPng;
  header.width = static_cast<int>(w);
  header.height = static_cast<int>(h);
  return header;
}

absl::StatusOr<ImageHeader> ProbeJpeg(const unsigned char* p, size_t n) {
  size_t i = 2;  // After SOI.
  while (true) {
    // Markers: one or more 0xFF, then the marker code.
    if (i >= n || p[i] != 0xFF) {
      return absl::InvalidArgumentError(absl::StrCat("corrupt JPEG: expected a marker at byte ", i,
                                                     " before any frame header (SOF)"));
    }
    while (i < n && p[i] == 0xFF) ++i;
    if (i >= n) break;
    const unsigned char marker = p[i++];
    if (marker == 0x01 || (marker >= 0xD0 && marker <= 0xD8)) continue;  // No length field.
    if (marker == 0xD9 || marker == 0xDA) {
      return absl::InvalidArgumentError(
          "corrupt JPEG: no frame header (SOF) before the image data");
    }
    if (i + 2 > n) break;
    const uint32_t length = ReadBe16(p + i);
    if (length < 2) {
      return absl::InvalidArgumentError(
          absl::StrFormat("corrupt JPEG: marker 0x%02X has length %d", marker, length));
    }
    const bool is_sof =
        marker >= 0xC0 && marker <= 0xCF && marker != 0xC4 && marker != 0xC8 && marker != 0xCC;
    if (is_sof) {
      if (length < 8 || i + 7 > n) break;
      const uint32_t h = ReadBe16(p + i + 3);
      const uint32_t w = ReadBe16(p + i + 5);
      if (w == 0 || h == 0) {
        return absl::InvalidArgumentError(
            absl::StrCat("unsupported JPEG: frame header gives size ", w, "x", h));
      }
      ImageHeader header;
      header.format = ImageHeader::Format::kJpeg;
      header.width = static_cast<int>(w);
      header.height = static_cast<int>(h);
      return header;
    }
    i += length;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("JPEG data truncated: ", n, " bytes end before the frame header (SOF)"));
}

// ---------------------------------------------------------------------------------------------
// Pillow 9.4's resampler (libImaging/Resample.c), 8 bits per channel, BILINEAR filter.

// 32 bits, 8 for the result, 2 spare for overshoot: 22 fractional bits.
constexpr int kPrecisionBits = 32 - 8 - 2;

double TriangleFilter(double x) {
  if (x < 0.0) x = -x;
  if (x < 1.0) return 1.0 - x;
  return 0.0;
}

// For each output sample: the first input sample used, how many, and their fixed-point
// weights (ksize slots per output sample).
struct Coefficients {
  int ksize = 0;
  std::vector<int> first;
  std::vector<int> count;
  std::vector<int32_t> weights;
};

Coefficients PrecomputeCoefficients(int in_size, int out_size) {
  constexpr double kSupport = 1.0;  // Bilinear.
  const float in0 = 0.0f;
  const float in1 = static_cast<float>(in_size);
  const double scale = static_cast<double>(in1 - in0) / out_size;
  const double filterscale = scale < 1.0 ? 1.0 : scale;
  const double support = kSupport * filterscale;
  Coefficients c;
  c.ksize = static_cast<int>(std::ceil(support)) * 2 + 1;
  c.first.resize(out_size);
  c.count.resize(out_size);
  c.weights.assign(static_cast<size_t>(out_size) * c.ksize, 0);
  std::vector<double> k(c.ksize);
  for (int xx = 0; xx < out_size; ++xx) {
    const double center = in0 + (xx + 0.5) * scale;
    const double ss = 1.0 / filterscale;
    int xmin = static_cast<int>(center - support + 0.5);
    if (xmin < 0) xmin = 0;
    int xmax = static_cast<int>(center + support + 0.5);
    if (xmax > in_size) xmax = in_size;
    xmax -= xmin;
    double ww = 0.0;
    for (int x = 0; x < xmax; ++x) {
      const double w = TriangleFilter((x + xmin - center + 0.5) * ss);
      k[x] = w;
      ww += w;
    }
    for (int x = 0; x < xmax; ++x) {
      if (ww != 0.0) k[x] /= ww;
    }
    int32_t* out = &c.weights[static_cast<size_t>(xx) * c.ksize];
    for (int x = 0; x < xmax; ++x) {
      const double scaled = k[x] * (1 << kPrecisionBits);
      out[x] = static_cast<int32_t>(k[x] < 0 ? -0.5 + scaled : 0.5 + scaled);
    }
    c.first[xx] = xmin;
    c.count[xx] = xmax;
  }
  return c;
}

inline uint8_t Clip8(int32_t v) {
  const int32_t s = v >> kPrecisionBits;  // Arithmetic shift, as Pillow's lookup table index.
  return static_cast<uint8_t>(s < 0 ? 0 : (s > 255 ? 255 : s));
}

// The region [x0, x0 + w) x [y0, y0 + h) of Image.resize((out_w, out_h), BILINEAR); pixels of
// the region outside the resized image are 0. Every output pixel of Pillow's two passes
// depends only on its own row/column of coefficients, so computing a region gives exactly the
// corresponding pixels of the full resize.
RgbImage ResizeRegion(const RgbImageView& in, int out_w, int out_h, int x0, int y0, int w, int h) {
  RgbImage out;
  out.width = w;
  out.height = h;
  out.data.assign(static_cast<size_t>(w) * h * 3, 0);
  // The part of the region inside the resized image.
  const int vx0 = std::max(x0, 0), vx1 = std::min(x0 + w, out_w);
  const int vy0 = std::max(y0, 0), vy1 = std::min(y0 + h, out_h);
  if (vx0 >= vx1 || vy0 >= vy1) return out;
  const int vw = vx1 - vx0;

  const bool need_horizontal = out_w != in.width;
  const bool need_vertical = out_h != in.height;

  // Input rows the vertical pass reads (all output rows when there is no vertical pass).
  Coefficients vert;
  int row_begin = vy0, row_end = vy1;
  if (need_vertical) {
    vert = PrecomputeCoefficients(in.height, out_h);
    row_begin = in.height;
    row_end = 0;
    for (int y = vy0; y < vy1; ++y) {
      if (vert.count[y] == 0) continue;
      row_begin = std::min(row_begin, vert.first[y]);
      row_end = std::max(row_end, vert.first[y] + vert.count[y]);
    }
    if (row_begin >= row_end) row_begin = row_end = 0;
  }
  const int rows = row_end - row_begin;

  // Horizontal pass: rows [row_begin, row_end), columns [vx0, vx1), uint8 intermediate.
  std::vector<uint8_t> temp(static_cast<size_t>(rows) * vw * 3);
  if (need_horizontal) {
    const Coefficients horiz = PrecomputeCoefficients(in.width, out_w);
    for (int r = 0; r < rows; ++r) {
      const uint8_t* src = in.row(row_begin + r);
      uint8_t* dst = &temp[static_cast<size_t>(r) * vw * 3];
      for (int xx = vx0; xx < vx1; ++xx) {
        const int xmin = horiz.first[xx];
        const int n = horiz.count[xx];
        const int32_t* k = &horiz.weights[static_cast<size_t>(xx) * horiz.ksize];
        int32_t s0 = 1 << (kPrecisionBits - 1), s1 = s0, s2 = s0;
        const uint8_t* p = src + xmin * 3;
        for (int x = 0; x < n; ++x) {
          s0 += p[3 * x + 0] * k[x];
          s1 += p[3 * x + 1] * k[x];
          s2 += p[3 * x + 2] * k[x];
        }
        uint8_t* q = dst + (xx - vx0) * 3;
        q[0] = Clip8(s0);
        q[1] = Clip8(s1);
        q[2] = Clip8(s2);
      }
    }
  } else {
    for (int r = 0; r < rows; ++r) {
      std::memcpy(&temp[static_cast<size_t>(r) * vw * 3], in.row(row_begin + r) + vx0 * 3,
                  static_cast<size_t>(vw) * 3);
    }
  }

  // Vertical pass into the region.
  for (int yy = vy0; yy < vy1; ++yy) {
    uint8_t* dst = &out.data[(static_cast<size_t>(yy - y0) * w + (vx0 - x0)) * 3];
    if (!need_vertical) {
      std::memcpy(dst, &temp[static_cast<size_t>(yy - row_begin) * vw * 3],
                  static_cast<size_t>(vw) * 3);
      continue;
    }
    const int ymin = vert.first[yy];
    const int n = vert.count[yy];
    const int32_t* k = &vert.weights[static_cast<size_t>(yy) * vert.ksize];
    for (int i = 0; i < vw * 3; ++i) {
      int32_t s = 1 << (kPrecisionBits - 1);
      for (int y = 0; y < n; ++y) {
        s += temp[static_cast<size_t>(ymin - row_begin + y) * vw * 3 + i] * k[y];
      }
      dst[i] = Clip8(s);
    }
  }
  return out;
}

absl::Status ValidateConfig(const EncoderConfig& config) {
  if (config.resize <= 0 || config.resize > kMaxImageSide || config.crop <= 0 ||
      config.crop > kMaxImageSide) {
    return absl::InvalidArgumentError(absl::StrCat("invalid preprocessing config: resize ",
                                                   config.resize, ", crop ", config.crop));
  }
  for (int c = 0; c < 3; ++c) {
    if (!(config.std[c] > 0.0f) || !std::isfinite(config.mean[c])) {
      return absl::InvalidArgumentError(absl::StrCat("invalid normalization for channel ", c,
                                                     ": mean ", config.mean[c], ", std ",
                                                     config.std[c]));
    }
  }
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<ImageHeader> ProbeImage(std::string_view encoded_bytes) {
  const auto* p = reinterpret_cast<const unsigned char*>(encoded_bytes.data());
  const size_t n = encoded_bytes.size();
  if (n == 0) return absl::InvalidArgumentError("empty image data (0 bytes)");
  if (n >= 8 && std::memcmp(p, kPngSignature, 8) == 0) return ProbePng(p, n);
  if (n >= 3 && p[0] == 0xFF && p[1] == 0xD8 && p[2] == 0xFF) return ProbeJpeg(p, n);
  std::string head;
  for (size_t i = 0; i < std::min<size_t>(n, 4); ++i) head += absl::StrFormat("%02x", p[i]);
  return absl::InvalidArgumentError(absl::StrCat(
      "unsupported image format: expected JPEG or PNG, data starts with bytes 0x", head));
}

absl::StatusOr<RgbImage> DecodeImage(std::string_view encoded_bytes, int64_t max_pixels) {
  DC_ASSIGN_OR_RETURN(ImageHeader header, ProbeImage(encoded_bytes));
  const char* format = header.format == ImageHeader::Format::kPng ? "PNG" : "JPEG";
  const int64_t pixels = int64_t{header.width} * header.height;
  if (header.width > kMaxImageSide || header.height > kMaxImageSide || pixels > max_pixels) {
    return absl::InvalidArgumentError(absl::StrCat(format, " image too large: ", header.width, "x",
                                                   header.height, " (limit ", max_pixels,
                                                   " pixels, ", kMaxImageSide, " per side)"));
  }
  return header.format == ImageHeader::Format::kPng ? DecodePng(encoded_bytes, header)
                                                    : DecodeJpeg(encoded_bytes, header);
}

absl::Status ValidateImage(const RgbImageView& image) {
  if (image.width <= 0 || image.height <= 0 || image.width > kMaxImageSide ||
      image.height > kMaxImageSide) {
    return absl::InvalidArgumentError(absl::StrCat(
        "invalid image size ", image.width, "x", image.height, " (sides 1..", kMaxImageSide, ")"));
  }
  if (image.data == nullptr) return absl::InvalidArgumentError("image has no pixel data");
  if (image.stride != 0 && image.stride < image.width * 3) {
    return absl::InvalidArgumentError(absl::StrCat("image row stride ", image.stride,
                                                   " is less than width * 3 = ", image.width * 3));
  }
  return absl::OkStatus();
}

absl::StatusOr<RgbImage> ResizeBilinearPil(const RgbImageView& image, int out_width,
                                           int out_height) {
  DC_RETURN_IF_ERROR(ValidateImage(image));
  if (out_width <= 0 || out_height <= 0 || out_width > kMaxImageSide ||
      out_height > kMaxImageSide) {
    return absl::InvalidArgumentError(
        absl::StrCat("invalid resize target ", out_width, "x", out_height));
  }
  return ResizeRegion(image, out_width, out_height, 0, 0, out_width, out_height);
}

Size2 TorchvisionResizeSize(int width, int height, int size) {
  const bool width_short = width <= height;
  const int64_t short_side = width_short ? width : height;
  const int64_t long_side = width_short ? height : width;
  // Python: int(size * long / short), true division in double, truncated.
  const int new_long =
      static_cast<int>(static_cast<double>(size * long_side) / static_cast<double>(short_side));
  return width_short ? Size2{size, new_long} : Size2{new_long, size};
}

int CenterCropOffset(int in_size, int crop_size) {
  if (crop_size > in_size) return -((crop_size - in_size) / 2);
  // round((in - crop) / 2.0), half to even: the halves are exact in double.
  return static_cast<int>(std::nearbyint((in_size - crop_size) / 2.0));
}

absl::Status PreprocessUnnormalized(const RgbImageView& image, const EncoderConfig& config,
                                    float* chw_out) {
  DC_RETURN_IF_ERROR(ValidateImage(image));
  DC_RETURN_IF_ERROR(ValidateConfig(config));
  if (chw_out == nullptr) return absl::InvalidArgumentError("null output buffer");
  const Size2 resized = TorchvisionResizeSize(image.width, image.height, config.resize);
  if (resized.width <= 0 || resized.height <= 0 || resized.width > kMaxImageSide ||
      resized.height > kMaxImageSide) {
    return absl::InvalidArgumentError(absl::StrCat("image ", image.width, "x", image.height,
                                                   " resizes to ", resized.width, "x",
                                                   resized.height));
  }
  const int crop = config.crop;
  const int top = CenterCropOffset(resized.height, crop);
  const int left = CenterCropOffset(resized.width, crop);
  // With the size unchanged, torchvision returns the image itself: the resample is the
  // identity, which ResizeRegion reproduces by skipping both passes.
  const RgbImage region = ResizeRegion(image, resized.width, resized.height, left, top, crop, crop);
  const size_t plane = static_cast<size_t>(crop) * crop;
  for (size_t i = 0; i < plane; ++i) {
    for (int c = 0; c < 3; ++c) {
      chw_out[c * plane + i] = static_cast<float>(region.data[i * 3 + c]) / 255.0f;
    }
  }
  return absl::OkStatus();
}

void NormalizeChw(const EncoderConfig& config, int height, int width, float* chw) {
  const size_t plane = static_cast<size_t>(height) * width;
  for (int c = 0; c < 3; ++c) {
    const float mean = config.mean[c];
    const float std = config.std[c];
    float* p = chw + c * plane;
    for (size_t i = 0; i < plane; ++i) p[i] = (p[i] - mean) / std;
  }
}

absl::Status Preprocess(const RgbImageView& image, const EncoderConfig& config, float* chw_out) {
  DC_RETURN_IF_ERROR(PreprocessUnnormalized(image, config, chw_out));
  NormalizeChw(config, config.crop, config.crop, chw_out);
  return absl::OkStatus();
}

}  // namespace diffclone
