// The paper's evaluation table from a set of rollouts: final reward per rollout, its mean,
// the success rate (final reward > 0), the best, trajectory lengths and the policy calls'
// round-trip latency.
#ifndef DIFFCLONE_SIM_CLIENT_EVAL_REPORT_H_
#define DIFFCLONE_SIM_CLIENT_EVAL_REPORT_H_

#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "sim_client/episode.h"
#include "sim_client/motion_stats.h"

namespace diffclone::sim {

// A distribution of step sizes (rad): its median, 99th percentile and largest.
struct StepSizes {
  double p50 = 0, p99 = 0, max = 0;
  int64_t count = 0;
};

struct EvalSummary {
  int rollouts = 0;
  double mean_reward = 0;
  double success_rate = 0;  // Fraction with final reward > 0, as the paper counts.
  double full_rate = 0;     // Fraction that poured every particle.
  double max_reward = 0;
  double mean_length = 0;
  int min_length = 0, max_length = 0;
  int calls = 0;  // Policy calls over all rollouts (0 for a local driver).
  double latency_p50_ms = 0, latency_p95_ms = 0;
  // Smoothness: the largest joint change between consecutive rows of the chunks as the server
  // returned them (none for a local driver), and of the commanded targets tick to tick.
  StepSizes chunk_row_step, target_step;
  // Per episode, how far the first commanded target lies from the start pose (the largest
  // joint difference, rad): whether the policy's first chunk starts where the arm is, which a
  // filter otherwise spends the episode's first ticks catching up with.
  StepSizes start_offset;
  // The commanded targets, unfiltered, against the Franka Panda's limits: what a safety filter
  // would have to change (the first chunk's jump from the start pose included).
  MotionSummary commanded;
};

EvalSummary Summarize(const std::vector<EpisodeResult>& results);

// The nearest-rank percentile `p` (0-100) of `values`: a value that was measured, not an
// interpolation; 0 for none.
double Percentile(std::vector<double> values, double p);

// A Markdown table with one row, labelled `policy`.
std::string FormatTable(const std::string& policy, const EvalSummary& summary);

// mean_reward, success_rate, rewards, lengths and the rest of the summary, plus `extra`'s keys.
nlohmann::json ToJson(const std::vector<EpisodeResult>& results, const EvalSummary& summary,
                      const nlohmann::json& extra);

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_EVAL_REPORT_H_
