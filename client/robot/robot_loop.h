// RobotLoop: diffclone_robot's fixed-rate control loop (docs/hardware.md). Each tick it reads
// the joint state from the RobotBridge, sends an observation to the policy server when the
// ChunkExecutor wants one (latency hidden by asking ahead), takes this tick's target from the
// current chunk, passes it through the SafetyFilter and streams it to the bridge.
//
// What keeps the arm safe when things go wrong:
//   - a chunk that is late: the executor follows the current chunk past execute_steps, then
//     the loop holds: the SafetyFilter keeps the last target, or with acceleration limits
//     (--motion_limits franka) brakes the arm within them and keeps it where it stops;
//   - the server lost: calls fail, the loop holds and keeps asking (backing off up to
//     retry_max), and resumes when the server answers again; the SafetyFilter's motion
//     limits take the arm from where it held to the new chunk's rows without a jump;
//   - a frame that does not decode, or no frame: no observation this tick, try again next;
//   - targets outside the limits, or motion beyond the arm's velocity, acceleration or jerk:
//     clamped and limited by the SafetyFilter;
//   - the loop itself stalling (a hung call, a starved CPU): the watchdog thread cancels the
//     target stream, and the bridge, seeing it break, holds the arm;
//   - a state that stops advancing (neither its step nor its timestamp changes for
//     state_stall: a driver that hung while its last reading is served again) counts as no
//     state;
//   - the bridge silent for bridge_timeout: the session ends with UNAVAILABLE.
#ifndef DIFFCLONE_CLIENT_ROBOT_ROBOT_LOOP_H_
#define DIFFCLONE_CLIENT_ROBOT_ROBOT_LOOP_H_

#include <atomic>
#include <cstdint>
#include <functional>
#include <future>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "client/camera/image_codec.h"
#include "client/chunk_executor.h"
#include "client/policy_client.h"
#include "client/robot/bridge_client.h"
#include "client/robot/safety_filter.h"
#include "client/robot/session_log.h"

namespace diffclone::robot {

struct RobotLoopOptions {
  double rate_hz = 100;
  client::ChunkExecutorOptions executor{.ask_ahead_steps = -1};  // tick_period is set here.
  SafetyOptions safety{};                                        // rate_hz is set here.
  bool dry_run = false;                                    // Compute and record targets, send none.
  absl::Duration duration = absl::InfiniteDuration();      // Per session.
  absl::Duration state_timeout = absl::Milliseconds(100);  // Each GetState's deadline.
  absl::Duration bridge_timeout = absl::Seconds(1);        // No state for this long: give up.
  // The state's step and timestamp_ns unchanged for this long: no state (a frozen driver).
  // Not checked for bridges that leave both at 0.
  absl::Duration state_stall = absl::Milliseconds(250);
  absl::Duration hold_after = absl::Milliseconds(200);  // The bridge's watchdog.
  absl::Duration watchdog = absl::Milliseconds(500);    // The loop's own.
  absl::Duration retry_min = absl::Milliseconds(50);    // After a failed policy call.
  absl::Duration retry_max = absl::Seconds(1);
  int jpeg_quality = 90;     // Frames to the server as JPEG; 0: raw RGB.
  int image_short_side = 0;  // Resize frames so their short side is this (0: as captured).
};

// Where the frames come from when the bridge has no camera: the newest one, at once.
using FrameGrabber = std::function<absl::StatusOr<camera::RgbFrame>()>;
// Sends one observation to the policy server (Act or a Control stream).
using ChunkRequester =
    std::function<std::future<absl::StatusOr<client::ActionChunk>>(const client::Observation&)>;

struct RobotSessionSummary {
  int64_t ticks = 0;
  int64_t chunks = 0;         // Chunks received.
  int64_t call_failures = 0;  // Policy calls that failed.
  int64_t server_lost = 0;    // Times the server went away (calls failing after a chunk).
  int64_t overrun_ticks = 0;  // Ticks past a chunk's execute_steps: its successor was late.
  int64_t hold_ticks = 0;     // Ticks with no chunk row: the last target held.
  int64_t clamped_ticks = 0, rate_limited_ticks = 0, rejected_ticks = 0;
  int64_t bad_frames = 0;            // Frames that did not decode, or none to send.
  int64_t state_failures = 0;        // GetState calls that failed.
  int64_t late_ticks = 0;            // Ticks the loop started late (it skips to the current one).
  std::vector<double> latencies_ms;  // Of the chunks received.
  std::string end_reason;            // Why the session ended.
};

class RobotLoop {
 public:
  // `grabber` empty: frames come from the bridge (RobotInfo.has_camera). `log` may be null.
  // Everything passed must outlive the loop.
  static absl::StatusOr<std::unique_ptr<RobotLoop>> Create(BridgeClient* bridge,
                                                           const v1::RobotInfo& robot,
                                                           ChunkRequester request,
                                                           FrameGrabber grabber, SessionLog* log,
                                                           const RobotLoopOptions& options);

  // One session: until the bridge ends it (OK, with its reason), `duration` passes or `stop`
  // is set (OK), or it fails (the bridge lost, the watchdog). A session the bridge ends with
  // an error returns that error.
  absl::StatusOr<RobotSessionSummary> RunSession(const std::atomic<bool>& stop);

 private:
  RobotLoop(BridgeClient* bridge, ChunkRequester request, FrameGrabber grabber, SessionLog* log,
            const RobotLoopOptions& options, SafetyFilter safety, client::ChunkExecutor executor)
      : bridge_(bridge),
        request_(std::move(request)),
        grabber_(std::move(grabber)),
        log_(log),
        options_(options),
        safety_(std::move(safety)),
        executor_(std::move(executor)) {}

  // The frame to send with `state`, JPEG-encoded unless jpeg_quality is 0.
  absl::StatusOr<std::string> FrameFor(const v1::RobotState& state, camera::RgbFrame* raw);

  BridgeClient* bridge_;
  ChunkRequester request_;
  FrameGrabber grabber_;
  SessionLog* log_;
  RobotLoopOptions options_;
  SafetyFilter safety_;
  client::ChunkExecutor executor_;
};

}  // namespace diffclone::robot

#endif  // DIFFCLONE_CLIENT_ROBOT_ROBOT_LOOP_H_
