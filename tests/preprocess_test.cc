// Image decoding and preprocessing: PIL/torchvision parity (fixtures), the size and crop rules,
// and the decoder's error handling.
#include "model/preprocess.h"

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <functional>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <zlib.h>

// jpeglib.h wants size_t and FILE declared before it.
#include <jpeglib.h>
#include <cstdlib>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "model/image_decode.h"
#include "model/tensor.h"
#include "tests/test_util.h"

namespace diffclone {
namespace {

using ::testing::HasSubstr;

std::string PhotoPath(const std::string& name) {
  return std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/photos/" + name;
}

// A deterministic 10x4 pattern and PIL 9.4's Image.resize(..., BILINEAR) of it, computed with
// the Python reference stack: downscale 10x4 -> 4x3 and upscale 10x4 -> 13x7.
RgbImage Pattern() {
  RgbImage im;
  im.width = 10;
  im.height = 4;
  for (int y = 0; y < im.height; ++y) {
    for (int x = 0; x < im.width; ++x) {
      for (int c = 0; c < 3; ++c) {
        im.data.push_back(
            static_cast<uint8_t>((y * 67 + x * 29 + c * 101 + (x * x * y) % 53) % 256));
      }
    }
  }
  return im;
}

constexpr uint8_t kPilDown4x3[] = {50,  147, 126, 118, 160, 71,  151, 113, 124, 126, 105, 133,
                                   132, 140, 78,  161, 88,  143, 97,  146, 104, 100, 201, 52,
                                   165, 84,  153, 99,  146, 102, 118, 176, 73,  186, 116, 132};
constexpr uint8_t kPilUp13x7[] = {
    0,   101, 202, 19,  120, 221, 41,  142, 135, 64,  165, 10,  86,  187, 32,  108, 209, 54,  131,
    232, 77,  153, 185, 99,  175, 20,  121, 197, 42,  143, 220, 65,  166, 153, 87,  188, 5,   106,
    207, 24,  125, 134, 43,  144, 154, 66,  167, 107, 90,  173, 36,  113, 126, 59,  137, 146, 83,
    162, 172, 108, 162, 152, 133, 121, 57,  155, 146, 83,  110, 162, 99,  108, 123, 117, 127, 39,
    140, 149, 62,  163, 26,  82,  183, 46,  106, 207, 63,  131, 185, 77,  157, 29,  103, 183, 46,
    129, 212, 75,  158, 177, 100, 187, 34,  117, 208, 65,  148, 57,  70,  152, 16,  76,  165, 28,
    93,  194, 57,  101, 202, 47,  121, 138, 67,  146, 119, 92,  172, 120, 118, 200, 50,  146, 136,
    75,  176, 134, 107, 144, 126, 133, 106, 48,  149, 117, 85,  186, 56,  94,  195, 40,  103, 204,
    49,  121, 222, 67,  139, 222, 85,  159, 87,  105, 177, 30,  131, 195, 58,  156, 225, 88,  172,
    84,  121, 204, 54,  155, 119, 75,  176, 21,  77,  177, 23,  119, 206, 65,  134, 217, 80,  141,
    224, 87,  149, 232, 95,  177, 114, 123, 198, 75,  144, 155, 69,  170, 89,  99,  168, 122, 131,
    74,  91,  168, 104, 89,  190, 81,  99,  200, 45,  106, 200, 52,  154, 122, 100, 175, 112, 121,
    189, 125, 135, 203, 140, 149, 201, 46,  147, 222, 67,  168, 141, 94,  195, 23,  124, 176, 57,
    158, 13,  96,  197, 42,  111, 212, 57,  114, 215, 60,  124, 215, 70,  176, 70,  122, 201, 46,
    147, 219, 64,  165, 237, 82,  183};

TEST(ResizeTest, MatchesPilDownscaleExactly) {
  absl::StatusOr<RgbImage> out = ResizeBilinearPil(Pattern(), 4, 3);
  ASSERT_TRUE(out.ok()) << out.status();
  EXPECT_EQ(out->width, 4);
  EXPECT_EQ(out->height, 3);
  EXPECT_THAT(out->data, ::testing::ElementsAreArray(kPilDown4x3));
}

TEST(ResizeTest, MatchesPilUpscaleExactly) {
  absl::StatusOr<RgbImage> out = ResizeBilinearPil(Pattern(), 13, 7);
  ASSERT_TRUE(out.ok()) << out.status();
  EXPECT_THAT(out->data, ::testing::ElementsAreArray(kPilUp13x7));
}

TEST(ResizeTest, SameSizeIsIdentityAndConstantStaysConstant) {
  const RgbImage p = Pattern();
  absl::StatusOr<RgbImage> same = ResizeBilinearPil(p, p.width, p.height);
  ASSERT_TRUE(same.ok());
  EXPECT_EQ(same->data, p.data);

  RgbImage flat;
  flat.width = 37;
  flat.height = 23;
  flat.data.assign(37 * 23 * 3, 0);
  for (size_t i = 0; i < flat.data.size(); ++i) flat.data[i] = uint8_t(i % 3 == 0 ? 200 : 17);
  for (auto [w, h] : {std::pair{5, 3}, std::pair{111, 70}, std::pair{37, 1}, std::pair{1, 90}}) {
    absl::StatusOr<RgbImage> r = ResizeBilinearPil(flat, w, h);
    ASSERT_TRUE(r.ok());
    for (size_t i = 0; i < r->data.size(); ++i) {
      ASSERT_EQ(r->data[i], i % 3 == 0 ? 200 : 17) << w << "x" << h << " at " << i;
    }
  }
}

TEST(ResizeTest, StridedViewMatchesPacked) {
  const RgbImage p = Pattern();
  const int stride = p.width * 3 + 5;
  std::vector<uint8_t> padded(static_cast<size_t>(stride) * p.height, 0xAB);
  for (int y = 0; y < p.height; ++y) {
    std::copy_n(&p.data[static_cast<size_t>(y) * p.width * 3], p.width * 3, &padded[y * stride]);
  }
  absl::StatusOr<RgbImage> a = ResizeBilinearPil(RgbImageView(padded.data(), 10, 4, stride), 13, 7);
  ASSERT_TRUE(a.ok());
  EXPECT_THAT(a->data, ::testing::ElementsAreArray(kPilUp13x7));
}

TEST(ResizeTest, RejectsBadArguments) {
  EXPECT_FALSE(ResizeBilinearPil(Pattern(), 0, 5).ok());
  EXPECT_FALSE(ResizeBilinearPil(RgbImageView(nullptr, 4, 4), 2, 2).ok());
  const RgbImage p = Pattern();
  EXPECT_FALSE(ResizeBilinearPil(RgbImageView(p.data.data(), 10, 4, 12), 2, 2).ok());
}

TEST(PreprocessRulesTest, TorchvisionResizeSize) {
  auto size = [](int w, int h) {
    const Size2 s = TorchvisionResizeSize(w, h, 256);
    return std::pair{s.width, s.height};
  };
  EXPECT_EQ(size(640, 480), std::pair(341, 256));
  EXPECT_EQ(size(480, 640), std::pair(256, 341));
  EXPECT_EQ(size(320, 240), std::pair(341, 256));
  EXPECT_EQ(size(256, 256), std::pair(256, 256));
  EXPECT_EQ(size(100, 50), std::pair(512, 256));
  EXPECT_EQ(size(7, 5), std::pair(358, 256));      // 358.4 truncated.
  EXPECT_EQ(size(451, 300), std::pair(384, 256));  // 384.85 truncated, not rounded.
}

TEST(PreprocessRulesTest, CenterCropOffsetsRoundHalfToEven) {
  EXPECT_EQ(CenterCropOffset(256, 224), 16);
  EXPECT_EQ(CenterCropOffset(341, 224), 58);  // 58.5 -> 58.
  EXPECT_EQ(CenterCropOffset(229, 224), 2);   // 2.5 -> 2.
  EXPECT_EQ(CenterCropOffset(231, 224), 4);   // 3.5 -> 4.
  EXPECT_EQ(CenterCropOffset(224, 224), 0);
  EXPECT_EQ(CenterCropOffset(200, 224), -12);  // Padded: 24 // 2 before.
  EXPECT_EQ(CenterCropOffset(201, 224), -11);  // 23 // 2.
}

TEST(PreprocessRulesTest, CropOf640x480IsTop16Left58) {
  // A 640x480 image whose columns and rows are marked: after Resize(256) (341x256) and
  // CenterCrop(224), the crop starts at resized column 58 and row 16.
  RgbImage im;
  im.width = 640;
  im.height = 480;
  im.data.resize(640 * 480 * 3);
  for (int y = 0; y < 480; ++y) {
    for (int x = 0; x < 640; ++x) {
      uint8_t* p = &im.data[(static_cast<size_t>(y) * 640 + x) * 3];
      p[0] = static_cast<uint8_t>(x % 256);
      p[1] = static_cast<uint8_t>(y % 256);
      p[2] = static_cast<uint8_t>((x + y) % 256);
    }
  }
  absl::StatusOr<RgbImage> resized = ResizeBilinearPil(im, 341, 256);
  ASSERT_TRUE(resized.ok());
  EncoderConfig config;
  std::vector<float> pre(3 * 224 * 224);
  ASSERT_TRUE(PreprocessUnnormalized(im, config, pre.data()).ok());
  for (int c = 0; c < 3; ++c) {
    for (int y : {0, 100, 223}) {
      for (int x : {0, 57, 223}) {
        const uint8_t expected = resized->data[((y + 16) * 341 + (x + 58)) * 3 + c];
        EXPECT_EQ(pre[(c * 224 + y) * 224 + x], expected / 255.0f) << c << " " << y << " " << x;
      }
    }
  }
}

TEST(PreprocessRulesTest, NormalizeAndSmallInputs) {
  const RgbImage p = Pattern();  // 10x4: upsampled to 640x256, cropped.
  EncoderConfig config;
  std::vector<float> pre(3 * 224 * 224), norm(3 * 224 * 224);
  ASSERT_TRUE(PreprocessUnnormalized(p, config, pre.data()).ok());
  ASSERT_TRUE(Preprocess(p, config, norm.data()).ok());
  for (size_t i = 0; i < pre.size(); i += 997) {
    const int c = static_cast<int>(i / (224 * 224));
    EXPECT_EQ(norm[i], (pre[i] - config.mean[c]) / config.std[c]);
    EXPECT_GE(pre[i], 0.0f);
    EXPECT_LE(pre[i], 1.0f);
  }
  // A crop larger than the resized image is zero-padded, as torchvision's CenterCrop.
  config.resize = 8;
  config.crop = 12;
  std::vector<float> small(3 * 12 * 12);
  ASSERT_TRUE(PreprocessUnnormalized(p, config, small.data()).ok());  // 20x8 -> crop 12x12.
  EXPECT_EQ(small[0], 0.0f);  // Row 0 is padding (top offset -2).
  EXPECT_FALSE(Preprocess(RgbImageView(p.data.data(), 0, 4), EncoderConfig(), norm.data()).ok());
}

TEST(DecodeTest, DecodesShippedPhotos) {
  for (const char* name : {"astronaut.jpg", "chelsea.jpg", "coffee.jpg", "rocket.jpg"}) {
    const std::string bytes = testing::ReadFile(PhotoPath(name));
    ASSERT_FALSE(bytes.empty()) << name;
    absl::StatusOr<ImageHeader> header = ProbeImage(bytes);
    ASSERT_TRUE(header.ok()) << header.status();
    absl::StatusOr<RgbImage> image = DecodeImage(bytes);
    ASSERT_TRUE(image.ok()) << image.status();
    EXPECT_EQ(image->width, header->width);
    EXPECT_EQ(image->height, header->height);
    EXPECT_EQ(image->data.size(), size_t(image->width) * image->height * 3);
  }
}

TEST(DecodeTest, ErrorsNameTheProblem) {
  absl::StatusOr<RgbImage> empty = DecodeImage("");
  ASSERT_FALSE(empty.ok());
  EXPECT_THAT(empty.status().message(), HasSubstr("empty"));

  absl::StatusOr<RgbImage> garbage = DecodeImage("GIF89a this is not a photo");
  ASSERT_FALSE(garbage.ok());
  EXPECT_THAT(garbage.status().message(), HasSubstr("unsupported image format"));

  const std::string jpeg = testing::ReadFile(PhotoPath("chelsea.jpg"));
  ASSERT_GT(jpeg.size(), 1000u);
  absl::StatusOr<RgbImage> header_only = DecodeImage(jpeg.substr(0, 12));
  ASSERT_FALSE(header_only.ok());
  EXPECT_THAT(header_only.status().message(), HasSubstr("JPEG"));

  // Header intact, entropy-coded data replaced by garbage and cut short.
  std::string broken = jpeg.substr(0, jpeg.size() / 3);
  absl::StatusOr<ImageHeader> probe = ProbeImage(broken);
  ASSERT_TRUE(probe.ok()) << probe.status();
  for (size_t i = broken.size() / 2; i < broken.size(); ++i) broken[i] = char(0xFF);
  // libjpeg may recover from a damaged scan by padding; either the decode fails or it yields
  // an image of the header's size.
  absl::StatusOr<RgbImage> damaged = DecodeImage(broken);
  if (damaged.ok()) {
    EXPECT_EQ(damaged->width, probe->width);
  } else {
    EXPECT_THAT(damaged.status().message(), HasSubstr("JPEG"));
  }

  // A PNG signature and IHDR claiming 100000 x 100000 pixels: refused before decoding.
  std::string png("\x89PNG\r\n\x1a\n", 8);
  png += std::string("\x00\x00\x00\x0dIHDR", 8);
  png += std::string("\x00\x01\x86\xa0\x00\x01\x86\xa0\x08\x02\x00\x00\x00", 13);
  png += std::string(4, '\0');
  absl::StatusOr<RgbImage> huge = DecodeImage(png);
  ASSERT_FALSE(huge.ok());
  EXPECT_THAT(huge.status().message(), HasSubstr("too large"));

  // The pixel limit is a parameter.
  absl::StatusOr<RgbImage> limited = DecodeImage(jpeg, 1000);
  ASSERT_FALSE(limited.ok());
  EXPECT_THAT(limited.status().message(), HasSubstr("too large"));

  // A small valid header with a corrupt body.
  std::string png_small("\x89PNG\r\n\x1a\n", 8);
  png_small += std::string("\x00\x00\x00\x0dIHDR", 8);
  png_small += std::string("\x00\x00\x00\x10\x00\x00\x00\x10\x08\x02\x00\x00\x00", 13);
  png_small += std::string("\x12\x34\x56\x78garbage-garbage-garbage");
  absl::StatusOr<RgbImage> bad_png = DecodeImage(png_small);
  ASSERT_FALSE(bad_png.ok());
  EXPECT_THAT(bad_png.status().message(), HasSubstr("corrupt PNG"));
}

// tests/data/decode/: small JPEGs and PNGs made by make_decode_cases.py (README.md there).
std::string DecodeCasePath(const std::string& name) {
  return std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/decode/" + name;
}

uint64_t Fnv1a64(const std::vector<uint8_t>& data) {
  uint64_t h = 0xCBF29CE484222325ull;
  for (uint8_t b : data) h = (h ^ b) * 0x100000001B3ull;
  return h;
}

// The JPEGs there and the shipped photos decode to PIL's pixels exactly (MANIFEST.txt: size and
// FNV-1a 64 of PIL's Image.open(f).convert("RGB")): 4:2:0, 4:2:2, 4:4:4, progressive,
// grayscale, CMYK, and EXIF orientation 6, which stays unrotated.
TEST(DecodeTest, JpegsMatchPil) {
  const std::string manifest = testing::ReadFile(DecodeCasePath("MANIFEST.txt"));
  int count = 0;
  for (absl::string_view line : absl::StrSplit(manifest, '\n', absl::SkipEmpty())) {
    if (line[0] == '#') continue;
    const std::vector<std::string> f = absl::StrSplit(line, ' ');
    ASSERT_EQ(f.size(), 4u) << line;
    int width = 0;
    int height = 0;
    uint64_t hash = 0;
    ASSERT_TRUE(absl::SimpleAtoi(f[1], &width) && absl::SimpleAtoi(f[2], &height) &&
                absl::SimpleHexAtoi(f[3], &hash))
        << line;
    absl::StatusOr<RgbImage> image = DecodeImage(testing::ReadFile(DecodeCasePath(f[0])));
    ASSERT_TRUE(image.ok()) << f[0] << ": " << image.status();
    EXPECT_EQ(image->width, width) << f[0];
    EXPECT_EQ(image->height, height) << f[0];
    EXPECT_EQ(Fnv1a64(image->data), hash) << f[0] << " decodes to other pixels than PIL's";
    ++count;
  }
  EXPECT_EQ(count, 11);
}

// The PNGs there hold known pixels (the formulas of make_decode_cases.py): each colour type
// and depth becomes them in RGB, alpha and tRNS dropped, 16 bits reduced to the high byte.
TEST(DecodeTest, PngsGiveTheirKnownPixels) {
  constexpr int kW = 23;
  constexpr int kH = 17;
  auto p = [](int x, int y, int c) { return (x * 29 + y * 67 + c * 101 + (x * x * y) % 53) % 256; };
  auto rgb = [&](int x, int y, int c) { return p(x, y, c); };
  auto gray = [&](int x, int y, int) { return p(x, y, 0); };
  auto palette = [](int x, int y, int c) {
    const int i = (x + 3 * y) % 16;
    const int entry[3] = {(i * 16 + 3) % 256, (255 - i * 16) % 256, (i * 97) % 256};
    return entry[c];
  };
  auto bilevel = [](int x, int y, int) { return (x + 2 * y) % 3 == 0 ? 255 : 0; };
  // rgba.png has alpha 0 at (0, 0): its colour stays, nothing is composited. gray16.png keeps
  // the high byte, as OpenCV did (PIL would clip its mode I to 255).
  const std::vector<std::pair<std::string, std::function<int(int, int, int)>>> cases = {
      {"rgb.png", rgb},       {"rgb_trns.png", rgb},    {"rgb_interlaced.png", rgb},
      {"rgba.png", rgb},      {"rgb16.png", rgb},       {"rgba16_interlaced.png", rgb},
      {"gray.png", gray},     {"gray_alpha.png", gray}, {"gray16.png", gray},
      {"gray1.png", bilevel}, {"palette.png", palette}, {"palette4_trns.png", palette}};
  for (const auto& [name, expected] : cases) {
    absl::StatusOr<RgbImage> image = DecodeImage(testing::ReadFile(DecodeCasePath(name)));
    ASSERT_TRUE(image.ok()) << name << ": " << image.status();
    ASSERT_EQ(image->width, kW) << name;
    ASSERT_EQ(image->height, kH) << name;
    int wrong = 0;
    for (int y = 0; y < kH; ++y) {
      for (int x = 0; x < kW; ++x) {
        for (int c = 0; c < 3; ++c) {
          const int got = image->data[(size_t{3} * (y * kW + x)) + c];
          if (got != expected(x, y, c) && ++wrong <= 3) {
            ADD_FAILURE() << name << " (" << x << ", " << y << ") channel " << c << ": " << got
                          << ", expected " << expected(x, y, c);
          }
        }
      }
    }
    EXPECT_EQ(wrong, 0) << name;
  }
}

// Untrusted bytes: every cut of every file is refused with an error that says so, and damaged
// bytes give an error or an image of the header's size, never a crash (libjpeg and libpng
// would print, exit() or abort() with their default handlers).
TEST(DecodeTest, TruncatedAndDamagedDataAreErrors) {
  namespace fs = std::filesystem;
  std::vector<std::string> names = {"../photos/chelsea.jpg"};
  for (const auto& entry : fs::directory_iterator(DecodeCasePath(""))) {
    const std::string ext = entry.path().extension().string();
    if (ext == ".jpg" || ext == ".png") names.push_back(entry.path().filename().string());
  }
  std::sort(names.begin(), names.end());
  ASSERT_EQ(names.size(), 20u);
  uint64_t rng = 20240611;
  auto next = [&rng] {
    rng = rng * 6364136223846793005ull + 1442695040888963407ull;
    return static_cast<size_t>(rng >> 33);
  };
  for (const std::string& name : names) {
    const std::string bytes = testing::ReadFile(DecodeCasePath(name));
    ASSERT_GT(bytes.size(), 50u) << name;
    const bool png = name.ends_with(".png");
    absl::StatusOr<ImageHeader> header = ProbeImage(bytes);
    ASSERT_TRUE(header.ok()) << name << ": " << header.status();
    // Every length from the PNG signature's (shorter is not recognized as either format) for
    // the small files, about 400 lengths for the photo.
    const size_t step = std::max<size_t>(1, bytes.size() / 400);
    for (size_t n = 8; n < bytes.size(); n += step) {
      absl::StatusOr<RgbImage> cut = DecodeImage(bytes.substr(0, n));
      ASSERT_FALSE(cut.ok()) << name << " cut to " << n << " bytes decodes";
      const std::string message(cut.status().message());
      EXPECT_THAT(message, HasSubstr(png ? "PNG" : "JPEG")) << name << " cut to " << n;
      EXPECT_TRUE(message.find("truncated") != std::string::npos ||
                  message.find("corrupt") != std::string::npos)
          << name << " cut to " << n << ": " << message;
    }
    for (int i = 0; i < 300; ++i) {
      std::string damaged = bytes;
      for (size_t k = 1 + next() % 8; k > 0; --k) damaged[next() % damaged.size()] = char(next());
      absl::StatusOr<ImageHeader> probe = ProbeImage(damaged);
      absl::StatusOr<RgbImage> image = DecodeImage(damaged);
      if (image.ok()) {
        ASSERT_TRUE(probe.ok());
        EXPECT_EQ(image->width, probe->width) << name;
        EXPECT_EQ(image->height, probe->height) << name;
        EXPECT_EQ(image->data.size(), size_t{3} * image->width * image->height) << name;
      } else {
        EXPECT_FALSE(image.status().message().empty()) << name;
      }
    }
  }

  // The cuts name the problem: the last byte of a JPEG (its EOI marker), the IEND of a PNG.
  const std::string jpeg = testing::ReadFile(DecodeCasePath("rgb420.jpg"));
  absl::StatusOr<RgbImage> no_eoi = DecodeImage(jpeg.substr(0, jpeg.size() - 1));
  ASSERT_FALSE(no_eoi.ok());
  EXPECT_THAT(no_eoi.status().message(), HasSubstr("JPEG data truncated"));
  const std::string png = testing::ReadFile(DecodeCasePath("rgb.png"));
  absl::StatusOr<RgbImage> no_iend = DecodeImage(png.substr(0, png.size() - 12));
  ASSERT_FALSE(no_iend.ok());
  EXPECT_THAT(no_iend.status().message(), HasSubstr("PNG data truncated"));
  // A damaged IDAT: zlib's complaint, through libpng.
  std::string bad_idat = png;
  const size_t idat = bad_idat.find("IDAT");
  ASSERT_NE(idat, std::string::npos);
  for (size_t i = idat + 6; i < idat + 40; ++i) bad_idat[i] = char(0x5A);
  absl::StatusOr<RgbImage> bad = DecodeImage(bad_idat);
  ASSERT_FALSE(bad.ok());
  EXPECT_THAT(bad.status().message(), HasSubstr("corrupt PNG"));
}

// A camera link that garbles part of a frame: libjpeg would warn, recover, and decode a partly
// garbage image, which a robot must never be driven from. JPEG has no checksum, so garbage
// that happens to decode as valid Huffman codes, with the stream in sync again after it, cannot
// be told from a real image by any decoder; every frame libjpeg finds damaged is refused as
// corrupt (or truncated, when the garbage holds an EOI marker). Each JPEG here gets 20 random
// bytes written into its scan data at 5 places, one at a time (fixed seeds: the same frames on
// every run). While libjpeg's warnings were only counted, 41 of the 45 decoded into robot
// input; now 10 do, whose garbage the Huffman decoder read as valid codes and resynchronized
// after. Those are the limit of any JPEG decoder, not of this one.
TEST(DecodeTest, GarbledScanDataIsAnError) {
  namespace fs = std::filesystem;
  std::vector<std::string> paths = {PhotoPath("chelsea.jpg"), PhotoPath("rocket.jpg")};
  for (const auto& entry : fs::directory_iterator(DecodeCasePath(""))) {
    if (entry.path().extension() == ".jpg") paths.push_back(entry.path().string());
  }
  std::sort(paths.begin(), paths.end());
  ASSERT_EQ(paths.size(), 9u);
  int trials = 0;
  std::vector<std::string> decoded;  // Garbled frames that decode without a warning.
  uint64_t rng = 20261221;
  auto next = [&rng] {
    rng = rng * 6364136223846793005ull + 1442695040888963407ull;
    return static_cast<size_t>(rng >> 33);
  };
  for (const std::string& path : paths) {
    const std::string bytes = testing::ReadFile(path);
    const size_t scan = testing::JpegScanStart(bytes);
    ASSERT_NE(scan, std::string::npos) << path;
    ASSERT_GT(bytes.size(), scan + 40) << path;
    ASSERT_TRUE(DecodeImage(bytes).ok()) << path;
    for (int trial = 0; trial < 5; ++trial) {
      std::string garbled = bytes;
      // Inside the scan, before its last 20 bytes (the EOI marker stays).
      const size_t at = scan + next() % (bytes.size() - scan - 40);
      for (size_t k = 0; k < 20; ++k) garbled[at + k] = static_cast<char>(next());
      ++trials;
      absl::StatusOr<RgbImage> image = DecodeImage(garbled);
      if (image.ok()) {
        decoded.push_back(absl::StrCat(path, " at ", at));
        continue;
      }
      EXPECT_THAT(image.status().message(),
                  ::testing::AnyOf(HasSubstr("corrupt JPEG"), HasSubstr("JPEG data truncated")))
          << path;
    }
  }
  EXPECT_EQ(trials, 45);
  EXPECT_LE(decoded.size(), 10u) << "garbled frames that decode: " << absl::StrJoin(decoded, "; ");
}

// A frame header rewritten to claim a larger image than the data holds: refused (the data ends
// before the image does), not decoded with the rest padded.
TEST(DecodeTest, JpegClaimingALargerImageIsAnError) {
  std::string jpeg = testing::ReadFile(PhotoPath("chelsea.jpg"));
  size_t sof = std::string::npos;
  for (size_t i = 2; i + 9 < jpeg.size();) {
    const uint8_t marker = static_cast<uint8_t>(jpeg[i + 1]);
    if (marker == 0xC0 || marker == 0xC2) {
      sof = i;
      break;
    }
    i += 2 + ((static_cast<uint8_t>(jpeg[i + 2]) << 8) | static_cast<uint8_t>(jpeg[i + 3]));
  }
  ASSERT_NE(sof, std::string::npos);
  // SOF: FF Cx, length (2), precision (1), height (2), width (2). 4000 = 0x0FA0.
  jpeg[sof + 5] = 0x0F;
  jpeg[sof + 6] = static_cast<char>(0xA0);
  jpeg[sof + 7] = 0x0F;
  jpeg[sof + 8] = static_cast<char>(0xA0);
  absl::StatusOr<ImageHeader> header = ProbeImage(jpeg);
  ASSERT_TRUE(header.ok()) << header.status();
  EXPECT_EQ(header->width, 4000);
  absl::StatusOr<RgbImage> image = DecodeImage(jpeg);
  ASSERT_FALSE(image.ok());
  EXPECT_THAT(image.status().message(),
              ::testing::AnyOf(HasSubstr("corrupt JPEG"), HasSubstr("JPEG data truncated")));
}

// PNG chunks: [length][type][data][CRC of type and data].
std::string PngChunk(const std::string& type, const std::string& data) {
  auto be32 = [](uint32_t v) {
    return std::string{static_cast<char>(v >> 24), static_cast<char>(v >> 16),
                       static_cast<char>(v >> 8), static_cast<char>(v)};
  };
  const std::string body = type + data;
  const uint32_t crc = static_cast<uint32_t>(
      crc32(0, reinterpret_cast<const Bytef*>(body.data()), static_cast<uInt>(body.size())));
  return be32(static_cast<uint32_t>(data.size())) + body + be32(crc);
}

// libpng's warnings: one about an ancillary chunk (its text, its colour profile) leaves the
// pixels alone and is ignored; image data beyond the image's rows ("Too much image data",
// which libpng only warns of) is an error.
TEST(DecodeTest, PngWarningsAboutImageDataAreErrors) {
  const std::string png = testing::ReadFile(DecodeCasePath("rgb.png"));
  const size_t idat = png.find("IDAT") - 4;  // At its length.
  ASSERT_LT(idat, png.size());
  const uint32_t idat_length =
      (static_cast<uint8_t>(png[idat]) << 24) | (static_cast<uint8_t>(png[idat + 1]) << 16) |
      (static_cast<uint8_t>(png[idat + 2]) << 8) | static_cast<uint8_t>(png[idat + 3]);
  const size_t after_idat = idat + 12 + idat_length;

  // A tEXt chunk with a wrong CRC, before the image data: a warning, ignored.
  std::string text = PngChunk("tEXt", std::string("Comment\0hello", 13));
  text[text.size() - 1] ^= 0x01;
  const std::string with_bad_text = png.substr(0, idat) + text + png.substr(idat);
  absl::StatusOr<RgbImage> decoded = DecodeImage(with_bad_text);
  ASSERT_TRUE(decoded.ok()) << decoded.status();
  EXPECT_EQ(decoded->data, DecodeImage(png)->data);

  // The image data recompressed with a row's worth of extra bytes after the image's rows.
  std::string raw(1 << 16, '\0');
  uLongf raw_size = raw.size();
  ASSERT_EQ(uncompress(reinterpret_cast<Bytef*>(raw.data()), &raw_size,
                       reinterpret_cast<const Bytef*>(png.data() + idat + 8), idat_length),
            Z_OK);
  raw.resize(raw_size);
  raw += std::string(1 + 23 * 3, '\0');
  std::string packed(compressBound(raw.size()), '\0');
  uLongf packed_size = packed.size();
  ASSERT_EQ(compress(reinterpret_cast<Bytef*>(packed.data()), &packed_size,
                     reinterpret_cast<const Bytef*>(raw.data()), raw.size()),
            Z_OK);
  packed.resize(packed_size);
  const std::string too_much =
      png.substr(0, idat) + PngChunk("IDAT", packed) + png.substr(after_idat);
  absl::StatusOr<RgbImage> image = DecodeImage(too_much);
  ASSERT_FALSE(image.ok()) << "a PNG with extra image data decodes";
  EXPECT_THAT(image.status().message(), HasSubstr("corrupt PNG"));
}

// A valid progressive grayscale JPEG of 16x16 with the longest scan script libjpeg accepts for
// 8-bit data: the DC coefficient and each of the 63 AC coefficients in its own scans, first at
// point transform 10, then refined one bit at a time: 64 * 11 = 704 scans.
std::string JpegWith704Scans() {
  jpeg_compress_struct cinfo;
  jpeg_error_mgr error;
  cinfo.err = jpeg_std_error(&error);
  jpeg_create_compress(&cinfo);
  unsigned char* out = nullptr;
  unsigned long size = 0;
  jpeg_mem_dest(&cinfo, &out, &size);
  cinfo.image_width = 16;
  cinfo.image_height = 16;
  cinfo.input_components = 1;
  cinfo.in_color_space = JCS_GRAYSCALE;
  jpeg_set_defaults(&cinfo);
  std::vector<jpeg_scan_info> script;
  for (int k = 0; k < 64; ++k) {
    for (int ah = 0; ah <= 10; ++ah) {
      jpeg_scan_info scan{};
      scan.comps_in_scan = 1;
      scan.component_index[0] = 0;
      scan.Ss = k;
      scan.Se = k;
      scan.Ah = ah == 0 ? 0 : 11 - ah;
      scan.Al = 10 - ah;
      script.push_back(scan);
    }
  }
  cinfo.scan_info = script.data();
  cinfo.num_scans = static_cast<int>(script.size());
  jpeg_start_compress(&cinfo, TRUE);
  std::vector<unsigned char> row(16);
  for (int y = 0; y < 16; ++y) {
    for (int x = 0; x < 16; ++x) row[x] = static_cast<unsigned char>(x * 13 + y * 7);
    JSAMPROW rows[1] = {row.data()};
    jpeg_write_scanlines(&cinfo, rows, 1);
  }
  jpeg_finish_compress(&cinfo);
  jpeg_destroy_compress(&cinfo);
  std::string jpeg(reinterpret_cast<const char*>(out), size);
  std::free(out);
  return jpeg;
}

// A progressive JPEG's scans are counted: a valid one with more than kMaxJpegScans scans is
// refused before libjpeg goes over the image that many times. (Repeating a scan of a real
// file no longer reaches the count: libjpeg warns of the inconsistent progression first.)
TEST(DecodeTest, RefusesJpegsWithTooManyScans) {
  const std::string many = JpegWith704Scans();
  size_t scans = 0;
  for (size_t at = many.find("\xFF\xDA"); at != std::string::npos;
       at = many.find("\xFF\xDA", at + 2)) {
    ++scans;
  }
  ASSERT_EQ(scans, 704u);
  absl::StatusOr<RgbImage> image = DecodeImage(many);
  ASSERT_FALSE(image.ok());
  EXPECT_THAT(image.status().message(), HasSubstr("more than 500 progressive scans"));

  // The repeated-scan file of before: refused for its progression.
  const std::string jpeg = testing::ReadFile(DecodeCasePath("progressive.jpg"));
  const size_t last_scan = jpeg.rfind("\xFF\xDA");
  ASSERT_NE(last_scan, std::string::npos);
  ASSERT_EQ(jpeg.substr(jpeg.size() - 2), "\xFF\xD9");
  const std::string scan = jpeg.substr(last_scan, jpeg.size() - 2 - last_scan);
  std::string repeated = jpeg.substr(0, jpeg.size() - 2);
  for (int i = 0; i < 3; ++i) repeated += scan;
  repeated += "\xFF\xD9";
  absl::StatusOr<RgbImage> again = DecodeImage(repeated);
  ASSERT_FALSE(again.ok());
  EXPECT_THAT(again.status().message(), HasSubstr("corrupt JPEG"));
}

// torchvision parity on the fixture images: decode + Resize(256) + CenterCrop(224) + ToTensor
// against ref/pre_<name>.npy made by PIL and torchvision.
TEST(PreprocessParityTest, MatchesTorchvisionOnFixtureImages) {
  namespace fs = std::filesystem;
  const std::string dir = testing::FixtureDir("tiny");
  ASSERT_TRUE(fs::is_directory(dir + "/images")) << "missing fixtures: " << dir << "/images";
  int count = 0;
  double worst = 0;
  std::vector<fs::path> files;
  for (const auto& entry : fs::directory_iterator(dir + "/images")) files.push_back(entry.path());
  std::sort(files.begin(), files.end());
  for (const fs::path& path : files) {
    const std::string name = path.stem().string();
    absl::StatusOr<RgbImage> image = DecodeImage(testing::ReadFile(path.string()));
    ASSERT_TRUE(image.ok()) << path << ": " << image.status();
    const NpyArray ref = testing::LoadNpy(dir + "/ref/pre_" + name + ".npy");
    ASSERT_EQ(ref.shape, (Shape{3, 224, 224})) << name;
    std::vector<float> pre(3 * 224 * 224);
    ASSERT_TRUE(PreprocessUnnormalized(*image, EncoderConfig(), pre.data()).ok());
    const double err = testing::MaxAbsError(pre, ref.f32);
    size_t differing = 0;
    for (size_t i = 0; i < pre.size(); ++i) differing += pre[i] != ref.f32[i];
    std::printf("  %-24s %4dx%-4d max abs error %.6f (%.2f/255), %zu of %zu values differ\n",
                path.filename().c_str(), image->width, image->height, err, err * 255, differing,
                pre.size());
    EXPECT_LE(err, 2.0 / 255) << name;
    EXPECT_EQ(differing, 0u) << name << ": decoding or resizing differs from PIL's";
    worst = std::max(worst, err);
    ++count;
  }
  EXPECT_GE(count, 4) << "expected several fixture images in " << dir << "/images";
  ::testing::Test::RecordProperty("max_abs_error_x255", std::to_string(worst * 255));
}

}  // namespace
}  // namespace diffclone
