#include "client/robot/replay.h"

#include <algorithm>
#include <cmath>

#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/dataset/dataset.h"
#include "common/file.h"
#include "common/status_macros.h"

namespace diffclone::robot {

namespace {

double Percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[static_cast<size_t>(p * (v.size() - 1))];
}

}  // namespace

absl::StatusOr<ReplayReport> ReplayDataset(client::PolicyClient* policy, const std::string& path,
                                           const ReplayOptions& options,
                                           const std::atomic<bool>* stop) {
  if (options.every < 1) {
    return absl::InvalidArgumentError(absl::StrCat("every: ", options.every, " is below 1"));
  }
  if (options.max_frames < 0) {
    return absl::InvalidArgumentError(absl::StrCat("max_frames: ", options.max_frames, " < 0"));
  }
  DC_ASSIGN_OR_RETURN(const dataset::Dataset data, dataset::LoadDataset(path));
  DC_ASSIGN_OR_RETURN(const v1::ModelInfo info, policy->GetModelInfo());

  ReplayReport report;
  report.dataset = path;
  report.format = data.format;
  report.model = info.name();
  report.horizon = static_cast<int>(info.horizon());
  report.action_dim = static_cast<int>(info.action_dim());
  report.execute_steps = static_cast<int>(info.execute_steps());
  const int joint_dim = static_cast<int>(info.joint_dim());
  const int ad = report.action_dim;
  report.mae_per_joint.assign(ad, 0);
  report.mae_per_row.assign(report.horizon, 0);
  double sum_abs = 0, sum_sq = 0, sum_exec = 0;
  long long n_exec = 0;

  for (const dataset::Trajectory& traj : data.trajectories) {
    if (traj.joint_dim != joint_dim || traj.action_dim != ad) {
      return absl::FailedPreconditionError(
          absl::StrCat(path, ": trajectory ", traj.name, " has ", traj.joint_dim, " joints and ",
                       traj.action_dim, " actions; model ", info.name(), " takes ", joint_dim,
                       " and gives ", ad));
    }
    // Images when the model has an encoder and the trajectory has frames; else the
    // precomputed embeddings (a converted TOTO dataset's), which the server takes for any model.
    const bool use_embeddings = !info.has_encoder() || traj.frame_paths.empty();
    if (use_embeddings && traj.embeddings.empty()) {
      return absl::FailedPreconditionError(absl::StrCat(
          "trajectory ", traj.name, " of ", path, " has ",
          traj.frame_paths.empty() ? "no frames" : "frames", " and no precomputed embeddings",
          info.has_encoder() ? "" : absl::StrCat("; model ", info.name(), " needs embeddings")));
    }
    ++report.trajectories;
    for (size_t f = 0; f < traj.frame_steps.size(); f += options.every) {
      if ((stop != nullptr && stop->load()) ||
          (options.max_frames > 0 && report.frames >= options.max_frames)) {
        break;
      }
      const int t = traj.frame_steps[f];
      std::vector<double> q(traj.joints.begin() + int64_t{t} * joint_dim,
                            traj.joints.begin() + int64_t{t + 1} * joint_dim);
      client::Observation observation{.joint_positions = q};
      std::string image;
      if (use_embeddings) {
        observation.embedding = traj.embedding_at(static_cast<int>(f));
      } else {
        DC_ASSIGN_OR_RETURN(image, ReadWholeFile(traj.frame_paths[f]));
        observation.encoded_image =
            std::span<const uint8_t>(reinterpret_cast<const uint8_t*>(image.data()), image.size());
      }
      absl::StatusOr<client::ActionChunk> chunk = policy->Act(observation);
      if (!chunk.ok()) {
        return absl::Status(chunk.status().code(), absl::StrCat("trajectory ", traj.name, " step ",
                                                                t, ": ", chunk.status().message()));
      }
      report.latencies_ms.push_back(chunk->latency_ms);
      for (int r = 0; r < report.horizon && r < chunk->horizon; ++r) {
        const int s = std::min(t + r, traj.length() - 1);
        double row_abs = 0;
        for (int j = 0; j < ad; ++j) {
          const double e = std::abs(double{chunk->at(r, j)} - traj.actions[int64_t{s} * ad + j]);
          sum_abs += e;
          sum_sq += e * e;
          report.mae_per_joint[j] += e;
          row_abs += e;
          if (r < report.execute_steps) {
            sum_exec += e;
            ++n_exec;
          }
        }
        report.mae_per_row[r] += row_abs / ad;
      }
      ++report.frames;
    }
  }
  if (report.frames == 0) {
    return absl::FailedPreconditionError(absl::StrCat(path, ": no frames to replay"));
  }
  const double values = static_cast<double>(report.frames) * report.horizon * ad;
  report.mae = sum_abs / values;
  report.rmse = std::sqrt(sum_sq / values);
  report.mae_executed = n_exec > 0 ? sum_exec / n_exec : 0;
  for (double& e : report.mae_per_joint) e /= static_cast<double>(report.frames) * report.horizon;
  for (double& e : report.mae_per_row) e /= report.frames;
  return report;
}

std::string FormatReplayReport(const ReplayReport& r) {
  std::string out = absl::StrFormat(
      "replayed %d frames of %d trajectories (%s, %s) through model %s\n"
      "action error vs the recorded actions (rad): MAE %.4f, RMSE %.4f, MAE over the %d "
      "executed rows %.4f\n",
      r.frames, r.trajectories, r.dataset, r.format, r.model, r.mae, r.rmse, r.execute_steps,
      r.mae_executed);
  absl::StrAppend(&out, "MAE per joint:");
  for (double e : r.mae_per_joint) absl::StrAppendFormat(&out, " %.4f", e);
  absl::StrAppend(&out, "\nMAE per chunk row:");
  for (double e : r.mae_per_row) absl::StrAppendFormat(&out, " %.4f", e);
  absl::StrAppendFormat(&out, "\nAct latency p50 %.1f ms, p95 %.1f ms\n",
                        Percentile(r.latencies_ms, 0.5), Percentile(r.latencies_ms, 0.95));
  return out;
}

absl::Status WriteReplayJson(const ReplayReport& r, const std::string& path) {
  const nlohmann::json j = {{"dataset", r.dataset},
                            {"format", r.format},
                            {"model", r.model},
                            {"trajectories", r.trajectories},
                            {"frames", r.frames},
                            {"horizon", r.horizon},
                            {"execute_steps", r.execute_steps},
                            {"mae", r.mae},
                            {"rmse", r.rmse},
                            {"mae_executed", r.mae_executed},
                            {"mae_per_joint", r.mae_per_joint},
                            {"mae_per_row", r.mae_per_row},
                            {"latency_p50_ms", Percentile(r.latencies_ms, 0.5)},
                            {"latency_p95_ms", Percentile(r.latencies_ms, 0.95)}};
  return WriteWholeFile(path, j.dump(2) + "\n");
}

}  // namespace diffclone::robot
