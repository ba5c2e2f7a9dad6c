// One rollout of the pouring task: a driver chooses the joint targets, the environment steps at
// 100 Hz of simulated time, and an observer sees every step (the recorder, the video).
#ifndef DIFFCLONE_SIM_CLIENT_EPISODE_H_
#define DIFFCLONE_SIM_CLIENT_EPISODE_H_

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <span>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "sim_client/arm_ik.h"
#include "sim_client/pour_env.h"

namespace diffclone::sim {

// What moves the arm. Begin is called after each reset; Act once per control step, before the
// step, with the environment as it is (a driver may render it or read privileged state).
class Driver {
 public:
  virtual ~Driver() = default;
  virtual absl::Status Begin(PourEnv& env) = 0;
  virtual absl::StatusOr<ArmPose> Act(PourEnv& env) = 0;
  // Round-trip times of the policy calls made since Begin (empty for a local driver).
  virtual std::vector<double> TakeLatenciesMs() { return {}; }
  // For each pair of consecutive rows of every chunk received since Begin, as the server
  // returned it, the largest joint change (rad): the policy's own smoothness, before any
  // executor blending or filter. Empty for a local driver.
  virtual std::vector<double> TakeChunkRowSteps() { return {}; }
};

// Watches the episode: BeforeStep sees the environment as the driver saw it and the targets it
// chose (the recorder renders the frame here), AfterStep the step's result.
class EpisodeObserver {
 public:
  virtual ~EpisodeObserver() = default;
  virtual absl::Status BeforeStep(PourEnv& env, const ArmPose& targets) = 0;
  virtual absl::Status AfterStep(const PourStep& step) = 0;
};

// The size of one step of a motion: the largest |a[j] - b[j]| over the joints both have (rad).
template <typename T>
double LargestJointChange(std::span<const T> a, std::span<const T> b) {
  double largest = 0;
  for (size_t j = 0; j < a.size() && j < b.size(); ++j) {
    largest = std::max(largest, std::abs(double(a[j]) - double(b[j])));
  }
  return largest;
}
inline double LargestJointChange(std::span<const double> a, std::span<const double> b) {
  return LargestJointChange<double>(a, b);
}
inline double LargestJointChange(std::span<const float> a, std::span<const float> b) {
  return LargestJointChange<float>(a, b);
}

struct EpisodeResult {
  uint64_t seed = 0;
  double final_reward = 0;
  int length = 0;                    // Control steps taken.
  std::vector<double> latencies_ms;  // The driver's policy calls.
  // The largest joint change of the commanded target from each step to the next (rad).
  std::vector<double> target_steps;
  // The joints at the start and every step's commanded target, unfiltered: the policy's own
  // motion, which Summarize judges against the Franka limits.
  ArmPose start{};
  std::vector<ArmPose> targets;
  std::vector<double> chunk_row_steps;  // Driver::TakeChunkRowSteps.
};

// Resets `env` to `seed` and runs until done, or for `max_steps` steps when that is sooner (0:
// no limit but the environment's horizon). The first error (the driver's, the observer's or
// the environment's) ends the episode and is returned.
absl::StatusOr<EpisodeResult> RunEpisode(PourEnv& env, Driver& driver, uint64_t seed,
                                         EpisodeObserver* observer = nullptr, int max_steps = 0);

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_EPISODE_H_
