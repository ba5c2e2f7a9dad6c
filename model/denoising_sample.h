// One sample's denoising loop, cut at its steps: what step-level batching keeps per row
// (docs/architecture.md, "Step-level batching"). Policy::StartSamples makes them,
// Policy::Step advances any set of them by one step in one U-Net pass, whatever step,
// scheduler and step count each is at, and Policy::FinishSample turns a done one into its
// chunk. Policy::Denoise is the same three calls on a batch that starts and ends together, so
// a seed gives the same chunk however its sample was batched (to the bit on the portable
// kernels; the AVX-512 ones choose their kernel by batch width, model/gemm.h).
#ifndef DIFFCLONE_MODEL_DENOISING_SAMPLE_H_
#define DIFFCLONE_MODEL_DENOISING_SAMPLE_H_

#include <cstdint>
#include <memory>
#include <span>
#include <vector>

#include "absl/status/status.h"
#include "model/noise.h"
#include "model/normalizer.h"
#include "model/scheduler.h"
#include "model/unet.h"

namespace diffclone {

struct DenoiseOptions {
  SchedulerKind kind = SchedulerKind::kDdpm;
  int num_inference_steps = 50;  // 0: nothing is sampled (the deterministic kinds).
  double eta = 0.0;              // DDIM only.
};

// What a sample asked to run with `asked` runs when a deadline allows it only `steps` steps in
// all (asked itself when steps >= its own): DDIM, with its eta for a DDIM request and 0 for a
// DDPM one, whose noise would need every step it skips.
DenoiseOptions ShortenedOptions(const DenoiseOptions& asked, int steps);

// Keeps one sample consistent with its ActionPrefix (model/policy.h): the prefix in the
// model's space, and the weight each of its values has (1 for the hard rows, decaying over the
// soft ones).
class PrefixState {
 public:
  // layout.actions 'dct': the weight with which the hard rows guide a sample before it meets
  // them (Normalizer::MatchRows).
  static constexpr float kDctHardGuide = 0.9f;
  PrefixState() = default;
  // `target`: the prefix's values normalized (Normalizer::NormalizeActions); `seed`: the
  // sample's. `dct`: the normalizer of a layout.actions 'dct' model, whose prefix is imposed
  // on the chunk's rows (Normalizer::RowsFromModel), not on the model's values; else null.
  PrefixState(std::vector<float> target, int soft_values, int action_dim, uint64_t seed,
              const Normalizer* dct = nullptr);
  bool active() const { return !target_.empty(); }
  // x's first rows at the noise level alpha_bar: the prefix noised to it, sqrt(abar) y +
  // sqrt(1 - abar) eps, replacing them (hard rows) or blended in by their weight (soft rows).
  // alpha_bar = 1 (after the last step) gives the prefix itself. With `dct`, x moves toward
  // the noised prefix on its rows (x's noise mapped to rows, as the forward
  // process maps it: RowsFromModel is linear) by the smallest change of its values, every row
  // of the prefix an observation of the chunk's shape (Normalizer::MatchRows; the hard rows
  // with weight kDctHardGuide), and after the last step x meets the hard rows exactly, the
  // difference faded out over the rows after them (Normalizer::MeetRows): the chunk starts
  // where the arm is and comes back to the sample's own plan, where a row-by-row replacement
  // or blend would put steps into it.
  void Impose(float alpha_bar, float* x);

 private:
  std::vector<float> target_, weight_;
  GaussianNoise rng_{0};
  std::vector<float> eps_;
  const Normalizer* dct_ = nullptr;
  std::vector<float> chunk_eps_, noised_;  // dct_: a chunk; the prefix's values.
  std::vector<float> guide_weight_;        // dct_: weight_, the hard rows' kDctHardGuide.
  int hard_values_ = 0;
};

class DenoisingSample {
 public:
  const DenoiseOptions& options() const { return options_; }
  uint64_t seed() const { return seed_; }
  int steps_done() const { return step_; }
  int steps_left() const { return options_.num_inference_steps - step_; }
  bool done() const { return steps_left() == 0; }
  // The timestep its next step denoises at (done(): none, -1).
  int next_timestep() const { return done() ? -1 : timesteps_[step_]; }
  // The level its next step takes it to: the following timestep of its schedule, -1 after the
  // last: `scheduler`'s PrevTimestep for a schedule as set (diffusers' t - N / n), the next
  // timestep of a shortened one.
  int prev_timestep(const Scheduler& scheduler) const;

  // Finishes in `steps_left` more steps instead of steps_left() (1 <= steps_left <=
  // steps_left()), for a deadline that the rest of its schedule would miss: the rest respaced
  // evenly from its next timestep to the last of its own schedule, then the usual final step,
  // with ShortenedOptions from here. options() then says the kind and the steps it will have
  // taken in all. Idempotent at steps_left().
  absl::Status Shorten(int steps_left);

 private:
  friend class Policy;
  DenoiseOptions options_;
  uint64_t seed_ = 0;
  std::vector<int> timesteps_;  // Its schedule, options_.num_inference_steps of them.
  int step_ = 0;
  bool shortened_ = false;  // Shorten(): each step goes to the next of timesteps_.
  std::vector<float> x_;    // horizon * action_dim, in the model's space.
  // What the actions are relative to (Normalizer::ActionOrigins); empty for absolute ones.
  std::vector<float> action_origin_;
  GaussianNoise rng_{0};  // x_T's draws, then each step's z, in order.
  // Injected z of every step (SampleInputs::step_noise), or empty; the caller's memory, which
  // must outlive the sample.
  std::span<const float> step_noise_;
  PrefixState prefix_;
  // Its FiLM cond terms: row cond_row_ of a cache made for the samples started with it.
  std::shared_ptr<const ConditionalUnet1D::CondCache> cond_;
  int cond_row_ = 0;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_DENOISING_SAMPLE_H_
