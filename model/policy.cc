#include "model/policy.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"
#include "model/gemm.h"
#include "model/noise.h"

namespace diffclone {

namespace {

// What a request with an image gets from a model that takes embeddings only.
absl::Status NoEncoderError(const std::string& model) {
  return absl::FailedPreconditionError(
      absl::StrCat("model '", model, "' has no image encoder: send an embedding"));
}

absl::StatusOr<bool> EncoderInBf16(const WeightsFile& weights, EncoderPrecision precision) {
  switch (precision) {
    case EncoderPrecision::kF32:
      return false;
    case EncoderPrecision::kBf16:
      if (!CpuHasAvx512Bf16() || !ResNetEncoder::HasBf16Mode()) {
        return absl::FailedPreconditionError(
            "the encoder's bf16 mode needs oneDNN and a CPU with avx512_bf16");
      }
      return true;
    case EncoderPrecision::kAuto:
      break;
  }
  if (!CpuHasAvx512Bf16() || !ResNetEncoder::HasBf16Mode()) return false;
  for (const TensorInfo& t : weights.tensors()) {
    if (t.name.rfind("encoder.", 0) == 0 && t.shape.size() == 4) return t.dtype == DType::kBF16;
  }
  return false;
}

// Keeps one sample consistent with its ActionPrefix: the prefix in the model's space, and
// the weight each of its values has (1 for the hard rows, decaying over the soft ones).
class PrefixState {
 public:
  PrefixState() = default;
  // `target`: the prefix's values normalized; `seed`: the sample's.
  PrefixState(std::vector<float> target, int soft_values, int action_dim, uint64_t seed)
      : target_(std::move(target)),
        weight_(target_.size(), 1.0f),
        rng_(seed ^ 0xD1B54A32D192ED03ull),  // Not the sample's own stream (SampleInputs).
        eps_(target_.size()) {
    // Real-time chunking's soft mask: c = (s - j) / (s + 1) for soft row j of s, weight
    // c (e^c - 1) / (e - 1): near 1 next to the hard rows, near 0 at the far end.
    const int soft_rows = soft_values / action_dim;
    const size_t hard = target_.size() - soft_values;
    for (int j = 0; j < soft_rows; ++j) {
      const double c = double(soft_rows - j) / (soft_rows + 1);
      const float w = static_cast<float>(c * std::expm1(c) / std::expm1(1.0));
      std::fill_n(weight_.begin() + hard + size_t(j) * action_dim, action_dim, w);
    }
  }
  bool active() const { return !target_.empty(); }
  // x's first rows at the noise level alpha_bar: the prefix noised to it, sqrt(abar) y +
  // sqrt(1 - abar) eps, replacing them (hard rows) or blended in by their weight (soft rows).
  // alpha_bar = 1 (after the last step) gives the prefix itself.
  void Impose(float alpha_bar, float* x) {
    const float a = std::sqrt(alpha_bar), b = std::sqrt(1.0f - alpha_bar);
    if (b > 0) rng_.Fill(eps_.data(), static_cast<int64_t>(eps_.size()));
    for (size_t i = 0; i < target_.size(); ++i) {
      const float noised = b > 0 ? a * target_[i] + b * eps_[i] : target_[i];
      x[i] = weight_[i] == 1.0f ? noised : weight_[i] * noised + (1.0f - weight_[i]) * x[i];
    }
  }

 private:
  std::vector<float> target_, weight_;
  GaussianNoise rng_{0};
  std::vector<float> eps_;
};

}  // namespace

absl::Status Policy::CheckPrefix(const ActionPrefix& prefix) const {
  const int dim = config_.layout.action_dim, horizon = config_.layout.horizon;
  if (prefix.actions.empty()) {
    if (prefix.soft_rows != 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("soft_overlap_steps: ", prefix.soft_rows, " without prefix_actions"));
    }
    return absl::OkStatus();
  }
  if (prefix.actions.size() % dim != 0 || prefix.actions.size() / dim > size_t(horizon)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "prefix_actions: ", prefix.actions.size(), " values are not whole rows of action_dim ", dim,
        ", at most the horizon's ", horizon, " rows (", int64_t{horizon} * dim, " values)"));
  }
  if (!supports_prefix()) {
    return absl::InvalidArgumentError(
        absl::StrCat("prefix_actions: a ", PolicyKindName(kind()),
                     " policy computes its chunk in one pass and cannot continue a prefix"));
  }
  const int rows = static_cast<int>(prefix.actions.size() / dim);
  if (prefix.soft_rows < 0 || prefix.soft_rows > rows) {
    return absl::InvalidArgumentError(absl::StrCat("soft_overlap_steps: ", prefix.soft_rows,
                                                   " is not in [0, ", rows,
                                                   "], the rows of prefix_actions"));
  }
  for (size_t i = 0; i < prefix.actions.size(); ++i) {
    if (!std::isfinite(prefix.actions[i])) {
      return absl::InvalidArgumentError(
          absl::StrCat("prefix_actions[", i / dim, ", ", i % dim, "] is not finite"));
    }
  }
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<Policy>> Policy::Load(const std::string& path,
                                                     const PolicyOptions& options) {
  std::unique_ptr<Policy> p(new Policy());
  if (options.num_threads > 1) {
    p->pool_ = std::make_unique<ThreadPool>(options.num_threads);
    p->parallel_ = p->pool_->AsParallelFor();
  }
  absl::StatusOr<std::unique_ptr<WeightsFile>> weights = WeightsFile::Open(path);
  if (!weights.ok()) return weights.status();
  p->weights_ = *std::move(weights);
  absl::StatusOr<ModelConfig> config = ParseModelConfig(p->weights_->metadata());
  if (!config.ok()) {
    return absl::Status(config.status().code(),
                        absl::StrCat(path, ": ", config.status().message()));
  }
  p->config_ = *std::move(config);

  if (p->config_.encoder.arch != "none") {
    absl::StatusOr<bool> bf16 = EncoderInBf16(*p->weights_, options.encoder_precision);
    if (!bf16.ok()) return bf16.status();
    p->encoder_bf16_ = *bf16;
    absl::StatusOr<std::unique_ptr<ResNetEncoder>> encoder = ResNetEncoder::Load(
        *p->weights_, p->config_.encoder, ResNetEncoder::Options{.bf16 = *bf16});
    if (!encoder.ok()) return encoder.status();
    p->encoder_ = *std::move(encoder);
  }
  if (absl::Status s =
          p->kind() == PolicyKind::kDiffusion ? p->LoadDiffusion(path) : p->LoadBaseline();
      !s.ok()) {
    return s;
  }
  // A tensor nobody asked for means the file and its configuration disagree.
  DC_RETURN_IF_ERROR(p->weights_->CheckAllUsed());
  // The time part of every FiLM term depends only on the timestep: make them all now so no
  // request pays for it.
  if (p->unet_ != nullptr) p->unet_->WarmTimestepCache(p->config_.scheduler.num_train_timesteps);
  return p;
}

absl::Status Policy::LoadDiffusion(const std::string& path) {
  absl::StatusOr<std::unique_ptr<ConditionalUnet1D>> unet =
      ConditionalUnet1D::Load(*weights_, config_.unet);
  if (!unet.ok()) return unet.status();
  unet_ = *std::move(unet);
  if (absl::Status s = unet_->CheckShape(1, config_.layout.horizon); !s.ok()) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", s.message()));
  }
  absl::StatusOr<Scheduler> scheduler = Scheduler::Create(config_.scheduler);
  if (!scheduler.ok()) {
    return absl::Status(scheduler.status().code(),
                        absl::StrCat(path, ": ", scheduler.status().message()));
  }
  scheduler_.emplace(*std::move(scheduler));
  absl::StatusOr<Normalizer> normalizer = Normalizer::Load(*weights_, config_);
  if (!normalizer.ok()) return normalizer.status();
  normalizer_.emplace(*std::move(normalizer));
  return absl::OkStatus();
}

absl::Status Policy::LoadBaseline() {
  if (kind() == PolicyKind::kBcMlp) {
    absl::StatusOr<std::unique_ptr<BcMlp>> mlp = BcMlp::Load(*weights_, config_);
    if (!mlp.ok()) return mlp.status();
    bc_mlp_ = *std::move(mlp);
    absl::StatusOr<Normalizer> normalizer = Normalizer::Load(*weights_, config_);
    if (!normalizer.ok()) return normalizer.status();
    normalizer_.emplace(*std::move(normalizer));
  } else {
    absl::StatusOr<std::unique_ptr<Vinn>> vinn = Vinn::Load(*weights_, config_);
    if (!vinn.ok()) return vinn.status();
    vinn_ = *std::move(vinn);
  }
  return absl::OkStatus();
}

DenoiseOptions Policy::default_options() const {
  if (is_deterministic()) return DenoiseOptions{SchedulerKind::kDdpm, 0, 0.0};
  return DenoiseOptions{config_.scheduler.default_kind, config_.scheduler.num_inference_steps,
                        config_.scheduler.eta};
}

int Policy::num_train_timesteps() const {
  return is_deterministic() ? 0 : config_.scheduler.num_train_timesteps;
}

absl::StatusOr<Sampling> Policy::ResolveSampling(const SamplingRequest& request,
                                                 absl::string_view model,
                                                 absl::FunctionRef<uint64_t()> draw_seed) const {
  Sampling out{.options = default_options(), .seed = request.seed.value_or(0)};
  if (is_deterministic()) {
    if (request.has_initial_noise) {
      return absl::InvalidArgumentError(
          absl::StrCat("initial_noise: model '", model, "' is a ", PolicyKindName(kind()),
                       " policy, which is deterministic and draws no noise; leave "
                       "initial_noise empty"));
    }
    return out;
  }
  if (request.kind.has_value()) out.options.kind = *request.kind;
  if (request.num_inference_steps.has_value()) {
    const int64_t steps = *request.num_inference_steps;
    if (steps < 1 || steps > num_train_timesteps()) {
      return absl::InvalidArgumentError(absl::StrCat("num_inference_steps: ", steps,
                                                     " is outside model '", model, "''s [1, ",
                                                     num_train_timesteps(), "] timesteps"));
    }
    out.options.num_inference_steps = static_cast<int>(steps);
  }
  if (request.eta.has_value()) out.options.eta = *request.eta;
  DC_RETURN_IF_ERROR(ValidateOptions(out.options));
  if (out.options.kind == SchedulerKind::kDdpm) out.options.eta = 0;
  if (!request.seed.has_value()) out.seed = draw_seed();
  return out;
}

absl::Status Policy::ValidateOptions(const DenoiseOptions& options) const {
  if (is_deterministic()) return absl::OkStatus();
  const int n = config_.scheduler.num_train_timesteps;
  if (options.num_inference_steps < 1 || options.num_inference_steps > n) {
    return absl::InvalidArgumentError(absl::StrCat(
        "num_inference_steps = ", options.num_inference_steps, " is outside [1, ", n, "]"));
  }
  // Above 1 DDIM's direction term takes the square root of a negative number.
  if (!(options.eta >= 0 && options.eta <= 1)) {
    return absl::InvalidArgumentError(absl::StrCat("eta = ", options.eta, " is outside [0, 1]"));
  }
  return absl::OkStatus();
}

absl::Status Policy::Encode(std::span<const RgbImageView> images, float* embeddings,
                            ResNetEncoder::Workspace* workspace,
                            const ParallelFor* parallel) const {
  if (parallel == nullptr) parallel = &parallel_;
  const int64_t per_image = encoder_input_size();
  std::vector<float> inputs(per_image * images.size());
  std::vector<absl::Status> errors(images.size());
  (*parallel)(static_cast<int>(images.size()), [&](int i) {
    errors[i] = PreprocessImage(images[i], inputs.data() + i * per_image);
  });
  for (const absl::Status& s : errors) {
    if (!s.ok()) return s;
  }
  return EncodeInputs(inputs.data(), static_cast<int>(images.size()), embeddings, workspace,
                      parallel);
}

int64_t Policy::encoder_input_size() const {
  return encoder_ == nullptr ? 0 : int64_t{3} * config_.encoder.crop * config_.encoder.crop;
}

absl::Status Policy::PreprocessImage(const RgbImageView& image, float* encoder_input) const {
  if (encoder_ == nullptr) {
    return NoEncoderError(config_.name);
  }
  return Preprocess(image, config_.encoder, encoder_input);
}

absl::Status Policy::EncodeInputs(const float* encoder_inputs, int count, float* embeddings,
                                  ResNetEncoder::Workspace* workspace,
                                  const ParallelFor* parallel) const {
  if (parallel == nullptr) parallel = &parallel_;
  if (encoder_ == nullptr) {
    return NoEncoderError(config_.name);
  }
  const int crop = config_.encoder.crop;
  encoder_->Forward(encoder_inputs, count, crop, crop, embeddings, workspace, parallel);
  return absl::OkStatus();
}

absl::Status Policy::Denoise(const float* observations, int batch, const DenoiseOptions& options,
                             std::span<const SampleInputs> noise, float* actions,
                             const ParallelFor* parallel) const {
  if (parallel == nullptr) parallel = &parallel_;
  DC_RETURN_IF_ERROR(ValidateOptions(options));
  const bool noise_ok =
      static_cast<int>(noise.size()) == batch || (is_deterministic() && noise.empty());
  if (batch < 1 || !noise_ok) {
    return absl::InvalidArgumentError(
        absl::StrCat("batch ", batch, " with ", noise.size(), " noise entries"));
  }
  const int obs = observation_size();
  for (int64_t i = 0; i < int64_t{batch} * obs; ++i) {
    if (!std::isfinite(observations[i])) {
      return absl::InvalidArgumentError(
          absl::StrCat("observation ", i / obs, " value ", i % obs, " is not finite"));
    }
  }
  for (const SampleInputs& inputs : noise) DC_RETURN_IF_ERROR(CheckPrefix(inputs.prefix));
  if (is_deterministic()) return RunBaseline(observations, batch, actions, parallel);
  const int n = chunk_size();
  const int steps = options.num_inference_steps;
  for (int b = 0; b < batch; ++b) {
    if (!noise[b].initial_noise.empty() && noise[b].initial_noise.size() != size_t(n)) {
      return absl::InvalidArgumentError(absl::StrCat(
          "initial_noise has ", noise[b].initial_noise.size(), " values, expected ", n,
          " (horizon ", config_.layout.horizon, " x action_dim ", config_.layout.action_dim, ")"));
    }
    if (!noise[b].step_noise.empty() && noise[b].step_noise.size() != size_t(n) * steps) {
      return absl::InvalidArgumentError(absl::StrCat("step_noise has ", noise[b].step_noise.size(),
                                                     " values, expected ", int64_t{n} * steps));
    }
  }
  absl::StatusOr<std::vector<int>> timesteps = scheduler_->Timesteps(steps);
  if (!timesteps.ok()) return timesteps.status();

  std::vector<float> cond_input(int64_t{batch} * obs);
  normalizer_->NormalizeObservation(observations, batch, cond_input.data());
  const ConditionalUnet1D::CondCache cond =
      unet_->PrecomputeCond(cond_input.data(), batch, parallel);

  // x_T: injected, or the first draws of the sample's own generator; later step noise
  // continues the same sequence.
  std::vector<float> x(int64_t{batch} * n), eps(x.size()), z(n);
  std::vector<GaussianNoise> rng;
  rng.reserve(batch);
  for (int b = 0; b < batch; ++b) {
    rng.emplace_back(noise[b].seed);
    if (noise[b].initial_noise.empty()) {
      rng[b].Fill(x.data() + int64_t{b} * n, n);
    } else {
      std::copy(noise[b].initial_noise.begin(), noise[b].initial_noise.end(),
                x.begin() + int64_t{b} * n);
    }
  }
  // The prefixes in the model's space, and their own noise streams.
  std::vector<PrefixState> prefixes(batch);
  for (int b = 0; b < batch; ++b) {
    const ActionPrefix& p = noise[b].prefix;
    if (p.actions.empty()) continue;
    std::vector<float> target(p.actions.size());
    normalizer_->NormalizeActions(p.actions.data(), static_cast<int>(target.size()), target.data());
    prefixes[b] = PrefixState(std::move(target), p.soft_rows * config_.layout.action_dim,
                              config_.layout.action_dim, noise[b].seed);
    // x_T too, at the first step's level.
    prefixes[b].Impose(scheduler_->alphas_cumprod()[(*timesteps)[0]], x.data() + int64_t{b} * n);
  }
  const int horizon = config_.layout.horizon;
  for (int i = 0; i < steps; ++i) {
    const int t = (*timesteps)[i];
    unet_->Forward(x.data(), batch, horizon, t, cond, eps.data(), /*ws=*/nullptr, parallel);
    const bool needs_noise = Scheduler::NeedsNoise(options.kind, t, options.eta);
    for (int b = 0; b < batch; ++b) {
      const float* zb = nullptr;
      if (needs_noise) {
        if (noise[b].step_noise.empty()) {
          rng[b].Fill(z.data(), n);
          zb = z.data();
        } else {
          zb = noise[b].step_noise.data() + int64_t{i} * n;
        }
      }
      float* xb = x.data() + int64_t{b} * n;
      DC_RETURN_IF_ERROR(scheduler_->Step(options.kind, t, steps, eps.data() + int64_t{b} * n, xb,
                                          zb, options.eta, n, xb));
      if (prefixes[b].active()) {
        // x is now at the previous timestep's level; after the last step, at none.
        const int prev = scheduler_->PrevTimestep(t, steps);
        prefixes[b].Impose(i + 1 < steps && prev >= 0 ? scheduler_->alphas_cumprod()[prev] : 1.0f,
                           xb);
      }
    }
  }
  normalizer_->UnnormalizeActions(x.data(), batch, actions);
  return absl::OkStatus();
}

absl::Status Policy::RunBaseline(const float* observations, int batch, float* actions,
                                 const ParallelFor* parallel) const {
  const int obs = observation_size();
  const int chunk = chunk_size();
  // Rows equal to the one before: one chunk serves them all.
  std::vector<int> first;  // The first row of each run of equal rows.
  for (int i = 0; i < batch; ++i) {
    if (i == 0 || !std::equal(observations + int64_t{i} * obs, observations + int64_t{i + 1} * obs,
                              observations + int64_t{i - 1} * obs)) {
      first.push_back(i);
    }
  }
  if (int(first.size()) < batch) {
    const int unique = static_cast<int>(first.size());
    std::vector<float> rows(int64_t{unique} * obs), chunks(int64_t{unique} * chunk);
    for (int u = 0; u < unique; ++u) {
      std::copy_n(observations + int64_t{first[u]} * obs, obs, rows.begin() + int64_t{u} * obs);
    }
    DC_RETURN_IF_ERROR(RunBaseline(rows.data(), unique, chunks.data(), parallel));
    for (int i = 0, u = -1; i < batch; ++i) {
      if (u + 1 < unique && first[u + 1] == i) ++u;
      std::copy_n(chunks.begin() + int64_t{u} * chunk, chunk, actions + int64_t{i} * chunk);
    }
    return absl::OkStatus();
  }
  if (vinn_ != nullptr) {
    // The embedding part of each observation only: VINN's distances ignore the joints.
    vinn_->Predict(observations + config_.layout.joint_dim, obs, batch, actions, parallel);
    return absl::OkStatus();
  }
  std::vector<float> normalized(int64_t{batch} * obs), out(int64_t{batch} * chunk_size());
  normalizer_->NormalizeObservation(observations, batch, normalized.data());
  bc_mlp_->Forward(normalized.data(), batch, out.data(), parallel);
  normalizer_->UnnormalizeActions(out.data(), batch, actions);
  return absl::OkStatus();
}

}  // namespace diffclone
