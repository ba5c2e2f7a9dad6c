#include "sim_client/server_driver.h"

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone::sim {

absl::Status CheckModelFitsPanda(const v1::ModelInfo& info) {
  const std::string& model = info.name();
  if (info.joint_dim() != kArmJoints || info.action_dim() != kArmJoints) {
    return absl::FailedPreconditionError(
        absl::StrCat("model ", model, " takes ", info.joint_dim(), " joint positions and gives ",
                     info.action_dim(), " targets; the Panda needs 7 and 7"));
  }
  if (!info.has_encoder()) {
    return absl::FailedPreconditionError(
        absl::StrCat("model ", model, " has no image encoder; the simulation sends images"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<ServerDriver>> ServerDriver::Create(
    client::PolicyClient* client, OffscreenRenderer* renderer, const ServerDriverOptions& options) {
  DC_ASSIGN_OR_RETURN(v1::ModelInfo info, client->GetModelInfo());
  DC_RETURN_IF_ERROR(CheckModelFitsPanda(info));
  const int horizon = info.horizon();
  const int execute_steps =
      options.execute_steps > 0 ? options.execute_steps : info.execute_steps();
  if (execute_steps < 1 || execute_steps > horizon) {
    return absl::InvalidArgumentError(absl::StrCat(
        "execute_steps ", execute_steps, " must be in [1, ", horizon, "], the model's horizon"));
  }
  if (options.ask_early_steps < 0 || options.ask_early_steps >= execute_steps ||
      options.ask_early_steps + execute_steps > horizon) {
    return absl::InvalidArgumentError(absl::StrCat(
        "ask_early_steps ", options.ask_early_steps, " must be below execute_steps (",
        execute_steps, ") and leave execute_steps rows of the horizon (", horizon, ") after it"));
  }
  DC_ASSIGN_OR_RETURN(
      client::ChunkExecutor executor,
      client::ChunkExecutor::Create({.execute_steps = execute_steps,
                                     .ask_ahead_steps = options.ask_early_steps,
                                     .continuation = options.continuation,
                                     .blend_steps = options.blend_steps,
                                     .soft_overlap_steps = options.soft_overlap_steps}));
  auto driver = std::unique_ptr<ServerDriver>(new ServerDriver(std::move(executor)));
  driver->client_ = client;
  driver->renderer_ = renderer;
  driver->options_ = options;
  driver->horizon_ = horizon;
  driver->execute_steps_ = execute_steps;
  return driver;
}

absl::Status ServerDriver::Begin(PourEnv&) {
  executor_.Reset();  // Waits for a call left over from an aborted episode.
  latencies_ms_.clear();
  row_steps_.clear();
  last_chunk_ = -1;
  return absl::OkStatus();
}

absl::Status ServerDriver::Ask(PourEnv& env) {
  DC_ASSIGN_OR_RETURN(Frame frame, renderer_->Render(env.data(), options_.camera));
  const PourObservation observation = env.Observe();
  client::Observation request;
  request.joint_positions = observation.joint_positions;
  request.image = client::RgbImageView{frame.width, frame.height, frame.rgb};
  const client::ChunkExecutor::Prefix prefix = executor_.PrefixFor(env.steps());
  request.prefix_actions = prefix.actions;
  request.soft_overlap_steps = prefix.soft_rows;
  executor_.Submit(env.steps(), client_->ActAsync(request));  // Copies the image.
  return absl::OkStatus();
}

absl::StatusOr<ArmPose> ServerDriver::Act(PourEnv& env) {
  const int64_t tick = env.steps();
  if (executor_.WantsObservation(tick)) {
    DC_RETURN_IF_ERROR(Ask(env));
  }
  // Simulated time waits for the chunk: the evaluation measures the policy, not this CPU.
  DC_ASSIGN_OR_RETURN(const client::TickTarget& next,
                      executor_.Tick(tick, absl::InfiniteDuration()));
  if (next.call_latency_ms.has_value()) latencies_ms_.push_back(*next.call_latency_ms);
  if (next.chunk != last_chunk_) {
    last_chunk_ = next.chunk;
    const std::span<const float> rows = executor_.current_actions();
    for (size_t r = 1; r < rows.size() / kArmJoints; ++r) {
      row_steps_.push_back(LargestJointChange(rows.subspan(r * kArmJoints, kArmJoints),
                                              rows.subspan((r - 1) * kArmJoints, kArmJoints)));
    }
  }
  if (!next.target.has_value() || next.target->size() != kArmJoints) {
    return absl::InternalError(absl::StrCat(
        "the server's chunk has no ", kArmJoints, "-joint row for step ", tick,
        next.target.has_value() ? absl::StrCat(" (rows of ", next.target->size(), ")") : ""));
  }
  ArmPose q;
  for (int j = 0; j < kArmJoints; ++j) q[j] = (*next.target)[j];
  return q;
}

std::vector<double> ServerDriver::TakeLatenciesMs() { return std::move(latencies_ms_); }

std::vector<double> ServerDriver::TakeChunkRowSteps() { return std::move(row_steps_); }

}  // namespace diffclone::sim
