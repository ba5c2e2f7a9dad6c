#include "client/camera/camera_source.h"

#include <algorithm>
#include <cmath>
#include <exception>
#include <filesystem>
#include <string>
#include <utility>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/videoio.hpp>
#include <opencv2/videoio/registry.hpp>

#include "absl/strings/str_cat.h"
#include "client/camera/cv_image.h"
#include "common/status_macros.h"

namespace diffclone::camera {

using Clock = std::chrono::steady_clock;

namespace {

// A device that keeps handing out empty frames this many times in a row is treated as lost,
// rather than spinning.
constexpr int kMaxBadFramesInRow = 30;
constexpr double kMaxFps = 1000;
constexpr double kDefaultPlaybackFps = 10;

std::string FourccText(double value) {
  const auto code = static_cast<uint32_t>(value);
  std::string text;
  for (int i = 0; i < 4; ++i) {
    const char c = static_cast<char>((code >> (8 * i)) & 0xff);
    if (c < 32 || c > 126) return "";
    text += c;
  }
  return text;
}

absl::Status CheckOptions(const CameraOptions& o) {
  const auto bad = [&](const std::string& what) {
    return absl::InvalidArgumentError(absl::StrCat("camera '", RedactUrl(o.spec), "': ", what));
  };
  if (o.width < 0 || o.height < 0 || o.width > kMaxImageSide || o.height > kMaxImageSide) {
    return bad(absl::StrCat("width and height must be in 0..", kMaxImageSide));
  }
  if (!(o.fps >= 0 && o.fps <= kMaxFps)) return bad(absl::StrCat("fps must be in 0..", kMaxFps));
  if (!o.fourcc.empty() && o.fourcc.size() != 4) return bad("fourcc must be 4 characters");
  if (o.stream_timeout.count() <= 0) return bad("stream_timeout must be positive");
  if (o.reconnect_interval.count() < 0) return bad("reconnect_interval must not be negative");
  return absl::OkStatus();
}

}  // namespace

// The OpenCV side, used by Open and then only by the thread. Devices, streams and files read
// through a VideoCapture, folders through imread.
struct CameraSource::Reader {
  struct Result {
    Read what = Read::kEnd;
    cv::Mat bgr{};
    Clock::time_point time{};
    int64_t position = -1;
  };

  Reader(CameraSpec spec, const CameraOptions& options) : spec(std::move(spec)), options(options) {}

  // (Re)opens the capture; folders have nothing to open.
  absl::Status Open() {
    position = 0;
    const std::string name = absl::StrCat("camera '", spec.display, "'");
    switch (spec.kind) {
      case CameraSpec::Kind::kImageFolder:
        return absl::OkStatus();
      case CameraSpec::Kind::kDevice:
        // Checked here too, for reconnects: OpenCV warns on stderr at every failed attempt.
        if (std::error_code ec; !std::filesystem::exists(spec.location, ec)) {
          return absl::UnavailableError(absl::StrCat(name, ": no device ", spec.location));
        }
        if (!capture.open(spec.device_index, cv::CAP_V4L2)) {
          return absl::UnavailableError(
              absl::StrCat(name, ": V4L2 device ", spec.location,
                           " cannot be opened (busy, no permission, or not a capture device)"));
        }
        // The format first: the sizes a driver offers depend on it.
        if (!options.fourcc.empty()) {
          const std::string& f = options.fourcc;
          capture.set(cv::CAP_PROP_FOURCC, cv::VideoWriter::fourcc(f[0], f[1], f[2], f[3]));
        }
        if (options.width > 0) capture.set(cv::CAP_PROP_FRAME_WIDTH, options.width);
        if (options.height > 0) capture.set(cv::CAP_PROP_FRAME_HEIGHT, options.height);
        if (options.fps > 0) capture.set(cv::CAP_PROP_FPS, options.fps);
        return absl::OkStatus();
      case CameraSpec::Kind::kStream: {
        const int ms = static_cast<int>(std::min<int64_t>(options.stream_timeout.count(), 1 << 30));
        if (!capture.open(
                spec.location, cv::CAP_FFMPEG,
                {cv::CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv::CAP_PROP_READ_TIMEOUT_MSEC, ms})) {
          return absl::UnavailableError(
              absl::StrCat(name, ": the stream cannot be opened with FFmpeg within ", ms,
                           " ms (unreachable, refused, or not a video stream)"));
        }
        return absl::OkStatus();
      }
      case CameraSpec::Kind::kVideoFile: {
        const int api =
            cv::videoio_registry::hasBackend(cv::CAP_FFMPEG) ? cv::CAP_FFMPEG : cv::CAP_ANY;
        if (!capture.open(spec.location, api)) {
          return absl::InvalidArgumentError(
              absl::StrCat(name, ": not a video file that OpenCV can read"));
        }
        return absl::OkStatus();
      }
    }
    return absl::InternalError("unknown camera kind");
  }

  // The next frame: blocks as long as a device takes to deliver one.
  Result Next() {
    Result r;
    if (spec.kind == CameraSpec::Kind::kImageFolder) {
      if (position >= static_cast<int64_t>(spec.images.size())) return r;  // kEnd
      r.position = position++;
      r.bgr = cv::imread(spec.images[r.position], cv::IMREAD_COLOR | cv::IMREAD_IGNORE_ORIENTATION);
      r.time = Clock::now();
      r.what = r.bgr.empty() ? Read::kBadFrame : Read::kFrame;
      return r;
    }
    const bool live = spec.kind != CameraSpec::Kind::kVideoFile;
    // grab() then retrieve(): the time is taken when the frame arrived, before decoding it.
    if (!capture.grab()) {
      r.what = live ? Read::kLost : Read::kEnd;
      return r;
    }
    r.time = Clock::now();
    r.position = live ? -1 : position++;
    r.what = capture.retrieve(r.bgr) && !r.bgr.empty() ? Read::kFrame : Read::kBadFrame;
    return r;
  }

  std::string Describe(double playback_fps) const {
    const auto size = [&] {
      return absl::StrCat(static_cast<int>(capture.get(cv::CAP_PROP_FRAME_WIDTH)), "x",
                          static_cast<int>(capture.get(cv::CAP_PROP_FRAME_HEIGHT)));
    };
    const char* loop = options.loop ? "looping" : "once";
    switch (spec.kind) {
      case CameraSpec::Kind::kDevice: {
        const std::string fourcc = FourccText(capture.get(cv::CAP_PROP_FOURCC));
        return absl::StrCat("V4L2 device ", spec.location, " (", size(), " @ ",
                            capture.get(cv::CAP_PROP_FPS), " fps", fourcc.empty() ? "" : ", ",
                            fourcc, ")");
      }
      case CameraSpec::Kind::kStream:
        return absl::StrCat("stream ", spec.display, " (FFmpeg, ", size(), ")");
      case CameraSpec::Kind::kVideoFile:
        return absl::StrCat("video file ", spec.location, " (",
                            static_cast<int64_t>(capture.get(cv::CAP_PROP_FRAME_COUNT)),
                            " frames, ", size(), " @ ", playback_fps, " fps, ", loop, ")");
      case CameraSpec::Kind::kImageFolder:
        return absl::StrCat("image folder ", spec.location, " (", spec.images.size(), " images @ ",
                            playback_fps, " fps, ", loop, ")");
    }
    return "";
  }

  const CameraSpec spec;
  const CameraOptions options;
  cv::VideoCapture capture;
  int64_t position = 0;  // Files and folders: the next frame's index.
};

absl::StatusOr<std::unique_ptr<CameraSource>> CameraSource::Open(const CameraOptions& options) {
  DC_RETURN_IF_ERROR(CheckOptions(options));
  DC_ASSIGN_OR_RETURN(CameraSpec spec, ResolveCameraSpec(options.spec));
  try {
    const CameraSpec::Kind kind = spec.kind;
    auto reader = std::make_unique<Reader>(std::move(spec), options);
    DC_RETURN_IF_ERROR(reader->Open());
    double fps = 0;
    if (kind == CameraSpec::Kind::kVideoFile) {
      const double file_fps = reader->capture.get(cv::CAP_PROP_FPS);
      fps = options.fps > 0                       ? options.fps
            : file_fps > 0 && file_fps <= kMaxFps ? file_fps
                                                  : kDefaultPlaybackFps;
    } else if (kind == CameraSpec::Kind::kImageFolder) {
      fps = options.fps > 0 ? options.fps : kDefaultPlaybackFps;
    }
    std::string description = reader->Describe(fps);
    return std::unique_ptr<CameraSource>(
        new CameraSource(options, std::move(reader), std::move(description), fps));
  } catch (const std::exception& e) {
    return absl::InternalError(
        absl::StrCat("camera '", RedactUrl(options.spec), "': OpenCV failed: ", e.what()));
  }
}

CameraSource::CameraSource(const CameraOptions& options, std::unique_ptr<Reader> reader,
                           std::string description, double playback_fps)
    : options_(options),
      kind_(reader->spec.kind),
      reader_(std::move(reader)),
      description_(std::move(description)),
      playback_fps_(playback_fps) {
  thread_ = std::thread(&CameraSource::Run, this);
}

CameraSource::~CameraSource() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopping_ = true;
  }
  changed_.notify_all();
  thread_.join();
}

absl::StatusOr<CapturedFrame> CameraSource::Latest() const {
  std::shared_ptr<const CapturedFrame> frame;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (!state_.ok()) return state_;
    if (latest_ == nullptr) return absl::UnavailableError(description_ + ": no frame yet");
    frame = latest_;
  }
  return *frame;  // The copy is made outside the lock, so the thread never waits on it.
}

absl::StatusOr<CapturedFrame> CameraSource::WaitForFrame(int64_t after_sequence,
                                                         std::chrono::milliseconds timeout) const {
  std::shared_ptr<const CapturedFrame> frame;
  {
    std::unique_lock<std::mutex> lock(mu_);
    const auto ready = [&] {
      return stopping_ || final_ || (latest_ != nullptr && latest_->sequence > after_sequence);
    };
    // Capped so that now + timeout cannot overflow (milliseconds::max() means "forever").
    changed_.wait_for(
        lock, std::min<std::chrono::milliseconds>(timeout, std::chrono::hours(1 << 20)), ready);
    if (latest_ != nullptr && latest_->sequence > after_sequence) {
      frame = latest_;
    } else if (final_) {
      return state_;
    } else {
      return absl::DeadlineExceededError(absl::StrCat(
          description_, ": no frame after #", after_sequence, " within ", timeout.count(), " ms",
          state_.ok() ? "" : " (", state_.message(), state_.ok() ? "" : ")"));
    }
  }
  return *frame;
}

void CameraSource::Run() {
  try {
    RunLoop();
  } catch (const std::exception& e) {  // cv::Exception, std::bad_alloc.
    SetState(absl::InternalError(absl::StrCat(description_, ": capture failed: ", e.what())),
             /*final=*/true);
  }
}

void CameraSource::RunLoop() {
  const bool paced = playback_fps_ > 0;
  const auto period = paced ? std::chrono::duration_cast<Clock::duration>(
                                  std::chrono::duration<double>(1.0 / playback_fps_))
                            : Clock::duration::zero();
  Clock::time_point deadline = Clock::now();
  int64_t frames_this_pass = 0;  // Since the file or folder was last started.
  int bad_in_row = 0;
  while (true) {
    // Files and folders: each frame is due one period after the previous one, as a camera
    // would deliver it; a device paces itself by blocking in Next().
    if (!SleepUntil(paced ? deadline : Clock::time_point{})) return;
    Reader::Result r = reader_->Next();
    if (r.what == Read::kFrame) {
      absl::StatusOr<RgbFrame> rgb = internal::RgbFromCv(r.bgr);
      if (rgb.ok()) {
        Publish(*std::move(rgb), r.time, r.position);
        ++frames_this_pass;
        bad_in_row = 0;
        // Late (a slow decode, a busy machine): the next frame is due now, and the schedule
        // restarts from there rather than bursting to catch up.
        deadline = std::max(deadline + period, Clock::now());
        continue;
      }
      r.what = Read::kBadFrame;
    }
    if (r.what == Read::kBadFrame) {
      // Skipped without waiting: the next frame takes the bad one's slot.
      decode_failures_.fetch_add(1);
      if (paced || ++bad_in_row < kMaxBadFramesInRow) continue;
      r.what = Read::kLost;
    }
    if (r.what == Read::kEnd) {
      if (frames_this_pass == 0) {
        SetState(absl::UnavailableError(absl::StrCat(description_, ": no frame of it decodes (",
                                                     decode_failures_.load(), " failures)")),
                 /*final=*/true);
        return;
      }
      if (!options_.loop) {
        SetState(absl::OutOfRangeError(absl::StrCat(description_, ": ended after ",
                                                    frames_captured_.load(), " frames")),
                 /*final=*/true);
        return;
      }
      // Reopened rather than seeked: seeking to frame 0 is not exact for every codec.
      frames_this_pass = 0;
      if (absl::Status s = reader_->Open(); !s.ok()) {
        SetState(s, /*final=*/true);
        return;
      }
      continue;
    }
    // Lost: a device unplugged, a stream that stopped.
    bad_in_row = 0;
    reader_->capture.release();
    const bool retry = options_.reconnect_interval.count() > 0;
    SetState(
        absl::UnavailableError(absl::StrCat(
            description_, ": lost (no frame could be read)",
            retry ? absl::StrCat("; reopening every ", options_.reconnect_interval.count(), " ms")
                  : "")),
        /*final=*/!retry);
    if (!retry) return;
    while (true) {
      if (!SleepUntil(Clock::now() + options_.reconnect_interval)) return;
      if (reader_->Open().ok()) break;
      reader_->capture.release();
    }
    SetState(absl::OkStatus(), /*final=*/false);
  }
}

bool CameraSource::SleepUntil(Clock::time_point deadline) {
  std::unique_lock<std::mutex> lock(mu_);
  return !changed_.wait_until(lock, deadline, [&] { return stopping_; });
}

void CameraSource::Publish(RgbFrame image, Clock::time_point time, int64_t position) {
  auto frame = std::make_shared<CapturedFrame>();
  frame->image = std::move(image);
  frame->capture_time = time;
  frame->position = position;
  {
    std::lock_guard<std::mutex> lock(mu_);
    frame->sequence = frames_captured_.load() + 1;
    frames_captured_.store(frame->sequence);
    latest_ = std::move(frame);
  }
  changed_.notify_all();
}

void CameraSource::SetState(absl::Status state, bool final) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    // A frame from before a loss or the end is not the camera's picture now.
    if (!state.ok()) latest_.reset();
    state_ = std::move(state);
    final_ = final;
  }
  changed_.notify_all();
}

}  // namespace diffclone::camera
