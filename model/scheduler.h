// DDPM and DDIM sampling steps exactly as diffusers 0.21.4 computes them (DDPMScheduler,
// DDIMScheduler), on plain float arrays. Like diffusers on CPU: betas in float32 (the cosine
// schedule in float64, then rounded), alphas = 1 - betas in float32, alphas_cumprod = cumprod
// accumulated in float64 and rounded per element (torch.cumprod's CPU accumulator), and every
// per-step coefficient in float32 arithmetic.
#ifndef DIFFCLONE_MODEL_SCHEDULER_H_
#define DIFFCLONE_MODEL_SCHEDULER_H_

#include <cstdint>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "model/model_config.h"

namespace diffclone {

class Scheduler {
 public:
  // Validates the configuration (errors name the field: beta_schedule, prediction_type,
  // variance_type, timestep_spacing, num_train_timesteps, ...).
  static absl::StatusOr<Scheduler> Create(const SchedulerConfig& config);

  const SchedulerConfig& config() const { return config_; }
  int num_train_timesteps() const { return config_.num_train_timesteps; }
  const std::vector<float>& betas() const { return betas_; }
  const std::vector<float>& alphas() const { return alphas_; }
  const std::vector<float>& alphas_cumprod() const { return alphas_cumprod_; }

  // set_timesteps(n): the timesteps a sampler visits, in order (same for DDPM and DDIM).
  // Fails when n < 1, n > num_train_timesteps, or a timestep falls outside [0, N).
  absl::StatusOr<std::vector<int>> Timesteps(int num_inference_steps) const;

  // diffusers' previous timestep: t - N / n (integer division), whatever the spacing.
  int PrevTimestep(int t, int num_inference_steps) const;

  // Whether Step reads `noise`: DDPM for t > 0, DDIM when eta > 0.
  static bool NeedsNoise(SchedulerKind kind, int t, double eta);

  // prev_sample[i] = one step from sample[i] (x_t) with model_output[i] at timestep t, for
  // i < n. noise is the standard normal z (ignored, and may be null, unless NeedsNoise).
  // eta is DDIM's (ignored by DDPM). prev_sample may alias sample or model_output.
  absl::Status Step(SchedulerKind kind, int t, int num_inference_steps, const float* model_output,
                    const float* sample, const float* noise, double eta, int64_t n,
                    float* prev_sample) const;
  // The same step from x_t to x_prev_t for a schedule of the caller's own (Step is StepTo with
  // prev_t = PrevTimestep(t, num_inference_steps)); prev_t < 0 is the end of the chain, as in
  // diffusers' last step. Fails unless 0 <= t < N and prev_t < t.
  absl::Status StepTo(SchedulerKind kind, int t, int prev_t, const float* model_output,
                      const float* sample, const float* noise, double eta, int64_t n,
                      float* prev_sample) const;

  // DDPM's scalar coefficients at t (diffusers' float32 values), for tests and diagnostics:
  // prev = c_x0 * clip(x0) + c_xt * x_t + sigma * z.
  struct DdpmCoefficients {
    float alpha_prod_t, alpha_prod_t_prev, c_x0, c_xt, sigma;
  };
  absl::StatusOr<DdpmCoefficients> Ddpm(int t, int num_inference_steps) const;

 private:
  Scheduler() = default;
  absl::Status CheckStep(int t, int num_inference_steps) const;
  DdpmCoefficients DdpmTo(int t, int prev_t) const;

  SchedulerConfig config_;
  std::vector<float> betas_, alphas_, alphas_cumprod_;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_SCHEDULER_H_
