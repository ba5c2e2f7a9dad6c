#include "model/policy.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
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

// What `precision` runs the file's encoder in.
absl::StatusOr<ResNetEncoder::Options> EncoderOptions(const WeightsFile& weights,
                                                      EncoderPrecision precision) {
  const bool bf16_cpu = CpuHasAvx512Bf16() && ResNetEncoder::HasBf16Mode();
  const bool int8_file = ResNetEncoder::IsInt8File(weights);
  switch (precision) {
    case EncoderPrecision::kF32:
      return ResNetEncoder::Options{};
    case EncoderPrecision::kBf16:
      if (!bf16_cpu) {
        return absl::FailedPreconditionError(
            "the encoder's bf16 mode needs oneDNN and a CPU with avx512_bf16");
      }
      return ResNetEncoder::Options{.bf16 = true};
    case EncoderPrecision::kInt8:  // ResNetEncoder::Load says what is missing.
      return ResNetEncoder::Options{.bf16 = bf16_cpu, .int8 = true};
    case EncoderPrecision::kAuto:
      break;
  }
  // Without VNNI oneDNN's u8 x s8 kernels sum pairs of products in int16 (VPMADDUBSW), which
  // saturates on full-range codes: such CPUs run the dequantized weights.
  if (int8_file && ResNetEncoder::HasInt8Mode() && CpuHasAvx512Vnni()) {
    return ResNetEncoder::Options{.bf16 = bf16_cpu, .int8 = true};
  }
  if (!bf16_cpu) return ResNetEncoder::Options{};
  for (const TensorInfo& t : weights.tensors()) {
    if (t.name.rfind("encoder.", 0) == 0 && t.shape.size() == 4) {
      return ResNetEncoder::Options{.bf16 = t.dtype == DType::kBF16};
    }
  }
  return ResNetEncoder::Options{};
}

}  // namespace

std::string Policy::unet_precision() const {
  if (kind() == PolicyKind::kVinn) return "none";
  const char* prefix = kind() == PolicyKind::kDiffusion ? "unet." : "bc_mlp.";
  auto precision = [](DType stored) -> std::string {
    if (stored == DType::kBF16 && GemmRoundsBf16Activations()) return "bf16/bf16";
    if (stored == DType::kI8 && GemmQuantizesInt8Activations()) return "int8/int8";
    return absl::StrCat(stored == DType::kI8 ? "int8" : DTypeName(stored), "/f32");
  };
  // The stored types of the weight matrices (rank >= 2; biases and norms are always f32), in
  // the file's order: an int8 file with parts kept in bf16 says both ("int8/int8+bf16/bf16").
  std::vector<std::string> kinds;
  for (const TensorInfo& t : weights_->tensors()) {
    if (t.name.rfind(prefix, 0) != 0 || t.shape.size() < 2) continue;
    std::string p = precision(t.dtype);
    if (std::find(kinds.begin(), kinds.end(), p) == kinds.end()) kinds.push_back(std::move(p));
  }
  return kinds.empty() ? "f32/f32" : absl::StrJoin(kinds, "+");
}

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
    absl::StatusOr<ResNetEncoder::Options> encoder_options =
        EncoderOptions(*p->weights_, options.encoder_precision);
    if (!encoder_options.ok()) return encoder_options.status();
    p->encoder_bf16_ = encoder_options->bf16;
    absl::StatusOr<std::unique_ptr<ResNetEncoder>> encoder =
        ResNetEncoder::Load(*p->weights_, p->config_.encoder, *encoder_options);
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

absl::Status Policy::CheckObservations(const float* observations, int count) const {
  const int obs = observation_size();
  for (int64_t i = 0; i < int64_t{count} * obs; ++i) {
    if (!std::isfinite(observations[i])) {
      return absl::InvalidArgumentError(
          absl::StrCat("observation ", i / obs, " value ", i % obs, " is not finite"));
    }
  }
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
  if (is_deterministic()) {
    DC_RETURN_IF_ERROR(CheckObservations(observations, batch));
    for (const SampleInputs& inputs : noise) DC_RETURN_IF_ERROR(CheckPrefix(inputs.prefix));
    return RunBaseline(observations, batch, actions, parallel);
  }
  // The loop, cut at its steps, run whole: the batch starts and ends together. StartSamples
  // checks the observations and the sample inputs.
  const std::vector<DenoiseOptions> each(batch, options);
  absl::StatusOr<std::vector<DenoisingSample>> samples =
      StartSamples(observations, each, noise, parallel);
  if (!samples.ok()) return samples.status();
  std::vector<DenoisingSample*> rows(batch);
  for (int b = 0; b < batch; ++b) rows[b] = &(*samples)[b];
  for (int i = 0; i < options.num_inference_steps; ++i) DC_RETURN_IF_ERROR(Step(rows, parallel));
  for (int b = 0; b < batch; ++b) {
    DC_RETURN_IF_ERROR(FinishSample((*samples)[b], actions + int64_t{b} * chunk_size()));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<DenoisingSample>> Policy::StartSamples(
    const float* observations, std::span<const DenoiseOptions> options,
    std::span<const SampleInputs> inputs, const ParallelFor* parallel) const {
  if (parallel == nullptr) parallel = &parallel_;
  if (is_deterministic()) {
    return absl::FailedPreconditionError(
        absl::StrCat("a ", PolicyKindName(kind()), " policy has no denoising steps to start"));
  }
  const int count = static_cast<int>(options.size());
  if (count < 1 || inputs.size() != options.size()) {
    return absl::InvalidArgumentError(
        absl::StrCat(count, " samples with ", inputs.size(), " sample inputs"));
  }
  const int obs = observation_size();
  const int n = chunk_size();
  DC_RETURN_IF_ERROR(CheckObservations(observations, count));
  for (int b = 0; b < count; ++b) {
    const std::string which = count > 1 ? absl::StrCat("sample ", b, ": ") : "";
    if (absl::Status s = ValidateOptions(options[b]); !s.ok()) {
      return absl::InvalidArgumentError(absl::StrCat(which, s.message()));
    }
    DC_RETURN_IF_ERROR(CheckPrefix(inputs[b].prefix));
    if (!inputs[b].initial_noise.empty() && inputs[b].initial_noise.size() != size_t(n)) {
      return absl::InvalidArgumentError(absl::StrCat(
          which, "initial_noise has ", inputs[b].initial_noise.size(), " values, expected ", n,
          " (horizon ", config_.layout.horizon, " x action_dim ", config_.layout.action_dim, ")"));
    }
    const int64_t steps = options[b].num_inference_steps;
    if (!inputs[b].step_noise.empty() && inputs[b].step_noise.size() != size_t(n * steps)) {
      return absl::InvalidArgumentError(absl::StrCat(
          which, "step_noise has ", inputs[b].step_noise.size(), " values, expected ", n * steps));
    }
  }
  std::vector<float> cond_input(int64_t{count} * obs);
  normalizer_->NormalizeObservation(observations, count, cond_input.data());
  auto cond = std::make_shared<const ConditionalUnet1D::CondCache>(
      unet_->PrecomputeCond(cond_input.data(), count, parallel));

  const std::vector<float> origins = normalizer_->ActionOrigins(observations, count);
  const int action_dim = config_.layout.action_dim;
  std::vector<DenoisingSample> samples(count);
  for (int b = 0; b < count; ++b) {
    DenoisingSample& s = samples[b];
    const SampleInputs& in = inputs[b];
    s.options_ = options[b];
    if (!origins.empty()) {
      s.action_origin_.assign(origins.begin() + int64_t{b} * action_dim,
                              origins.begin() + int64_t{b + 1} * action_dim);
    }
    s.seed_ = in.seed;
    absl::StatusOr<std::vector<int>> timesteps =
        scheduler_->Timesteps(options[b].num_inference_steps);
    if (!timesteps.ok()) return timesteps.status();
    s.timesteps_ = *std::move(timesteps);
    s.cond_ = cond;
    s.cond_row_ = b;
    s.step_noise_ = in.step_noise;
    // x_T: injected, or the first draws of the sample's own generator; later step noise
    // continues the same sequence.
    s.rng_ = GaussianNoise(in.seed);
    s.x_.resize(n);
    if (in.initial_noise.empty()) {
      s.rng_.Fill(s.x_.data(), n);
    } else {
      std::copy(in.initial_noise.begin(), in.initial_noise.end(), s.x_.begin());
    }
    // The prefix in the model's space, with its own noise stream; x_T too, at the first
    // step's level.
    if (!in.prefix.actions.empty()) {
      std::vector<float> target(in.prefix.actions.size());
      normalizer_->NormalizeActions(in.prefix.actions.data(), static_cast<int>(target.size()),
                                    s.action_origin_, target.data());
      s.prefix_ = PrefixState(std::move(target), in.prefix.soft_rows * config_.layout.action_dim,
                              config_.layout.action_dim, in.seed,
                              normalizer_->dct() ? &*normalizer_ : nullptr);
      s.prefix_.Impose(scheduler_->alphas_cumprod()[s.timesteps_[0]], s.x_.data());
    }
  }
  return samples;
}

absl::Status Policy::Step(std::span<DenoisingSample* const> samples,
                          const ParallelFor* parallel) const {
  if (parallel == nullptr) parallel = &parallel_;
  if (is_deterministic()) {
    return absl::FailedPreconditionError(
        absl::StrCat("a ", PolicyKindName(kind()), " policy has no denoising steps"));
  }
  const int batch = static_cast<int>(samples.size());
  if (batch < 1) return absl::InvalidArgumentError("Step needs at least one sample");
  const int n = chunk_size();
  std::vector<float> x(int64_t{batch} * n), eps(x.size()), z(n);
  std::vector<int> timesteps(batch);
  std::vector<const float*> cond_rows(batch);
  for (int b = 0; b < batch; ++b) {
    const DenoisingSample& s = *samples[b];
    if (s.done() || s.cond_ == nullptr) {
      return absl::InvalidArgumentError(absl::StrCat("sample ", b, " has no step left"));
    }
    std::copy(s.x_.begin(), s.x_.end(), x.begin() + int64_t{b} * n);
    timesteps[b] = s.next_timestep();
    cond_rows[b] = s.cond_->row(s.cond_row_);
  }
  unet_->ForwardRows(x.data(), batch, config_.layout.horizon, timesteps, cond_rows, eps.data(),
                     /*ws=*/nullptr, parallel);
  for (int b = 0; b < batch; ++b) {
    DenoisingSample& s = *samples[b];
    const DenoiseOptions& o = s.options_;
    const int t = timesteps[b];
    const float* zb = nullptr;
    if (Scheduler::NeedsNoise(o.kind, t, o.eta)) {
      if (s.step_noise_.empty()) {
        s.rng_.Fill(z.data(), n);
        zb = z.data();
      } else {
        zb = s.step_noise_.data() + int64_t{s.step_} * n;
      }
    }
    float* xs = s.x_.data();
    const int prev = s.prev_timestep(*scheduler_);
    DC_RETURN_IF_ERROR(
        scheduler_->StepTo(o.kind, t, prev, eps.data() + int64_t{b} * n, xs, zb, o.eta, n, xs));
    ++s.step_;
    if (s.prefix_.active()) {
      // x is now at the previous timestep's level; after the last step, at none.
      s.prefix_.Impose(!s.done() && prev >= 0 ? scheduler_->alphas_cumprod()[prev] : 1.0f, xs);
    }
  }
  return absl::OkStatus();
}

absl::Status Policy::FinishSample(const DenoisingSample& sample, float* actions) const {
  if (!sample.done() || sample.x_.size() != size_t(chunk_size())) {
    return absl::FailedPreconditionError(
        absl::StrCat("the sample has ", sample.steps_left(), " of its ",
                     sample.options_.num_inference_steps, " steps left"));
  }
  normalizer_->UnnormalizeActions(sample.x_.data(), 1, sample.action_origin_, actions);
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
  normalizer_->UnnormalizeActions(out.data(), batch,
                                  normalizer_->ActionOrigins(observations, batch), actions);
  return absl::OkStatus();
}

}  // namespace diffclone
