#include "sim_client/episode.h"

namespace diffclone::sim {

absl::StatusOr<EpisodeResult> RunEpisode(PourEnv& env, Driver& driver, uint64_t seed,
                                         EpisodeObserver* observer, int max_steps) {
  EpisodeResult result;
  result.seed = seed;
  env.Reset(seed);
  if (absl::Status s = driver.Begin(env); !s.ok()) return s;
  while (!env.done() && (max_steps <= 0 || env.steps() < max_steps)) {
    absl::StatusOr<ArmPose> targets = driver.Act(env);
    if (!targets.ok()) return targets.status();
    if (observer != nullptr) {
      if (absl::Status s = observer->BeforeStep(env, *targets); !s.ok()) return s;
    }
    absl::StatusOr<PourStep> step = env.Step(*targets);
    if (!step.ok()) return step.status();
    if (observer != nullptr) {
      if (absl::Status s = observer->AfterStep(*step); !s.ok()) return s;
    }
    result.final_reward = step->reward;
  }
  result.length = env.steps();
  result.latencies_ms = driver.TakeLatenciesMs();
  return result;
}

}  // namespace diffclone::sim
