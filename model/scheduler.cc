// The float32 expressions below mirror diffusers' tensor expressions operation by operation,
// so they must not be fused into FMAs (which -march=x86-64-v3 would otherwise allow): each
// PyTorch op rounds to float32.
#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#include "model/scheduler.h"

#include <algorithm>
#include <cmath>
#include <numbers>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

// torch.linspace(start, end, steps, dtype=float32) on CPU: float32 step, the first half counted
// from start and the second half from end. (PyTorch's vectorized path can differ in the last
// bit for some elements; the scalar formula is within 1 ulp of it.)
std::vector<float> LinspaceF32(double start_d, double end_d, int steps) {
  const float start = static_cast<float>(start_d);
  const float end = static_cast<float>(end_d);
  std::vector<float> out(steps);
  if (steps == 1) {
    out[0] = start;
    return out;
  }
  const float step = (end - start) / static_cast<float>(steps - 1);
  const int halfway = steps / 2;
  for (int i = 0; i < steps; ++i) {
    out[i] = i < halfway ? start + step * static_cast<float>(i)
                         : end - step * static_cast<float>(steps - i - 1);
  }
  return out;
}

double AlphaBarCosine(double t) {
  const double c = std::cos((t + 0.008) / 1.008 * std::numbers::pi / 2);
  return c * c;
}

// numpy's round(): half to even (the default floating-point rounding mode).
int64_t RoundHalfEven(double v) { return static_cast<int64_t>(std::nearbyint(v)); }

absl::Status Invalid(auto... parts) { return absl::InvalidArgumentError(absl::StrCat(parts...)); }

}  // namespace

absl::StatusOr<Scheduler> Scheduler::Create(const SchedulerConfig& config) {
  const int n = config.num_train_timesteps;
  if (n < 1) return Invalid("scheduler.num_train_timesteps must be >= 1, got ", n);
  if (config.prediction_type != "epsilon" && config.prediction_type != "sample") {
    return Invalid("scheduler.prediction_type '", config.prediction_type,
                   "' is not one of epsilon, sample");
  }
  if (config.variance_type != "fixed_small") {
    return Invalid("scheduler.variance_type '", config.variance_type,
                   "' is not supported (only fixed_small)");
  }
  if (config.timestep_spacing != "leading" && config.timestep_spacing != "trailing" &&
      config.timestep_spacing != "linspace") {
    return Invalid("scheduler.timestep_spacing '", config.timestep_spacing,
                   "' is not one of leading, trailing, linspace");
  }
  if (config.steps_offset < 0) {
    return Invalid("scheduler.steps_offset must be >= 0, got ", config.steps_offset);
  }
  if (config.clip_sample && !(config.clip_sample_range > 0)) {
    return Invalid("scheduler.clip_sample_range must be > 0, got ", config.clip_sample_range);
  }
  if (!(config.eta >= 0) || !std::isfinite(config.eta)) {
    return Invalid("scheduler.eta must be >= 0, got ", config.eta);
  }

  Scheduler s;
  s.config_ = config;
  if (config.beta_schedule == "linear") {
    s.betas_ = LinspaceF32(config.beta_start, config.beta_end, n);
  } else if (config.beta_schedule == "scaled_linear") {
    s.betas_ = LinspaceF32(std::sqrt(config.beta_start), std::sqrt(config.beta_end), n);
    for (float& b : s.betas_) b = b * b;
  } else if (config.beta_schedule == "squaredcos_cap_v2") {
    s.betas_.resize(n);
    for (int i = 0; i < n; ++i) {
      const double t1 = double(i) / n, t2 = double(i + 1) / n;
      s.betas_[i] =
          static_cast<float>(std::min(1 - AlphaBarCosine(t2) / AlphaBarCosine(t1), 0.999));
    }
  } else {
    return Invalid("scheduler.beta_schedule '", config.beta_schedule,
                   "' is not one of linear, scaled_linear, squaredcos_cap_v2");
  }
  for (int i = 0; i < n; ++i) {
    if (!(s.betas_[i] > 0.0f && s.betas_[i] < 1.0f)) {
      return Invalid("scheduler.beta_schedule '", config.beta_schedule, "' with beta_start ",
                     config.beta_start, ", beta_end ", config.beta_end, " gives beta[", i,
                     "] = ", s.betas_[i], ", outside (0, 1)");
    }
  }
  s.alphas_.resize(n);
  s.alphas_cumprod_.resize(n);
  double acc = 1.0;  // torch.cumprod on CPU accumulates float32 input in double.
  for (int i = 0; i < n; ++i) {
    s.alphas_[i] = 1.0f - s.betas_[i];
    acc *= s.alphas_[i];
    s.alphas_cumprod_[i] = static_cast<float>(acc);
  }
  if (!(s.alphas_cumprod_.back() > 0.0f)) {
    return Invalid("scheduler: alphas_cumprod underflows to 0 for beta_schedule '",
                   config.beta_schedule, "' with num_train_timesteps ", n);
  }
  absl::StatusOr<std::vector<int>> ts = s.Timesteps(config.num_inference_steps);
  if (!ts.ok()) {
    return Invalid("scheduler.num_inference_steps = ", config.num_inference_steps, ": ",
                   ts.status().message());
  }
  return s;
}

absl::StatusOr<std::vector<int>> Scheduler::Timesteps(int num_inference_steps) const {
  const int n_train = config_.num_train_timesteps;
  const int n = num_inference_steps;
  if (n < 1) return Invalid("num_inference_steps must be >= 1, got ", n);
  if (n > n_train) {
    return Invalid("num_inference_steps = ", n,
                   " exceeds scheduler.num_train_timesteps = ", n_train);
  }
  std::vector<int64_t> ts;
  const std::string& spacing = config_.timestep_spacing;
  if (spacing == "leading") {
    const int ratio = n_train / n;
    for (int i = n - 1; i >= 0; --i) ts.push_back(int64_t(i) * ratio + config_.steps_offset);
  } else if (spacing == "trailing") {
    // np.round(np.arange(N, 0, -N / n)) - 1, with numpy's arange length and fill rule.
    const double step = double(n_train) / n;
    const double delta = -step;
    const int64_t len = static_cast<int64_t>(std::ceil((0.0 - n_train) / delta));
    const double first = n_train;
    const double second = first + delta;
    const double d = second - first;
    for (int64_t i = 0; i < len; ++i) {
      const double v = i == 0 ? first : (i == 1 ? second : first + double(i) * d);
      ts.push_back(RoundHalfEven(v) - 1);
    }
  } else {  // linspace: np.linspace(0, N - 1, n).round()[::-1]
    const double stop = n_train - 1;
    std::vector<double> y(n);
    if (n == 1) {
      y[0] = 0;
    } else {
      const double step = stop / (n - 1);
      for (int i = 0; i < n; ++i) y[i] = double(i) * step;
      y[n - 1] = stop;
    }
    for (int i = n - 1; i >= 0; --i) ts.push_back(RoundHalfEven(y[i]));
  }
  std::vector<int> out;
  for (int64_t t : ts) {
    if (t < 0 || t >= n_train) {
      return Invalid("timestep ", t, " (timestep_spacing '", spacing, "', steps_offset ",
                     config_.steps_offset, ", ", n, " steps) is outside [0, ", n_train, ")");
    }
    out.push_back(static_cast<int>(t));
  }
  return out;
}

int Scheduler::PrevTimestep(int t, int num_inference_steps) const {
  return t - config_.num_train_timesteps / num_inference_steps;
}

bool Scheduler::NeedsNoise(SchedulerKind kind, int t, double eta) {
  return kind == SchedulerKind::kDdpm ? t > 0 : eta > 0;
}

absl::Status Scheduler::CheckStep(int t, int num_inference_steps) const {
  const int n_train = config_.num_train_timesteps;
  if (num_inference_steps < 1 || num_inference_steps > n_train) {
    return Invalid("num_inference_steps = ", num_inference_steps, " must be in [1, ", n_train, "]");
  }
  if (t < 0 || t >= n_train) return Invalid("timestep ", t, " is outside [0, ", n_train, ")");
  return absl::OkStatus();
}

absl::StatusOr<Scheduler::DdpmCoefficients> Scheduler::Ddpm(int t, int num_inference_steps) const {
  DC_RETURN_IF_ERROR(CheckStep(t, num_inference_steps));
  return DdpmTo(t, PrevTimestep(t, num_inference_steps));
}

Scheduler::DdpmCoefficients Scheduler::DdpmTo(int t, int prev_t) const {
  DdpmCoefficients c;
  c.alpha_prod_t = alphas_cumprod_[t];
  c.alpha_prod_t_prev = prev_t >= 0 ? alphas_cumprod_[prev_t] : 1.0f;
  const float beta_prod_t = 1.0f - c.alpha_prod_t;
  const float beta_prod_t_prev = 1.0f - c.alpha_prod_t_prev;
  const float current_alpha_t = c.alpha_prod_t / c.alpha_prod_t_prev;
  const float current_beta_t = 1.0f - current_alpha_t;
  c.c_x0 = (std::sqrt(c.alpha_prod_t_prev) * current_beta_t) / beta_prod_t;
  c.c_xt = std::sqrt(current_alpha_t) * beta_prod_t_prev / beta_prod_t;
  // _get_variance (fixed_small), clamped at 1e-20 before the square root.
  float variance = (1.0f - c.alpha_prod_t_prev) / (1.0f - c.alpha_prod_t) * current_beta_t;
  variance = std::max(variance, 1e-20f);
  c.sigma = std::sqrt(variance);
  return c;
}

absl::Status Scheduler::Step(SchedulerKind kind, int t, int num_inference_steps,
                             const float* model_output, const float* sample, const float* noise,
                             double eta, int64_t n, float* prev_sample) const {
  DC_RETURN_IF_ERROR(CheckStep(t, num_inference_steps));
  return StepTo(kind, t, PrevTimestep(t, num_inference_steps), model_output, sample, noise, eta, n,
                prev_sample);
}

absl::Status Scheduler::StepTo(SchedulerKind kind, int t, int prev_t, const float* model_output,
                               const float* sample, const float* noise, double eta, int64_t n,
                               float* prev_sample) const {
  if (t < 0 || t >= config_.num_train_timesteps) {
    return Invalid("timestep ", t, " is outside [0, ", config_.num_train_timesteps, ")");
  }
  if (prev_t >= t) return Invalid("previous timestep ", prev_t, " is not below timestep ", t);
  if (n < 0) return Invalid("element count must be >= 0, got ", n);
  if (!(eta >= 0) || !std::isfinite(eta)) return Invalid("eta must be >= 0, got ", eta);
  if (NeedsNoise(kind, t, eta) && noise == nullptr) {
    return Invalid("this step (", kind == SchedulerKind::kDdpm ? "ddpm" : "ddim", ", t = ", t,
                   ", eta = ", eta, ") needs noise");
  }
  const bool clip = config_.clip_sample;
  const float lim = static_cast<float>(config_.clip_sample_range);
  const bool epsilon = config_.prediction_type == "epsilon";  // Else "sample".

  if (kind == SchedulerKind::kDdpm) {
    const DdpmCoefficients c = DdpmTo(t, prev_t);
    const float sqrt_a = std::sqrt(c.alpha_prod_t);
    const float sqrt_b = std::sqrt(1.0f - c.alpha_prod_t);
    const bool add_noise = t > 0;
    for (int64_t i = 0; i < n; ++i) {
      const float x = sample[i], m = model_output[i];
      float x0 = epsilon ? (x - sqrt_b * m) / sqrt_a : m;
      if (clip) x0 = std::clamp(x0, -lim, lim);
      float prev = c.c_x0 * x0 + c.c_xt * x;
      if (add_noise) prev = prev + c.sigma * noise[i];
      prev_sample[i] = prev;
    }
    return absl::OkStatus();
  }

  // DDIM.
  const float alpha_prod_t = alphas_cumprod_[t];
  const float final_alpha = config_.set_alpha_to_one ? 1.0f : alphas_cumprod_[0];
  const float alpha_prod_t_prev = prev_t >= 0 ? alphas_cumprod_[prev_t] : final_alpha;
  const float beta_prod_t = 1.0f - alpha_prod_t;
  const float beta_prod_t_prev = 1.0f - alpha_prod_t_prev;
  const float variance =
      (beta_prod_t_prev / beta_prod_t) * (1.0f - alpha_prod_t / alpha_prod_t_prev);
  const float std_dev_t = static_cast<float>(eta) * std::sqrt(variance);
  const float dir_coeff = std::sqrt(1.0f - alpha_prod_t_prev - std_dev_t * std_dev_t);
  const float sqrt_a = std::sqrt(alpha_prod_t);
  const float sqrt_b = std::sqrt(beta_prod_t);
  const float sqrt_a_prev = std::sqrt(alpha_prod_t_prev);
  const bool add_noise = eta > 0;
  for (int64_t i = 0; i < n; ++i) {
    const float x = sample[i], m = model_output[i];
    float x0, eps;
    if (epsilon) {
      x0 = (x - sqrt_b * m) / sqrt_a;
      eps = m;
    } else {
      x0 = m;
      eps = (x - sqrt_a * x0) / sqrt_b;
    }
    // Clipping x0 does not feed back into eps (use_clipped_model_output=False).
    if (clip) x0 = std::clamp(x0, -lim, lim);
    float prev = sqrt_a_prev * x0 + dir_coeff * eps;
    if (add_noise) prev = prev + std_dev_t * noise[i];
    prev_sample[i] = prev;
  }
  return absl::OkStatus();
}

}  // namespace diffclone
