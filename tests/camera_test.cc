// client/camera: camera sources (video files, image folders, streams, devices) and the image
// helpers. Every input is made here, in a temporary directory. Waits poll with generous
// timeouts, so a slow shared machine makes the tests slower, not flaky.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/videoio.hpp>

#include "absl/status/status.h"
#include "absl/strings/match.h"
#include "client/camera/camera_source.h"
#include "client/camera/camera_spec.h"
#include "client/camera/image_codec.h"
#include "tests/test_util.h"

namespace diffclone::camera {
namespace {

namespace fs = std::filesystem;
using std::chrono::milliseconds;
using std::chrono::seconds;
using ::testing::HasSubstr;
using ::testing::Not;

constexpr auto kTimeout = seconds(10);  // Generous: the machine may be slow and shared.

// Distinct solid colours, RGB; red and blue swap under a BGR mix-up.
struct Rgb {
  uint8_t r, g, b;
};
constexpr Rgb kColors[] = {{255, 0, 0},   {0, 255, 0},   {0, 0, 255},    {255, 255, 0},
                           {255, 0, 255}, {0, 255, 255}, {128, 128, 128}};
constexpr int kNumColors = sizeof(kColors) / sizeof(kColors[0]);

cv::Mat SolidBgr(int width, int height, Rgb c) {
  return cv::Mat(height, width, CV_8UC3, cv::Scalar(c.b, c.g, c.r));
}

// The colour the frame's centre pixel is nearest to (JPEG in a video moves it a little), or -1
// when it is near none.
int ColorIndex(const RgbFrame& f) {
  const int x = f.width / 2, y = f.height / 2;
  for (int i = 0; i < kNumColors; ++i) {
    if (std::abs(f.at(x, y, 0) - kColors[i].r) < 40 &&
        std::abs(f.at(x, y, 1) - kColors[i].g) < 40 &&
        std::abs(f.at(x, y, 2) - kColors[i].b) < 40) {
      return i;
    }
  }
  return -1;
}

class CameraTest : public ::testing::Test {
 protected:
  // An MJPG .avi of `frames` solid frames, frame i in kColors[i].
  std::string MakeVideo(int frames, double fps = 30, int width = 64, int height = 48) {
    const std::string path = (dir_ / "video.avi").string();
    cv::VideoWriter writer(path, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), fps,
                           cv::Size(width, height));
    EXPECT_TRUE(writer.isOpened()) << "cannot write " << path;
    for (int i = 0; i < frames; ++i) writer.write(SolidBgr(width, height, kColors[i]));
    writer.release();
    return path;
  }

  // A folder of 40x30 PNGs 0.png..6.png in kColors, except 2.jpg: corrupt. Also files the
  // folder source must ignore.
  std::string MakeFolder() {
    const fs::path folder = dir_ / "frames";
    fs::create_directories(folder / "sub.png");  // A directory, not an image.
    for (int i = 0; i < kNumColors; ++i) {
      if (i == 2) {
        std::ofstream(folder / "2.jpg") << "\xff\xd8 this is not a JPEG";
      } else {
        EXPECT_TRUE(cv::imwrite((folder / (std::to_string(i) + ".png")).string(),
                                SolidBgr(40, 30, kColors[i])));
      }
    }
    std::ofstream(folder / "notes.txt") << "not an image";
    return folder.string();
  }

  const diffclone::testing::TempDir temp_;
  const fs::path dir_ = temp_.path();
};

// Frames until `source` reports an error or `enough` frames have been seen; each is checked
// with `check`. Returns the error (OK when enough frames came).
template <typename Check>
absl::Status Collect(const CameraSource& source, int64_t enough, Check check) {
  const auto give_up = std::chrono::steady_clock::now() + kTimeout;
  int64_t last = 0;
  while (last < enough) {
    if (std::chrono::steady_clock::now() > give_up) return absl::DeadlineExceededError("slow");
    absl::StatusOr<CapturedFrame> frame = source.WaitForFrame(last, kTimeout);
    if (!frame.ok()) return frame.status();
    EXPECT_GT(frame->sequence, last);
    last = frame->sequence;
    check(*frame);
  }
  return absl::OkStatus();
}

TEST_F(CameraTest, VideoFileLoopsInOrderInRgb) {
  const std::string path = MakeVideo(6);
  absl::StatusOr<std::unique_ptr<CameraSource>> camera = CameraSource::Open({.spec = path});
  ASSERT_TRUE(camera.ok()) << camera.status();
  EXPECT_EQ((*camera)->kind(), CameraSpec::Kind::kVideoFile);
  EXPECT_THAT((*camera)->description(), HasSubstr("6 frames, 64x48 @ 30 fps, looping"));
  std::chrono::steady_clock::time_point previous{};
  bool looped = false;
  const absl::Status s = Collect(**camera, 14, [&](const CapturedFrame& f) {
    EXPECT_EQ(f.image.width, 64);
    EXPECT_EQ(f.image.height, 48);
    EXPECT_EQ(f.image.rgb.size(), 64u * 48 * 3);
    // Every frame reads, so the position follows from the sequence; the colour proves it.
    EXPECT_EQ(f.position, (f.sequence - 1) % 6);
    EXPECT_EQ(ColorIndex(f.image), f.position) << "frame #" << f.sequence;
    EXPECT_GE(f.capture_time, previous);
    previous = f.capture_time;
    looped |= f.sequence > 6;
  });
  EXPECT_TRUE(s.ok()) << s;
  EXPECT_TRUE(looped);
  EXPECT_EQ((*camera)->decode_failures(), 0);
}

TEST_F(CameraTest, VideoFileEndsWhenNotLooping) {
  const std::string path = MakeVideo(6);
  absl::StatusOr<std::unique_ptr<CameraSource>> camera =
      CameraSource::Open({.spec = path, .fps = 200, .loop = false});
  ASSERT_TRUE(camera.ok()) << camera.status();
  EXPECT_THAT((*camera)->description(), HasSubstr("@ 200 fps, once"));
  const absl::Status s = Collect(**camera, 1000, [&](const CapturedFrame& f) {
    EXPECT_EQ(ColorIndex(f.image), f.position);
    EXPECT_LE(f.sequence, 6);
  });
  EXPECT_EQ(s.code(), absl::StatusCode::kOutOfRange) << s;
  EXPECT_THAT(s.message(), HasSubstr("ended after 6 frames"));
  EXPECT_EQ((*camera)->frames_captured(), 6);
  EXPECT_EQ((*camera)->Latest().status().code(), absl::StatusCode::kOutOfRange);
}

TEST_F(CameraTest, FolderPlaysImagesInNameOrderSkippingBadOnes) {
  const std::string folder = MakeFolder();
  absl::StatusOr<std::unique_ptr<CameraSource>> camera =
      CameraSource::Open({.spec = folder, .fps = 200, .loop = false});
  ASSERT_TRUE(camera.ok()) << camera.status();
  EXPECT_EQ((*camera)->kind(), CameraSpec::Kind::kImageFolder);
  EXPECT_THAT((*camera)->description(), HasSubstr("7 images @ 200 fps, once"));
  std::vector<int64_t> positions;
  const absl::Status s = Collect(**camera, 1000, [&](const CapturedFrame& f) {
    positions.push_back(f.position);
    ASSERT_EQ(f.image.width, 40);
    ASSERT_EQ(f.image.height, 30);
    // PNG is lossless: the exact colour, in RGB order, at every pixel.
    const Rgb c = kColors[f.position];
    for (size_t i = 0; i < f.image.rgb.size(); i += 3) {
      ASSERT_EQ(f.image.rgb[i], c.r);
      ASSERT_EQ(f.image.rgb[i + 1], c.g);
      ASSERT_EQ(f.image.rgb[i + 2], c.b);
    }
  });
  EXPECT_EQ(s.code(), absl::StatusCode::kOutOfRange) << s;
  EXPECT_EQ((*camera)->frames_captured(), 6);
  EXPECT_EQ((*camera)->decode_failures(), 1);
  EXPECT_TRUE(std::is_sorted(positions.begin(), positions.end()));
  EXPECT_THAT(positions, Not(::testing::Contains(2)));
}

TEST_F(CameraTest, FolderLoopsAndCountsEachFailure) {
  const std::string folder = MakeFolder();
  absl::StatusOr<std::unique_ptr<CameraSource>> camera =
      CameraSource::Open({.spec = folder, .fps = 200});
  ASSERT_TRUE(camera.ok()) << camera.status();
  const absl::Status s = Collect(**camera, 13, [&](const CapturedFrame& f) {
    EXPECT_NE(f.position, 2);
    EXPECT_EQ(ColorIndex(f.image), f.position);
  });
  EXPECT_TRUE(s.ok()) << s;
  EXPECT_GE((*camera)->decode_failures(), 2);  // 13 frames: two passes at least.
}

TEST_F(CameraTest, FolderDefaultsToTenFpsAndStopsPromptly) {
  const std::string folder = MakeFolder();
  auto camera = CameraSource::Open({.spec = folder});
  ASSERT_TRUE(camera.ok()) << camera.status();
  EXPECT_THAT((*camera)->description(), HasSubstr("@ 10 fps, looping"));
  ASSERT_TRUE((*camera)->WaitForFrame(0, kTimeout).ok());
  // The thread sleeps between frames; the destructor must not wait the sleep out.
  auto slow = CameraSource::Open({.spec = folder, .fps = 0.1});
  ASSERT_TRUE(slow.ok()) << slow.status();
  absl::StatusOr<CapturedFrame> first = (*slow)->WaitForFrame(0, kTimeout);
  ASSERT_TRUE(first.ok()) << first.status();
  EXPECT_LE(first->capture_time, std::chrono::steady_clock::now());
  // The next one is 10 s away: the wait gives up after its timeout, with the source's name.
  absl::StatusOr<CapturedFrame> second = (*slow)->WaitForFrame(first->sequence, milliseconds(20));
  EXPECT_EQ(second.status().code(), absl::StatusCode::kDeadlineExceeded) << second.status();
  EXPECT_THAT(second.status().message(), HasSubstr("image folder"));
  const auto start = std::chrono::steady_clock::now();
  slow->reset();
  EXPECT_LT(std::chrono::steady_clock::now() - start, seconds(5));
}

TEST_F(CameraTest, LatestNeverBlocksAndIsSafeFromManyThreads) {
  const std::string path = MakeVideo(6, 30);
  auto camera = CameraSource::Open({.spec = path, .fps = 200});
  ASSERT_TRUE(camera.ok()) << camera.status();
  ASSERT_TRUE((*camera)->WaitForFrame(0, kTimeout).ok());
  std::atomic<int> bad{0};
  std::vector<std::thread> readers;
  for (int t = 0; t < 4; ++t) {
    readers.emplace_back([&] {
      for (int i = 0; i < 200; ++i) {
        absl::StatusOr<CapturedFrame> f = (*camera)->Latest();
        if (!f.ok() || ColorIndex(f->image) != f->position) bad.fetch_add(1);
      }
    });
  }
  for (std::thread& t : readers) t.join();
  EXPECT_EQ(bad.load(), 0);
}

TEST_F(CameraTest, StreamIsLiveAndReconnectsAfterALoss) {
  // FFmpeg's file: protocol stands in for a network camera: the stream "drops" at the end of
  // the file, and each reconnect plays it again.
  const std::string url = "file://" + MakeVideo(3);
  auto camera = CameraSource::Open({.spec = url, .reconnect_interval = milliseconds(20)});
  ASSERT_TRUE(camera.ok()) << camera.status();
  EXPECT_EQ((*camera)->kind(), CameraSpec::Kind::kStream);
  EXPECT_THAT((*camera)->description(), HasSubstr("stream file://"));
  absl::StatusOr<CapturedFrame> first = (*camera)->WaitForFrame(0, kTimeout);
  ASSERT_TRUE(first.ok()) << first.status();
  EXPECT_EQ(first->position, -1);
  // Lost between connections: UNAVAILABLE and no stale frame.
  const auto give_up = std::chrono::steady_clock::now() + kTimeout;
  absl::Status lost;
  while (lost.ok() && std::chrono::steady_clock::now() < give_up) {
    absl::StatusOr<CapturedFrame> f = (*camera)->Latest();
    if (!f.ok() && absl::StrContains(f.status().message(), "lost")) lost = f.status();
    std::this_thread::sleep_for(milliseconds(1));
  }
  EXPECT_EQ(lost.code(), absl::StatusCode::kUnavailable) << lost;
  // Frames again after reconnecting: more than one connection's worth.
  absl::StatusOr<CapturedFrame> later = (*camera)->WaitForFrame(3, kTimeout);
  ASSERT_TRUE(later.ok()) << later.status();
  EXPECT_GT(later->sequence, 3);
}

TEST_F(CameraTest, StreamLossIsFinalWithoutReconnect) {
  const std::string url = "file://" + MakeVideo(3);
  auto camera = CameraSource::Open({.spec = url, .reconnect_interval = milliseconds(0)});
  ASSERT_TRUE(camera.ok()) << camera.status();
  const absl::Status s = Collect(**camera, 1000, [](const CapturedFrame&) {});
  EXPECT_EQ(s.code(), absl::StatusCode::kUnavailable) << s;
  EXPECT_THAT(s.message(), HasSubstr("lost"));
  EXPECT_EQ((*camera)->frames_captured(), 3);
}

// The error for `spec` and how long it took.
absl::Status OpenError(const CameraOptions& options, std::chrono::steady_clock::duration* took) {
  const auto start = std::chrono::steady_clock::now();
  absl::StatusOr<std::unique_ptr<CameraSource>> camera = CameraSource::Open(options);
  *took = std::chrono::steady_clock::now() - start;
  return camera.ok() ? absl::OkStatus() : camera.status();
}

TEST_F(CameraTest, OpenErrorsNameTheSpecAndComeBackFast) {
  std::chrono::steady_clock::duration took;
  for (const std::string spec : {"99", "/dev/video99"}) {
    const absl::Status s = OpenError({.spec = spec}, &took);
    EXPECT_EQ(s.code(), absl::StatusCode::kNotFound) << s;
    EXPECT_THAT(s.message(), HasSubstr("no such device /dev/video99"));
    EXPECT_LT(took, seconds(2));
  }
  const std::string missing = (dir_ / "missing.avi").string();
  absl::Status s = OpenError({.spec = missing}, &took);
  EXPECT_EQ(s.code(), absl::StatusCode::kNotFound) << s;
  EXPECT_THAT(s.message(), HasSubstr(missing + "': no such file or directory"));
  EXPECT_LT(took, seconds(2));

  fs::create_directories(dir_ / "empty");
  std::ofstream(dir_ / "empty" / "readme.txt") << "no images here";
  s = OpenError({.spec = (dir_ / "empty").string()}, &took);
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_THAT(s.message(), HasSubstr("not a directory of images"));

  const std::string text = (dir_ / "text.avi").string();
  std::ofstream(text) << "not a video at all";
  s = OpenError({.spec = text}, &took);
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_THAT(s.message(), HasSubstr("text.avi': not a video file"));

  EXPECT_EQ(OpenError({.spec = ""}, &took).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(OpenError({.spec = "0", .fps = -1}, &took).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(OpenError({.spec = "0", .fourcc = "MJPEG"}, &took).code(),
            absl::StatusCode::kInvalidArgument);
}

TEST_F(CameraTest, FolderWithOnlyBadImagesFailsInsteadOfSpinning) {
  fs::create_directories(dir_ / "bad");
  std::ofstream(dir_ / "bad" / "a.jpg") << "garbage";
  std::ofstream(dir_ / "bad" / "b.png") << "garbage";
  auto camera = CameraSource::Open({.spec = (dir_ / "bad").string(), .fps = 200});
  ASSERT_TRUE(camera.ok()) << camera.status();
  const absl::StatusOr<CapturedFrame> f = (*camera)->WaitForFrame(0, kTimeout);
  EXPECT_EQ(f.status().code(), absl::StatusCode::kUnavailable) << f.status();
  EXPECT_THAT(f.status().message(), HasSubstr("no frame of it decodes"));
  EXPECT_EQ((*camera)->decode_failures(), 2);
}

TEST(CameraSpecTest, RedactsPasswordsInUrls) {
  EXPECT_EQ(RedactUrl("rtsp://admin:hunter2@10.0.0.5:554/stream1"),
            "rtsp://admin:***@10.0.0.5:554/stream1");
  EXPECT_EQ(RedactUrl("http://cam.local/mjpg?user=a@b"), "http://cam.local/mjpg?user=a@b");
  EXPECT_EQ(RedactUrl("rtsp://viewer@cam/1"), "rtsp://viewer@cam/1");
  EXPECT_EQ(RedactUrl("/data/run.mp4"), "/data/run.mp4");
}

TEST(CameraSpecTest, ParsesDevicesAndUrls) {
  absl::StatusOr<CameraSpec> url = ResolveCameraSpec("rtsp://u:pw@host/x");
  ASSERT_TRUE(url.ok());
  EXPECT_EQ(url->kind, CameraSpec::Kind::kStream);
  EXPECT_EQ(url->location, "rtsp://u:pw@host/x");
  EXPECT_EQ(url->display, "rtsp://u:***@host/x");
  EXPECT_EQ(ResolveCameraSpec("1234567").status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(CameraStreamTest, UnreachableStreamFailsWithinItsTimeoutWithoutThePassword) {
  const auto start = std::chrono::steady_clock::now();
  auto camera = CameraSource::Open(
      {.spec = "rtsp://user:secret@127.0.0.1:1/cam", .stream_timeout = milliseconds(1000)});
  EXPECT_LT(std::chrono::steady_clock::now() - start, seconds(5));
  ASSERT_FALSE(camera.ok());
  EXPECT_EQ(camera.status().code(), absl::StatusCode::kUnavailable) << camera.status();
  EXPECT_THAT(camera.status().message(), HasSubstr("rtsp://user:***@127.0.0.1:1/cam"));
  EXPECT_THAT(camera.status().message(), Not(HasSubstr("secret")));
}

// ---- image_codec.h ----

RgbFrame Gradient(int width, int height) {
  RgbFrame f{width, height, std::vector<uint8_t>(static_cast<size_t>(width) * height * 3)};
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      uint8_t* p = &f.rgb[(static_cast<size_t>(y) * width + x) * 3];
      p[0] = static_cast<uint8_t>(255 * x / (width - 1));
      p[1] = static_cast<uint8_t>(255 * y / (height - 1));
      p[2] = 96;
    }
  }
  return f;
}

TEST(ImageCodecTest, FromRawChecksSizes) {
  const std::string bytes(4 * 2 * 3, '\x7f');
  absl::StatusOr<RgbFrame> f = FromRaw(4, 2, bytes);
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_EQ(f->width, 4);
  EXPECT_EQ(f->height, 2);
  EXPECT_EQ(f->rgb, std::vector<uint8_t>(24, 0x7f));
  EXPECT_EQ(FromRaw(4, 3, bytes).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(FromRaw(4, 3, bytes).status().message(), HasSubstr("has 36 bytes, got 24"));
  EXPECT_EQ(FromRaw(0, 2, "").status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(FromRaw(-4, -2, bytes).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(ImageCodecTest, JpegRoundTripsWithinTolerance) {
  const RgbFrame image = Gradient(64, 48);
  absl::StatusOr<std::string> jpeg = EncodeJpeg(image.view(), 95);
  ASSERT_TRUE(jpeg.ok()) << jpeg.status();
  EXPECT_EQ(jpeg->substr(0, 2), "\xff\xd8");
  absl::StatusOr<RgbFrame> back = DecodeImage(*jpeg);
  ASSERT_TRUE(back.ok()) << back.status();
  ASSERT_EQ(back->width, 64);
  ASSERT_EQ(back->height, 48);
  double sum = 0;
  int worst = 0;
  for (size_t i = 0; i < image.rgb.size(); ++i) {
    const int d = std::abs(image.rgb[i] - back->rgb[i]);
    sum += d;
    worst = std::max(worst, d);
  }
  EXPECT_LT(sum / image.rgb.size(), 2.0);
  EXPECT_LT(worst, 24);
  // Lower quality: smaller.
  absl::StatusOr<std::string> small = EncodeJpeg(image.view(), 30);
  ASSERT_TRUE(small.ok());
  EXPECT_LT(small->size(), jpeg->size());
}

TEST(ImageCodecTest, JpegKeepsRgbOrder) {
  RgbFrame red{16, 16, {}};
  for (int i = 0; i < 16 * 16; ++i) red.rgb.insert(red.rgb.end(), {230, 10, 20});
  absl::StatusOr<RgbFrame> back = DecodeImage(*EncodeJpeg(red.view(), 90));
  ASSERT_TRUE(back.ok());
  EXPECT_GT(back->at(8, 8, 0), 200);
  EXPECT_LT(back->at(8, 8, 2), 50);
}

TEST(ImageCodecTest, ResizeShortSideKeepsAspect) {
  const RgbFrame landscape = Gradient(640, 480);
  absl::StatusOr<RgbFrame> jpeg_small = DecodeImage(*EncodeJpeg(landscape.view(), 90, 224));
  ASSERT_TRUE(jpeg_small.ok());
  EXPECT_EQ(jpeg_small->width, 299);  // 640 * 224 / 480 = 298.67
  EXPECT_EQ(jpeg_small->height, 224);

  absl::StatusOr<RgbFrame> portrait = ResizeShortSide(Gradient(48, 64).view(), 24);
  ASSERT_TRUE(portrait.ok());
  EXPECT_EQ(portrait->width, 24);
  EXPECT_EQ(portrait->height, 32);
  // INTER_AREA on an exact 2x shrink is the 2x2 mean: the gradient survives.
  EXPECT_NEAR(portrait->at(23, 0, 0), 250, 6);
  EXPECT_NEAR(portrait->at(0, 31, 1), 250, 6);

  absl::StatusOr<RgbFrame> bigger = ResizeShortSide(Gradient(20, 10).view(), 40);
  ASSERT_TRUE(bigger.ok());
  EXPECT_EQ(bigger->width, 80);
  EXPECT_EQ(bigger->height, 40);

  const RgbFrame same = Gradient(30, 20);
  absl::StatusOr<RgbFrame> unchanged = ResizeShortSide(same.view(), 20);
  ASSERT_TRUE(unchanged.ok());
  EXPECT_EQ(unchanged->rgb, same.rgb);
}

TEST(ImageCodecTest, EncodeRefusesBadArguments) {
  const RgbFrame image = Gradient(8, 8);
  EXPECT_EQ(EncodeJpeg(image.view(), 0).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(EncodeJpeg(image.view(), 101).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(EncodeJpeg(image.view(), 90, -1).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ResizeShortSide(Gradient(64, 2).view(), 2000).status().code(),
            absl::StatusCode::kInvalidArgument);  // Long side 64000.
  const RgbView truncated{8, 8, std::span<const uint8_t>(image.rgb).first(100)};
  EXPECT_EQ(EncodeJpeg(truncated).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(ImageCodecTest, DecodeRefusesBadBytesClearly) {
  for (const std::string& bytes : {std::string(), std::string("definitely not an image"),
                                   std::string("\x89PNG\r\n\x1a\n\0\0", 10)}) {
    absl::StatusOr<RgbFrame> f = DecodeImage(bytes);
    EXPECT_EQ(f.status().code(), absl::StatusCode::kInvalidArgument) << f.status();
    EXPECT_THAT(f.status().message(),
                ::testing::AnyOf(HasSubstr("do not decode"), HasSubstr("empty image bytes")));
  }
}

TEST(ImageCodecTest, DecodeMakesRgbFromGreyAndAlpha) {
  std::vector<uint8_t> png;
  ASSERT_TRUE(cv::imencode(".png", cv::Mat(3, 5, CV_8UC1, cv::Scalar(77)), png));
  absl::StatusOr<RgbFrame> grey = DecodeImage({reinterpret_cast<char*>(png.data()), png.size()});
  ASSERT_TRUE(grey.ok()) << grey.status();
  EXPECT_EQ(grey->width, 5);
  EXPECT_EQ(grey->height, 3);
  EXPECT_EQ(grey->rgb, std::vector<uint8_t>(5 * 3 * 3, 77));

  ASSERT_TRUE(cv::imencode(".png", cv::Mat(2, 2, CV_8UC4, cv::Scalar(10, 20, 30, 0)), png));
  absl::StatusOr<RgbFrame> rgba = DecodeImage({reinterpret_cast<char*>(png.data()), png.size()});
  ASSERT_TRUE(rgba.ok()) << rgba.status();
  EXPECT_EQ(rgba->at(1, 1, 0), 30);  // BGRA (10, 20, 30) is RGB (30, 20, 10).
  EXPECT_EQ(rgba->at(1, 1, 2), 10);
}

}  // namespace
}  // namespace diffclone::camera
