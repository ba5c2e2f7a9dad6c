#include "sim_client/sim_robot_bridge.h"

#include <cmath>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/camera/image_codec.h"
#include "common/status_macros.h"

namespace diffclone::sim {

namespace {

using Clock = std::chrono::steady_clock;

// Franka Emika's published joint velocity limits (rad/s).
constexpr std::array<double, kArmJoints> kMaxJointVelocity = {2.175, 2.175, 2.175, 2.175,
                                                              2.61,  2.61,  2.61};

grpc::Status ToGrpc(const absl::Status& s) {
  return grpc::Status(static_cast<grpc::StatusCode>(s.code()), std::string(s.message()));
}

}  // namespace

absl::StatusOr<std::unique_ptr<SimRobotBridge>> SimRobotBridge::Create(
    const SimBridgeOptions& options) {
  if (options.episodes < 0) {
    return absl::InvalidArgumentError(absl::StrCat("episodes: ", options.episodes, " < 0"));
  }
  if (options.jpeg_quality < 0 || options.jpeg_quality > 100) {
    return absl::InvalidArgumentError(
        absl::StrCat("jpeg_quality: ", options.jpeg_quality, " is not in [0, 100]"));
  }
  auto bridge = std::unique_ptr<SimRobotBridge>(new SimRobotBridge(options));
  bridge->hold_after_ = options.hold_after;
  bridge->thread_ = std::thread([b = bridge.get()] { b->Loop(); });
  std::unique_lock<std::mutex> lock(bridge->mu_);
  bridge->changed_.wait(lock, [&] { return bridge->initialized_; });
  if (!bridge->init_status_.ok()) {
    absl::Status status = bridge->init_status_;
    lock.unlock();
    return status;  // The thread has exited; the destructor joins it.
  }
  return bridge;
}

SimRobotBridge::~SimRobotBridge() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopping_ = true;
    changed_.notify_all();
  }
  if (thread_.joinable()) thread_.join();
}

void SimRobotBridge::Loop() {
  auto init = [&]() -> absl::Status {
    DC_ASSIGN_OR_RETURN(std::unique_ptr<PourEnv> env, PourEnv::Create(options_.env));
    DC_ASSIGN_OR_RETURN(
        std::unique_ptr<OffscreenRenderer> renderer,
        OffscreenRenderer::Create(env->model(), options_.width, options_.height, options_.backend));
    env_ = std::move(env);
    renderer_ = std::move(renderer);
    return absl::OkStatus();
  };
  const absl::Status status = init();
  std::unique_lock<std::mutex> lock(mu_);
  init_status_ = status;
  initialized_ = true;
  if (status.ok()) {
    env_->Reset(options_.first_seed);
    current_.seed = options_.first_seed;
  }
  changed_.notify_all();
  if (!status.ok()) return;

  const auto period = std::chrono::duration_cast<Clock::duration>(
      std::chrono::duration<double>(1.0 / options_.env.control_hz));
  Clock::time_point next_step = Clock::now();
  while (true) {
    const bool ticking = options_.realtime && session_open_;
    auto ready = [&] { return stopping_ || !work_.empty(); };
    if (ticking) {
      changed_.wait_until(lock, next_step, ready);
    } else {
      changed_.wait(lock, [&] { return ready() || (options_.realtime && session_open_); });
      next_step = Clock::now();
    }
    while (!work_.empty()) {
      std::function<void()> work = std::move(work_.front());
      work_.pop_front();
      work();
      changed_.notify_all();
    }
    if (stopping_) break;
    if (!ticking || Clock::now() < next_step) continue;
    // The controller's watchdog: no target for hold_after, so hold the arm where it is.
    if (!holding_ && Clock::now() - last_target_ > absl::ToChronoNanoseconds(hold_after_)) {
      const PourObservation now = env_->Observe();
      target_ = now.joint_positions;
      holding_ = true;
      ++current_.watchdog_holds;
    }
    StepLocked(target_);
    next_step += period;
    if (Clock::now() - next_step > 4 * period) next_step = Clock::now();  // Fell behind.
  }
  // The renderer's GL context is this thread's: it goes here.
  renderer_.reset();
  env_.reset();
}

void SimRobotBridge::RunOnSimThread(const std::function<void()>& work) {
  bool done = false;
  std::unique_lock<std::mutex> lock(mu_);
  if (stopping_) return;
  work_.push_back([&] {
    work();
    done = true;
  });
  changed_.notify_all();
  changed_.wait(lock, [&] { return done || stopping_; });
}

void SimRobotBridge::StepLocked(const std::array<double, kArmJoints>& targets) {
  if (env_->done()) return;  // The episode cap was reached: nothing more runs.
  absl::StatusOr<PourStep> step = env_->Step(targets);
  if (!step.ok()) return;  // Targets are checked before they get here.
  current_.applied.push_back(targets);
  current_.length = env_->steps();
  current_.reward = step->reward;
  if (!step->done) return;
  end_reason_ = absl::StrFormat("simulated episode %d (seed %d) over: reward %.1f after %d steps",
                                static_cast<int>(finished_.size()), current_.seed, current_.reward,
                                current_.length);
  ended_session_ = session_id_;
  FinishEpisodeLocked();
}

void SimRobotBridge::FinishEpisodeLocked() {
  current_.done = true;
  finished_.push_back(current_);
  const uint64_t next_seed = current_.seed + 1;
  if (options_.episodes > 0 && static_cast<int>(finished_.size()) >= options_.episodes) {
    return;  // env_ stays done: sessions are refused from now on.
  }
  env_->Reset(next_seed);
  current_ = SimEpisode{};
  current_.seed = next_seed;
}

std::vector<SimEpisode> SimRobotBridge::finished_episodes() const {
  std::lock_guard<std::mutex> lock(mu_);
  return finished_;
}

SimEpisode SimRobotBridge::current_episode() const {
  std::lock_guard<std::mutex> lock(mu_);
  return current_;
}

bool SimRobotBridge::WaitForEpisodes(int n, absl::Duration timeout) const {
  std::unique_lock<std::mutex> lock(mu_);
  return changed_.wait_for(lock, absl::ToChronoNanoseconds(timeout),
                           [&] { return static_cast<int>(finished_.size()) >= n; });
}

grpc::Status SimRobotBridge::GetRobotInfo(grpc::ServerContext*, const v1::GetRobotInfoRequest*,
                                          v1::RobotInfo* info) {
  info->set_name("franka-panda (MuJoCo simulation)");
  for (int j = 0; j < kArmJoints; ++j) {
    info->add_joint_names(absl::StrCat("panda_joint", j + 1));
    info->add_joint_lower(kJointLower[j]);
    info->add_joint_upper(kJointUpper[j]);
    info->add_max_joint_velocity(kMaxJointVelocity[j]);
  }
  info->set_control_rate_hz(options_.realtime ? options_.env.control_hz : 0);
  info->set_has_camera(true);
  info->set_camera_width(static_cast<uint32_t>(options_.width));
  info->set_camera_height(static_cast<uint32_t>(options_.height));
  info->set_lockstep(!options_.realtime);
  return grpc::Status::OK;
}

grpc::Status SimRobotBridge::GetState(grpc::ServerContext*, const v1::GetStateRequest* request,
                                      v1::RobotState* state) {
  absl::Status status;
  RunOnSimThread([&] {
    if (frozen_.has_value()) {
      *state = *frozen_;
    } else {
      for (double q : env_->Observe().joint_positions) state->add_joint_positions(q);
      state->set_timestamp_ns(
          std::chrono::duration_cast<std::chrono::nanoseconds>(Clock::now() - start_).count());
      state->set_step(static_cast<uint64_t>(env_->steps()));
      if (options_.freeze_state_at_step > 0 && env_->steps() >= options_.freeze_state_at_step) {
        frozen_ = *state;
      }
    }
    state->set_session_active(session_open_);
    if (!request->with_image()) return;
    absl::StatusOr<Frame> frame = renderer_->Render(env_->data(), options_.camera);
    if (!frame.ok()) {
      status = frame.status();
      return;
    }
    ++frames_;
    if (options_.corrupt_every_nth_frame > 0 && frames_ % options_.corrupt_every_nth_frame == 0) {
      state->set_image("\xff\xd8 this frame was damaged on the way");  // A JPEG's start only.
      return;
    }
    if (options_.jpeg_quality == 0) {
      state->set_image(frame->rgb.data(), frame->rgb.size());
      state->set_image_width(static_cast<uint32_t>(frame->width));
      state->set_image_height(static_cast<uint32_t>(frame->height));
      return;
    }
    absl::StatusOr<std::string> jpeg =
        camera::EncodeJpeg({frame->width, frame->height, frame->rgb}, options_.jpeg_quality);
    if (!jpeg.ok()) {
      status = jpeg.status();
      return;
    }
    state->set_image(*std::move(jpeg));
  });
  return ToGrpc(status);
}

grpc::Status SimRobotBridge::StreamTargets(grpc::ServerContext*,
                                           grpc::ServerReader<v1::JointTargets>* reader,
                                           v1::StreamTargetsSummary* summary) {
  uint64_t id;
  uint64_t holds_before;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (options_.episodes > 0 && static_cast<int>(finished_.size()) >= options_.episodes) {
      return grpc::Status(
          grpc::StatusCode::FAILED_PRECONDITION,
          absl::StrCat("the simulation has run all its ", options_.episodes, " episodes"));
    }
    if (session_open_) {
      return grpc::Status(grpc::StatusCode::FAILED_PRECONDITION,
                          "a session is already open: one arm takes targets from one client");
    }
    session_open_ = true;
    id = ++session_id_;
    ++current_.sessions;
    hold_after_ = options_.hold_after;
    holds_before = current_.watchdog_holds;
    last_target_ = Clock::now();
    target_ = env_->Observe().joint_positions;  // Read under mu_: the sim thread is waiting.
    holding_ = false;
    changed_.notify_all();  // Real time: start ticking.
  }
  grpc::Status status = grpc::Status::OK;
  uint64_t received = 0;
  bool ended = false;
  for (v1::JointTargets message; !ended && reader->Read(&message);) {
    if (message.positions_size() != kArmJoints) {
      status = grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                            absl::StrCat("positions: ", message.positions_size(),
                                         " values; the Panda has ", kArmJoints, " joints"));
      break;
    }
    std::array<double, kArmJoints> targets;
    for (int j = 0; j < kArmJoints; ++j) {
      targets[j] = message.positions(j);
      if (!std::isfinite(targets[j])) {
        status = grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                              absl::StrCat("positions[", j, "]: ", targets[j], " is not finite"));
        break;
      }
    }
    if (!status.ok()) break;
    ++received;
    if (received == 1 && message.hold_after_ms() > 0) {
      std::lock_guard<std::mutex> lock(mu_);
      hold_after_ = absl::Milliseconds(message.hold_after_ms());
    }
    if (options_.realtime) {
      std::lock_guard<std::mutex> lock(mu_);
      target_ = targets;
      last_target_ = Clock::now();
      holding_ = false;
      ++current_.targets;
      ended = ended_session_ == id;
    } else {
      RunOnSimThread([&] {
        ++current_.targets;
        StepLocked(targets);
        ended = ended_session_ == id;
      });
    }
  }
  std::lock_guard<std::mutex> lock(mu_);
  session_open_ = false;
  summary->set_targets_received(received);
  const bool same_episode = ended_session_ != id;
  summary->set_watchdog_holds(same_episode ? current_.watchdog_holds - holds_before
                                           : finished_.back().watchdog_holds - holds_before);
  if (ended_session_ == id) summary->set_reason(end_reason_);
  return status;
}

}  // namespace diffclone::sim
