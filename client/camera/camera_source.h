// CameraSource: the newest frame of a camera, a stream, a video file or an image folder, for a
// robot's fixed-rate control loop.
//
// A background thread keeps reading, so Latest() never waits for the camera: it copies the
// newest frame out and returns. Video files and folders play at a frame rate (the file's own,
// or the options'), as a camera would deliver them, and loop or end.
//
//   auto camera = CameraSource::Open({.spec = "0", .width = 640, .height = 480, .fps = 30});
//   if (!camera.ok()) ...                      // names the spec and what is wrong
//   (*camera)->WaitForFrame(0, std::chrono::seconds(5));     // at start-up
//   absl::StatusOr<CapturedFrame> frame = (*camera)->Latest();  // each control tick
//
// Latest() errors: UNAVAILABLE before the first frame and while a device or stream is lost
// (it reconnects: see CameraOptions::reconnect_interval), OUT_OF_RANGE once a non-looping file
// or folder has shown its last frame. A stalled device that still reports no error keeps
// returning its last frame: check capture_time against the tick for staleness.
//
// Thread-safe. The destructor stops the thread; a device or stream blocked in a read is waited
// for (the backend's read timeout; CameraOptions::stream_timeout for streams).
#ifndef DIFFCLONE_CLIENT_CAMERA_CAMERA_SOURCE_H_
#define DIFFCLONE_CLIENT_CAMERA_CAMERA_SOURCE_H_

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/camera/camera_spec.h"
#include "client/camera/image_codec.h"

namespace diffclone::camera {

struct CameraOptions {
  // What to open (camera_spec.h): "0" or "/dev/video0", "rtsp://host/path", "run.mp4",
  // "frames/" (a folder of images).
  std::string spec{};
  // Devices: the capture size and rate to ask the driver for (0: its default). The driver may
  // pick something else; description() says what it gave.
  int width = 0;
  int height = 0;
  // Devices: the rate asked for (0: the driver's). Video files: the playback rate (0: the
  // file's own, 10 when it has none). Folders: the playback rate (0: 10).
  double fps = 0;
  // Devices: the pixel format asked for, four characters ("MJPG": most USB cameras need it for
  // 720p at 30 fps). Empty: the driver's.
  std::string fourcc{};
  // Video files and folders: start again after the last frame. False: OUT_OF_RANGE after it.
  bool loop = true;
  // Streams (FFmpeg): how long connecting, and then each read, may take before the stream is
  // lost, so a dead camera neither hangs Open nor stops the thread for long.
  std::chrono::milliseconds stream_timeout{5000};
  // Devices and streams: after a loss, reopen this often until it works. 0: a loss is final.
  std::chrono::milliseconds reconnect_interval{1000};
};

struct CapturedFrame {
  RgbFrame image{};
  // When the frame was read (a device: when its read returned).
  std::chrono::steady_clock::time_point capture_time{};
  // 1 for the source's first frame, +1 for every frame after it: a tick that sees the same
  // sequence as the previous one got no new frame.
  int64_t sequence = 0;
  // Video files and folders: the frame's index in the file or folder (from 0, again from 0
  // on each loop; a folder counts skipped files too). Devices and streams: -1.
  int64_t position = -1;
};

class CameraSource {
 public:
  // Resolves the spec, opens it and starts the thread. Errors name the spec: NOT_FOUND (no such
  // file or device), INVALID_ARGUMENT (bad options, a folder without images, a file no backend
  // reads), UNAVAILABLE (a device or stream that cannot be opened). A missing device fails
  // without asking the driver.
  static absl::StatusOr<std::unique_ptr<CameraSource>> Open(const CameraOptions& options);
  ~CameraSource();
  CameraSource(const CameraSource&) = delete;
  CameraSource& operator=(const CameraSource&) = delete;

  // The newest frame, at once.
  absl::StatusOr<CapturedFrame> Latest() const;
  // The newest frame once its sequence is above `after_sequence`; waits at most `timeout`
  // (DEADLINE_EXCEEDED, with the source's state). Returns early when the source has ended or
  // is lost for good; waits through a loss it is reconnecting from.
  absl::StatusOr<CapturedFrame> WaitForFrame(int64_t after_sequence,
                                             std::chrono::milliseconds timeout) const;

  // "V4L2 device /dev/video0 (640x480 @ 30 fps)", "video file run.mp4 (300 frames @ 30 fps,
  // looping)", ...; a URL's password is left out.
  std::string description() const { return description_; }
  CameraSpec::Kind kind() const { return kind_; }
  // Frames published so far (the last sequence).
  int64_t frames_captured() const { return frames_captured_.load(); }
  // Frames read but not decodable, skipped: folder images that fail to decode (each time they
  // come round), empty frames from a device.
  int64_t decode_failures() const { return decode_failures_.load(); }

 private:
  struct Reader;  // The OpenCV side: a VideoCapture or the folder's files.
  enum class Read { kFrame, kBadFrame, kEnd, kLost };

  CameraSource(const CameraOptions& options, std::unique_ptr<Reader> reader,
               std::string description, double playback_fps);
  void Run();
  void RunLoop();
  // Waits until `deadline` or Stop; false when stopping.
  bool SleepUntil(std::chrono::steady_clock::time_point deadline);
  void Publish(RgbFrame image, std::chrono::steady_clock::time_point time, int64_t position);
  void SetState(absl::Status state, bool final);

  const CameraOptions options_;
  const CameraSpec::Kind kind_;           // Declared before reader_: set from the reader it takes.
  const std::unique_ptr<Reader> reader_;  // Used by the thread only, once it has started.
  const std::string description_;
  const double playback_fps_;  // Files and folders; 0 for devices and streams.

  mutable std::mutex mu_;
  mutable std::condition_variable changed_;      // A frame, a state change, or Stop.
  std::shared_ptr<const CapturedFrame> latest_;  // Under mu_; null when none (or lost).
  absl::Status state_;     // Under mu_: OK, or why there is no frame (ended, lost).
  bool final_ = false;     // Under mu_: state_ will not change any more.
  bool stopping_ = false;  // Under mu_.
  std::atomic<int64_t> frames_captured_{0};
  std::atomic<int64_t> decode_failures_{0};
  std::thread thread_;  // Runs Run(); started by the constructor, joined by the destructor.
};

}  // namespace diffclone::camera

#endif  // DIFFCLONE_CLIENT_CAMERA_CAMERA_SOURCE_H_
