#include "client/robot/robot_loop.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <mutex>
#include <thread>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "common/status_macros.h"

namespace diffclone::robot {

namespace {

using Clock = std::chrono::steady_clock;

double MsSince(Clock::time_point t) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t).count();
}

// Cancels the target stream when the loop stops beating for `timeout`.
class Watchdog {
 public:
  Watchdog(absl::Duration timeout, TargetSession* session)
      : timeout_(absl::ToChronoNanoseconds(timeout)), session_(session) {
    Beat();
    thread_ = std::thread([this] { Watch(); });
  }
  ~Watchdog() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      done_ = true;
    }
    wake_.notify_all();
    thread_.join();
  }
  void Beat() { last_beat_.store(Clock::now().time_since_epoch().count()); }
  bool fired() const { return fired_.load(); }
  double stalled_ms() const { return stalled_ms_.load(); }

 private:
  void Watch() {
    std::unique_lock<std::mutex> lock(mu_);
    while (!done_) {
      wake_.wait_for(lock, std::max(timeout_ / 10, Clock::duration(std::chrono::milliseconds(1))));
      const Clock::duration since =
          Clock::now().time_since_epoch() - Clock::duration(last_beat_.load());
      if (!done_ && since > timeout_) {
        stalled_ms_ = std::chrono::duration<double, std::milli>(since).count();
        fired_ = true;
        if (session_ != nullptr) session_->Cancel();
        return;
      }
    }
  }

  const Clock::duration timeout_;
  TargetSession* session_;
  std::atomic<Clock::rep> last_beat_{0};
  std::atomic<bool> fired_{false};
  std::atomic<double> stalled_ms_{0};
  std::mutex mu_;
  std::condition_variable wake_;
  bool done_ = false;
  std::thread thread_;
};

}  // namespace

absl::StatusOr<std::unique_ptr<RobotLoop>> RobotLoop::Create(BridgeClient* bridge,
                                                             const v1::RobotInfo& robot,
                                                             ChunkRequester request,
                                                             FrameGrabber grabber, SessionLog* log,
                                                             const RobotLoopOptions& options) {
  if (!(options.rate_hz > 0) || !std::isfinite(options.rate_hz) || options.rate_hz > 2000) {
    return absl::InvalidArgumentError(
        absl::StrCat("rate_hz: ", options.rate_hz, " is not in (0, 2000]"));
  }
  if (!grabber && !robot.has_camera()) {
    return absl::InvalidArgumentError(absl::StrCat("camera: the bridge (", robot.name(),
                                                   ") has no camera; give a camera source"));
  }
  if (options.jpeg_quality < 0 || options.jpeg_quality > 100) {
    return absl::InvalidArgumentError(
        absl::StrCat("jpeg_quality: ", options.jpeg_quality, " is not in [0, 100]"));
  }
  if (options.image_short_side < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("image_short_side: ", options.image_short_side, " is negative"));
  }
  for (auto [name, d] :
       {std::pair{"watchdog", options.watchdog}, std::pair{"hold_after", options.hold_after},
        std::pair{"state_timeout", options.state_timeout},
        std::pair{"bridge_timeout", options.bridge_timeout},
        std::pair{"state_stall", options.state_stall}}) {
    if (d <= absl::ZeroDuration() || d == absl::InfiniteDuration()) {
      return absl::InvalidArgumentError(
          absl::StrCat(name, ": ", absl::FormatDuration(d), " is not positive and finite"));
    }
  }
  const absl::Duration period = absl::Seconds(1) / options.rate_hz;
  if (options.watchdog <= 2 * period) {
    return absl::InvalidArgumentError(absl::StrCat(
        "watchdog: ", absl::FormatDuration(options.watchdog), " must be longer than two ticks"));
  }
  JointLimits limits{{robot.joint_lower().begin(), robot.joint_lower().end()},
                     {robot.joint_upper().begin(), robot.joint_upper().end()},
                     {robot.max_joint_velocity().begin(), robot.max_joint_velocity().end()}};
  SafetyOptions safety_options = options.safety;
  safety_options.rate_hz = options.rate_hz;
  absl::StatusOr<SafetyFilter> safety = SafetyFilter::Create(limits, safety_options);
  if (!safety.ok()) {
    return absl::Status(safety.status().code(), absl::StrCat("the bridge's limits (", robot.name(),
                                                             "): ", safety.status().message()));
  }
  client::ChunkExecutorOptions executor_options = options.executor;
  executor_options.tick_period = period;
  DC_ASSIGN_OR_RETURN(client::ChunkExecutor executor,
                      client::ChunkExecutor::Create(executor_options));
  return std::unique_ptr<RobotLoop>(new RobotLoop(bridge, std::move(request), std::move(grabber),
                                                  log, options, *std::move(safety),
                                                  std::move(executor)));
}

absl::StatusOr<std::string> RobotLoop::FrameFor(const v1::RobotState& state,
                                                camera::RgbFrame* raw) {
  auto grab = [&]() -> absl::StatusOr<camera::RgbFrame> {
    if (grabber_) return grabber_();
    if (state.image().empty()) return absl::UnavailableError("the bridge sent no image");
    if (state.image_width() > 0 && state.image_height() > 0) {
      return camera::FromRaw(static_cast<int>(state.image_width()),
                             static_cast<int>(state.image_height()), state.image());
    }
    return camera::DecodeImage(state.image());
  };
  DC_ASSIGN_OR_RETURN(camera::RgbFrame frame, grab());
  if (options_.jpeg_quality == 0) {
    if (options_.image_short_side == 0) {
      *raw = std::move(frame);
    } else {
      DC_ASSIGN_OR_RETURN(*raw, camera::ResizeShortSide(frame.view(), options_.image_short_side));
    }
    return std::string();
  }
  return camera::EncodeJpeg(frame.view(), options_.jpeg_quality, options_.image_short_side);
}

absl::StatusOr<RobotSessionSummary> RobotLoop::RunSession(const std::atomic<bool>& stop) {
  RobotSessionSummary summary;
  executor_.Reset();
  const absl::Duration period = absl::Seconds(1) / options_.rate_hz;
  const auto period_ns = absl::ToChronoNanoseconds(period);

  DC_ASSIGN_OR_RETURN(v1::RobotState first, bridge_->GetState(false, options_.bridge_timeout));
  if (first.joint_positions_size() != safety_.joints()) {
    return absl::FailedPreconditionError(
        absl::StrCat("the bridge's state has ", first.joint_positions_size(),
                     " joint positions; its RobotInfo has ", safety_.joints(), " joints"));
  }
  // Until a chunk arrives the arm holds where it is (moved inside the limits' margin).
  const std::vector<double> measured(first.joint_positions().begin(),
                                     first.joint_positions().end());
  MotionState motion = safety_.Start(measured);
  std::vector<double> last_target = motion.position;

  std::unique_ptr<TargetSession> session;
  if (!options_.dry_run) session = bridge_->OpenSession(options_.hold_after);
  Watchdog watchdog(options_.watchdog, session.get());

  const Clock::time_point start = Clock::now();
  Clock::time_point last_state = start;
  // When the state last advanced (its step or timestamp changed), and to what.
  Clock::time_point last_advance = start;
  std::pair<uint64_t, int64_t> last_reading{first.step(), first.timestamp_ns()};
  Clock::time_point retry_after = start;
  absl::Duration backoff = options_.retry_min;
  bool server_up = true;
  Clock::time_point lost_since = start;
  absl::Status failure;
  absl::Status outage_cause;  // The first failed state since the last good one.
  bool bridge_ended = false;

  for (int64_t tick = 0;; ++tick) {
    // Fixed rate: tick k starts at start + k periods; a late start skips to the current tick.
    const Clock::time_point due = start + tick * period_ns;
    if (Clock::now() < due) {
      std::this_thread::sleep_until(due);
    } else if (Clock::now() - due >= period_ns) {
      const int64_t now_tick = (Clock::now() - start) / period_ns;
      summary.late_ticks += now_tick - tick;
      tick = now_tick;
    }
    watchdog.Beat();
    if (stop.load()) {
      summary.end_reason = "stopped";
      break;
    }
    if (Clock::now() - start >= absl::ToChronoNanoseconds(options_.duration)) {
      summary.end_reason = absl::StrCat("ran for ", absl::FormatDuration(options_.duration));
      break;
    }
    const Clock::time_point tick_start = Clock::now();
    ++summary.ticks;

    // The state, and the camera frame with it when the executor wants an observation.
    const bool want = executor_.WantsObservation(tick) && tick_start >= retry_after;
    absl::StatusOr<v1::RobotState> state =
        bridge_->GetState(want && !grabber_, options_.state_timeout);
    if (state.ok() && state->joint_positions_size() != safety_.joints()) {
      state = absl::InternalError(
          absl::StrCat("the state has ", state->joint_positions_size(), " joint positions"));
    }
    if (state.ok() && (state->step() != 0 || state->timestamp_ns() != 0)) {
      const std::pair<uint64_t, int64_t> reading{state->step(), state->timestamp_ns()};
      if (reading != last_reading) {
        last_reading = reading;
        last_advance = tick_start;
      } else if (tick_start - last_advance > absl::ToChronoNanoseconds(options_.state_stall)) {
        state = absl::UnavailableError(absl::StrCat(
            "the state has not advanced for ",
            absl::FormatDuration(absl::FromChrono(tick_start - last_advance)), " (step ",
            reading.first, ", timestamp_ns ", reading.second, "): is the driver hung?"));
      }
    }
    nlohmann::json tick_log = {{"tick", tick}, {"t_ms", MsSince(start)}};
    if (!state.ok()) {
      ++summary.state_failures;
      // What began this outage: later failures (a timeout on a loaded machine) may hide it.
      if (outage_cause.ok()) outage_cause = state.status();
      if (log_ != nullptr)
        log_->Write(
            "event",
            {{"tick", tick}, {"event", "state_failed"}, {"status", state.status().ToString()}});
      if (tick_start - last_state > absl::ToChronoNanoseconds(options_.bridge_timeout)) {
        failure = absl::UnavailableError(absl::StrCat(
            "the bridge ", bridge_->target(), " gave no state for ",
            absl::FormatDuration(options_.bridge_timeout), ": ", outage_cause.message(),
            outage_cause == state.status()
                ? ""
                : absl::StrCat(" (last: ", state.status().message(), ")")));
        break;
      }
    } else {
      last_state = tick_start;
      outage_cause = absl::OkStatus();
      tick_log["q"] = state->joint_positions();
      tick_log["step"] = state->step();
    }

    if (want && state.ok()) {
      camera::RgbFrame raw;
      absl::StatusOr<std::string> jpeg = FrameFor(*state, &raw);
      if (!jpeg.ok()) {
        ++summary.bad_frames;
        if (log_ != nullptr)
          log_->Write(
              "event",
              {{"tick", tick}, {"event", "bad_frame"}, {"status", jpeg.status().ToString()}});
      } else {
        std::vector<double> q(state->joint_positions().begin(), state->joint_positions().end());
        client::Observation observation{.joint_positions = q};
        const client::ChunkExecutor::Prefix prefix = executor_.PrefixFor(tick);
        observation.prefix_actions = prefix.actions;
        observation.soft_overlap_steps = prefix.soft_rows;
        observation.priority = executor_.PriorityFor(tick);
        if (options_.jpeg_quality == 0) {
          observation.image = client::RgbImageView{raw.width, raw.height, raw.rgb};
        } else {
          observation.encoded_image = std::span<const uint8_t>(
              reinterpret_cast<const uint8_t*>(jpeg->data()), jpeg->size());
          if (log_ != nullptr) log_->SaveFrame(tick, *jpeg);  // When it keeps frames.
        }
        executor_.Submit(tick, request_(observation));  // The request copies what it sends.
        tick_log["asked"] = true;
      }
    }

    // Tick fails only with a wait, which the loop never gives.
    DC_ASSIGN_OR_RETURN(client::TickTarget next, executor_.Tick(tick));
    if (next.call_latency_ms.has_value()) {
      if (next.call_status.ok()) {
        ++summary.chunks;
        summary.latencies_ms.push_back(*next.call_latency_ms);
        backoff = options_.retry_min;
        if (!server_up && log_ != nullptr) {
          log_->Write("event",
                      {{"tick", tick}, {"event", "server_back"}, {"lost_ms", MsSince(lost_since)}});
        }
        server_up = true;
        if (log_ != nullptr) {
          log_->Write("chunk", {{"tick", tick},
                                {"chunk", executor_.chunks_received() - 1},
                                {"latency_ms", *next.call_latency_ms},
                                {"ask_ahead", executor_.ask_ahead_steps()},
                                {"rate", executor_.rate()}});
        }
      } else {
        ++summary.call_failures;
        retry_after = Clock::now() + absl::ToChronoNanoseconds(backoff);
        backoff = std::min(backoff * 2, options_.retry_max);
        if (server_up) {
          ++summary.server_lost;
          lost_since = Clock::now();
        }
        server_up = false;
        if (log_ != nullptr) {
          log_->Write(
              "event",
              {{"tick", tick}, {"event", "call_failed"}, {"status", next.call_status.ToString()}});
        }
      }
    }

    // This tick's target: the chunk's row, or the last safe target held.
    const bool holding = !next.target.has_value();
    if (holding) ++summary.hold_ticks;
    if (next.source == client::TargetSource::kOverrun) ++summary.overrun_ticks;
    const FilteredTarget safe =
        holding ? safety_.Hold(&motion) : safety_.Apply(*next.target, &motion);
    summary.clamped_ticks += safe.clamped;
    summary.rate_limited_ticks += safe.rate_limited;
    summary.rejected_ticks += safe.rejected;
    last_target = safe.target;

    if (session != nullptr && !session->Write(last_target, static_cast<uint64_t>(tick), holding)) {
      bridge_ended = true;  // Finish says whether it ended the session or it broke.
      break;
    }
    if (log_ != nullptr) {
      tick_log["work_ms"] = MsSince(tick_start);  // Of the period: state, ask, filter, send.
      tick_log["target"] = last_target;
      // What the filter was given, where it changed it: the policy's motion and the filter's
      // share of it can be told apart from the log alone.
      if (safe.rate_limited || safe.clamped) tick_log["proposed"] = *next.target;
      tick_log["source"] = client::TargetSourceName(next.source);
      if (next.chunk >= 0) {
        tick_log["chunk"] = next.chunk;
        tick_log["row"] = next.row;
      }
      if (safe.clamped) tick_log["clamped"] = true;
      if (safe.rate_limited) tick_log["rate_limited"] = true;
      if (safe.rejected) tick_log["rejected"] = true;
      log_->Write("tick", std::move(tick_log));
    }
  }

  const bool watchdog_fired = watchdog.fired();
  if (session != nullptr) {
    absl::StatusOr<v1::StreamTargetsSummary> ended = session->Finish();
    if (watchdog_fired) {
      return absl::AbortedError(absl::StrFormat(
          "watchdog: the control loop stalled for %.0f ms (limit %s); the target stream was "
          "cancelled and the bridge holds the arm",
          watchdog.stalled_ms(), absl::FormatDuration(options_.watchdog)));
    }
    if (!ended.ok()) return ended.status();
    if (bridge_ended) {
      summary.end_reason = ended->reason().empty() ? "the bridge ended the session"
                                                   : absl::StrCat("bridge: ", ended->reason());
    }
  }
  if (!failure.ok()) return failure;
  return summary;
}

}  // namespace diffclone::robot
