#include "sim_client/episode.h"

#include <optional>

#include "common/status_macros.h"

namespace diffclone::sim {

absl::StatusOr<EpisodeResult> RunEpisode(PourEnv& env, Driver& driver, uint64_t seed,
                                         EpisodeObserver* observer, int max_steps) {
  EpisodeResult result;
  result.seed = seed;
  env.Reset(seed);
  result.start = env.Observe().joint_positions;
  DC_RETURN_IF_ERROR(driver.Begin(env));
  std::optional<ArmPose> last;
  while (!env.done() && (max_steps <= 0 || env.steps() < max_steps)) {
    DC_ASSIGN_OR_RETURN(ArmPose targets, driver.Act(env));
    if (last.has_value()) result.target_steps.push_back(LargestJointChange(targets, *last));
    last = targets;
    result.targets.push_back(targets);
    if (observer != nullptr) {
      DC_RETURN_IF_ERROR(observer->BeforeStep(env, targets));
    }
    DC_ASSIGN_OR_RETURN(PourStep step, env.Step(targets));
    if (observer != nullptr) {
      DC_RETURN_IF_ERROR(observer->AfterStep(step));
    }
    result.final_reward = step.reward;
  }
  result.length = env.steps();
  result.latencies_ms = driver.TakeLatenciesMs();
  result.chunk_row_steps = driver.TakeChunkRowSteps();
  return result;
}

}  // namespace diffclone::sim
