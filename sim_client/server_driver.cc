#include "sim_client/server_driver.h"

#include "absl/strings/str_cat.h"

namespace diffclone::sim {

absl::StatusOr<std::unique_ptr<ServerDriver>> ServerDriver::Create(
    client::PolicyClient* client, OffscreenRenderer* renderer, const ServerDriverOptions& options) {
  absl::StatusOr<v1::ModelInfo> info = client->GetModelInfo();
  if (!info.ok()) return info.status();
  const std::string model = info->name();
  if (info->joint_dim() != kArmJoints || info->action_dim() != kArmJoints) {
    return absl::FailedPreconditionError(
        absl::StrCat("model ", model, " takes ", info->joint_dim(), " joint positions and gives ",
                     info->action_dim(), " targets; the Panda needs 7 and 7"));
  }
  if (!info->has_encoder()) {
    return absl::FailedPreconditionError(
        absl::StrCat("model ", model, " has no image encoder; the simulation sends images"));
  }
  auto driver = std::unique_ptr<ServerDriver>(new ServerDriver());
  driver->client_ = client;
  driver->renderer_ = renderer;
  driver->options_ = options;
  driver->horizon_ = info->horizon();
  driver->execute_steps_ =
      options.execute_steps > 0 ? options.execute_steps : info->execute_steps();
  if (driver->execute_steps_ < 1 || driver->execute_steps_ > driver->horizon_) {
    return absl::InvalidArgumentError(absl::StrCat("execute_steps ", driver->execute_steps_,
                                                   " must be in [1, ", driver->horizon_,
                                                   "], the model's horizon"));
  }
  if (options.ask_early_steps < 0 || options.ask_early_steps >= driver->execute_steps_ ||
      options.ask_early_steps + driver->execute_steps_ > driver->horizon_) {
    return absl::InvalidArgumentError(
        absl::StrCat("ask_early_steps ", options.ask_early_steps, " must be below execute_steps (",
                     driver->execute_steps_, ") and leave execute_steps rows of the horizon (",
                     driver->horizon_, ") after it"));
  }
  return driver;
}

absl::Status ServerDriver::Begin(PourEnv&) {
  queue_.clear();
  if (pending_.valid()) (void)pending_.get();  // A call left over from an aborted episode.
  steps_since_ask_ = 0;
  latencies_ms_.clear();
  return absl::OkStatus();
}

absl::Status ServerDriver::Ask(PourEnv& env) {
  absl::StatusOr<Frame> frame = renderer_->Render(env.data(), options_.camera);
  if (!frame.ok()) return frame.status();
  const PourObservation observation = env.Observe();
  client::Observation request;
  request.joint_positions = observation.joint_positions;
  request.image = client::RgbImageView{frame->width, frame->height, frame->rgb};
  pending_ = client_->ActAsync(request);  // Copies the image before it returns.
  steps_since_ask_ = 0;
  return absl::OkStatus();
}

absl::StatusOr<ArmPose> ServerDriver::Act(PourEnv& env) {
  if (queue_.empty()) {
    if (!pending_.valid()) {
      if (absl::Status s = Ask(env); !s.ok()) return s;
    }
    absl::StatusOr<client::ActionChunk> chunk = pending_.get();
    if (!chunk.ok()) return chunk.status();
    latencies_ms_.push_back(chunk->latency_ms);
    if (chunk->horizon < steps_since_ask_ + execute_steps_ || chunk->action_dim != kArmJoints) {
      return absl::InternalError(absl::StrCat("the server sent a ", chunk->horizon, " x ",
                                              chunk->action_dim, " chunk; expected ", horizon_,
                                              " x ", kArmJoints));
    }
    // Rows before steps_since_ask_ were meant for steps the arm has already taken.
    for (int row = steps_since_ask_; row < steps_since_ask_ + execute_steps_; ++row) {
      ArmPose q;
      for (int j = 0; j < kArmJoints; ++j) q[j] = chunk->at(row, j);
      queue_.push_back(q);
    }
  }
  if (options_.ask_early_steps > 0 && !pending_.valid() &&
      static_cast<int>(queue_.size()) == options_.ask_early_steps) {
    if (absl::Status s = Ask(env); !s.ok()) return s;
  }
  const ArmPose targets = queue_.front();
  queue_.pop_front();
  ++steps_since_ask_;
  return targets;
}

std::vector<double> ServerDriver::TakeLatenciesMs() { return std::move(latencies_ms_); }

}  // namespace diffclone::sim
