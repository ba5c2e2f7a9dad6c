#include "sim_client/eval_report.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_format.h"

namespace diffclone::sim {

double Percentile(std::vector<double> values, double p) {
  if (values.empty()) return 0;
  std::sort(values.begin(), values.end());
  const size_t rank = static_cast<size_t>(std::ceil(p / 100 * values.size()));
  return values[std::clamp<size_t>(rank, 1, values.size()) - 1];
}

namespace {

StepSizes SizesOf(const std::vector<double>& steps) {
  StepSizes s;
  s.count = static_cast<int64_t>(steps.size());
  s.p50 = Percentile(steps, 50);
  s.p99 = Percentile(steps, 99);
  s.max = steps.empty() ? 0 : *std::max_element(steps.begin(), steps.end());
  return s;
}

nlohmann::json ToJson(const StepSizes& s) {
  return {{"p50", s.p50}, {"p99", s.p99}, {"max", s.max}, {"count", s.count}};
}

}  // namespace

EvalSummary Summarize(const std::vector<EpisodeResult>& results) {
  EvalSummary s;
  s.rollouts = static_cast<int>(results.size());
  if (results.empty()) return s;
  std::vector<double> latencies, row_steps, target_steps, start_offsets;
  MotionStats commanded;
  s.min_length = results.front().length;
  for (const EpisodeResult& r : results) {
    s.mean_reward += r.final_reward;
    s.success_rate += r.final_reward > 0 ? 1 : 0;
    s.full_rate += r.final_reward >= 100 ? 1 : 0;
    s.max_reward = std::max(s.max_reward, r.final_reward);
    s.mean_length += r.length;
    s.min_length = std::min(s.min_length, r.length);
    s.max_length = std::max(s.max_length, r.length);
    latencies.insert(latencies.end(), r.latencies_ms.begin(), r.latencies_ms.end());
    row_steps.insert(row_steps.end(), r.chunk_row_steps.begin(), r.chunk_row_steps.end());
    target_steps.insert(target_steps.end(), r.target_steps.begin(), r.target_steps.end());
    // Start (a motion at rest at the episode's start pose) cuts the motion, so one episode's
    // end is not differentiated into the next one's start.
    commanded.Start(r.start);
    if (!r.targets.empty()) {
      start_offsets.push_back(LargestJointChange(r.targets.front(), r.start));
    }
    for (const ArmPose& target : r.targets) commanded.Add(target);
  }
  s.commanded = commanded.Summarize();
  s.chunk_row_step = SizesOf(row_steps);
  s.target_step = SizesOf(target_steps);
  s.start_offset = SizesOf(start_offsets);
  s.mean_reward /= s.rollouts;
  s.success_rate /= s.rollouts;
  s.full_rate /= s.rollouts;
  s.mean_length /= s.rollouts;
  s.calls = static_cast<int>(latencies.size());
  s.latency_p50_ms = Percentile(latencies, 50);
  s.latency_p95_ms = Percentile(latencies, 95);
  return s;
}

std::string FormatTable(const std::string& policy, const EvalSummary& s) {
  std::string table =
      "| policy | rollouts | mean reward | success rate | all poured | max reward | "
      "length mean (min-max) | Act calls | Act p50 ms | Act p95 ms | chunk row step p50 / p99 / "
      "max rad | target step p50 / p99 / max rad | ticks over Franka limits |\n"
      "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
  const std::string latency =
      s.calls > 0 ? absl::StrFormat("| %.1f | %.1f |", s.latency_p50_ms, s.latency_p95_ms)
                  : std::string("| - | - |");
  auto steps = [](const StepSizes& z) {
    return z.count > 0 ? absl::StrFormat(" %.4f / %.4f / %.4f |", z.p50, z.p99, z.max)
                       : std::string(" - |");
  };
  const MotionSummary& m = s.commanded;
  const std::string over_limits =
      m.ticks > 0 ? absl::StrFormat(" %d (%.2f%%) |", m.exceeded_ticks,
                                    100.0 * double(m.exceeded_ticks) / double(m.ticks))
                  : std::string(" - |");  // No targets recorded (a robot's summary).
  table +=
      absl::StrFormat("| %s | %d | %.2f | %.0f%% | %.0f%% | %.1f | %.0f (%d-%d) | %d %s%s%s%s\n",
                      policy, s.rollouts, s.mean_reward, 100 * s.success_rate, 100 * s.full_rate,
                      s.max_reward, s.mean_length, s.min_length, s.max_length, s.calls, latency,
                      steps(s.chunk_row_step), steps(s.target_step), over_limits);
  return table;
}

nlohmann::json ToJson(const std::vector<EpisodeResult>& results, const EvalSummary& s,
                      const nlohmann::json& extra) {
  nlohmann::json rewards = nlohmann::json::array(), lengths = nlohmann::json::array(),
                 seeds = nlohmann::json::array();
  for (const EpisodeResult& r : results) {
    rewards.push_back(r.final_reward);
    lengths.push_back(r.length);
    seeds.push_back(r.seed);
  }
  nlohmann::json json = extra;
  json["rollouts"] = s.rollouts;
  json["mean_reward"] = s.mean_reward;
  json["success_rate"] = s.success_rate;
  json["full_rate"] = s.full_rate;
  json["max_reward"] = s.max_reward;
  json["rewards"] = rewards;
  json["lengths"] = lengths;
  json["seeds"] = seeds;
  json["mean_length"] = s.mean_length;
  json["act_calls"] = s.calls;
  json["act_latency_ms"] = {{"p50", s.latency_p50_ms}, {"p95", s.latency_p95_ms}};
  json["chunk_row_step"] = ToJson(s.chunk_row_step);
  json["target_step"] = ToJson(s.target_step);
  json["start_offset"] = ToJson(s.start_offset);
  json["commanded_motion"] = ToJson(s.commanded);
  // (The fleet's JSON has ticks of its own; here they are the motion's.)
  json["commanded_motion"]["ticks"] = s.commanded.ticks;
  return json;
}

}  // namespace diffclone::sim
