// A loaded DiffClone policy: observation (image or embedding, plus joints) -> action chunk.
// Owns the weights file and every network built on it. All methods are const and thread-safe,
// so one Policy serves many worker threads.
//
// The file's policy.kind decides what computes the chunk (docs/baselines.md): the diffusion
// U-Net and a scheduler (every file without a "policy" section), or one of the paper's
// deterministic baselines, bc_mlp (an MLP) and vinn (nearest neighbours). All three share the
// encoder, the observation layout and Denoise(), so the server runs them alike.
#ifndef DIFFCLONE_MODEL_POLICY_H_
#define DIFFCLONE_MODEL_POLICY_H_

#include <cstdint>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "absl/functional/function_ref.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "model/bc_mlp.h"
#include "model/denoising_sample.h"
#include "model/model_config.h"
#include "model/normalizer.h"
#include "model/parallel.h"
#include "model/preprocess.h"
#include "model/resnet.h"
#include "model/scheduler.h"
#include "model/unet.h"
#include "model/vinn.h"
#include "model/weights_file.h"

namespace diffclone {

// A request's sampling settings, as a client sends them; unset ones take the model's defaults.
struct SamplingRequest {
  std::optional<SchedulerKind> kind;
  std::optional<int64_t> num_inference_steps;
  std::optional<double> eta;
  std::optional<uint64_t> seed;
  bool has_initial_noise = false;
};

// What a request's chunks are computed with.
struct Sampling {
  DenoiseOptions options;
  uint64_t seed = 0;  // Sample i uses seed + i.
};

// Rows a sample must begin with: real-time chunking the diffusion way, by inpainting
// (docs/api.md, "Continuing the motion"). A robot executes `rows` more targets of its current
// chunk while the next one is computed; given them, the denoising loop keeps the sample
// consistent with them at every step (RePaint, Diffuser): after each scheduler step the first
// rows - soft_rows rows of x are replaced by the prefix, normalized and noised to that step's
// level (sqrt(abar) * y + sqrt(1 - abar) * eps), and the soft rows after them are blended
// toward it with a weight that decays to zero (real-time chunking's soft mask). The final
// chunk's hard rows equal the prefix (to float rounding); the rows after continue from it.
struct ActionPrefix {
  std::span<const float> actions;  // rows * action_dim absolute targets (robot units), row 0
                                   // the chunk's first; empty: no prefix.
  int soft_rows = 0;               // The last soft_rows rows only guide.
};

// One sample's inputs besides the observation: its randomness (a seed, or injected draws: the
// parity tests, reproducible clients) and the prefix it continues.
struct SampleInputs {
  uint64_t seed = 0;
  std::span<const float> initial_noise;  // Empty, or horizon * action_dim values: x_T.
  // Empty, or num_inference_steps * horizon * action_dim: the z of each step, in order (the
  // ones at steps that add no noise are ignored).
  std::span<const float> step_noise;
  // Diffusion policies only. Its noise comes from a stream of its own (seeded from `seed`), so
  // the sample's other draws are the same with and without it.
  ActionPrefix prefix;
};

enum class EncoderPrecision {
  kAuto,  // int8 for an int8 encoder (oneDNN builds, CPUs with avx512_vnni: without it
          // oneDNN's u8 x s8 kernels saturate int16 pair sums); bf16 when the file stores the
          // encoder's weights in bf16 and the CPU has avx512_bf16 (a bf16 file is the speed
          // mode); fp32 otherwise.
  kF32,   // The parity mode (an int8 file's dequantized weights).
  kBf16,  // ResNetEncoder::Options::bf16 (oneDNN builds; CPUs with avx512_bf16).
  kInt8,  // ResNetEncoder::Options::int8 (oneDNN builds; int8 files), the stem in bf16 where
          // the CPU has avx512_bf16.
};

struct PolicyOptions {
  // Threads for one Denoise's U-Net GEMMs (a pool the Policy owns; 1 = the calling thread
  // only). Concurrent Denoise calls share the pool: their parallel sections take turns.
  int num_threads = 1;
  EncoderPrecision encoder_precision = EncoderPrecision::kAuto;
};

class Policy {
 public:
  // Opens `path`, checks every tensor against the configuration it carries (missing,
  // mis-shaped and unused tensors are errors naming the tensor) and builds the networks.
  static absl::StatusOr<std::unique_ptr<Policy>> Load(const std::string& path,
                                                      const PolicyOptions& options = {});

  const ModelConfig& config() const { return config_; }
  const WeightsFile& weights() const { return *weights_; }
  PolicyKind kind() const { return config_.policy.kind; }
  // bc_mlp and vinn: the same chunk for the same observation, whatever the options and noise.
  bool is_deterministic() const { return kind() != PolicyKind::kDiffusion; }
  bool has_encoder() const { return encoder_ != nullptr; }
  // What the encoder computes in: "f32", "bf16" or "int8" (u8 activations, s8 weights; the
  // stem in bf16 or f32), "none" without an encoder.
  const char* encoder_precision() const {
    if (encoder_ == nullptr) return "none";
    if (encoder_->int8()) return "int8";
    return encoder_bf16_ ? "bf16" : "f32";
  }
  // What the U-Net's (bc_mlp's) products multiply, "weights/activations" (ModelInfo's
  // unet_precision): f32/f32, f16/f32, bf16/f32, bf16/bf16, int8/f32, int8/int8 (K up to
  // kGemmInt8DotMaxK; longer products widen the weights), joined by "+" when the layers differ
  // (export.py --int8-keep); "none" for vinn.
  std::string unet_precision() const;
  const ResNetEncoder* encoder() const { return encoder_.get(); }
  // Diffusion policies only.
  const ConditionalUnet1D& unet() const { return *unet_; }
  const Scheduler& scheduler() const { return *scheduler_; }
  // The baselines' heads (null for the other kinds).
  const BcMlp* bc_mlp() const { return bc_mlp_.get(); }
  const Vinn* vinn() const { return vinn_.get(); }
  // horizon * action_dim: floats per action chunk.
  int chunk_size() const { return config_.layout.horizon * config_.layout.action_dim; }
  // n_obs_steps * (joint_dim + embedding_dim) floats per observation.
  int observation_size() const { return config_.layout.n_obs_steps * config_.layout.obs_dim(); }

  // The scheduler settings used when a request does not choose. Deterministic kinds have no
  // scheduler: {kDdpm, 0 steps, eta 0}, which they ignore.
  DenoiseOptions default_options() const;
  // The scheduler's training timesteps (the most a request may ask for); 0 without one.
  int num_train_timesteps() const;
  // The settings a request's chunks are computed with. Diffusion: the request's settings over
  // the defaults, checked (errors name the field: num_inference_steps, eta), DDPM's eta set to
  // 0 (it has none, and requests batch by settings), an unset seed from `draw_seed`. The
  // deterministic kinds sample nothing: the settings are ignored, so a client set up for a
  // diffusion model works unchanged, and the seed is only echoed (0 when unset); but initial
  // noise is refused, since dropping it would silently lose the caller's data. `model` names
  // the model in errors.
  absl::StatusOr<Sampling> ResolveSampling(const SamplingRequest& request, absl::string_view model,
                                           absl::FunctionRef<uint64_t()> draw_seed) const;
  // Whether samples can begin with an ActionPrefix: the diffusion policies.
  bool supports_prefix() const { return !is_deterministic(); }
  // An ActionPrefix fits the model: whole rows, at most the horizon, finite, soft_rows in
  // range, and a model that supports it. Errors (INVALID_ARGUMENT) name prefix_actions or
  // soft_overlap_steps. The server checks each request with it, so that Denoise, which checks
  // again, never fails a batch for one request's prefix.
  absl::Status CheckPrefix(const ActionPrefix& prefix) const;
  // Steps in [1, num_train_timesteps], eta in [0, 1]; errors name the field. Always OK for
  // the deterministic kinds, which ignore the options.
  absl::Status ValidateOptions(const DenoiseOptions& options) const;

  // Preprocess + encoder: embeddings [images.size(), embedding_dim]. The images are
  // preprocessed on `parallel`'s threads, one image each.
  absl::Status Encode(std::span<const RgbImageView> images, float* embeddings,
                      ResNetEncoder::Workspace* workspace = nullptr,
                      const ParallelFor* parallel = nullptr) const;  // Null: own pool.
  // Encode in two halves, for callers that preprocess each image where they decode it (the
  // server's batcher, on its threads): the encoder input of one image, [3, crop, crop] floats
  // (resized, cropped, normalized; errors name what is wrong with the image), and the encoder
  // on `count` such inputs. Both need an encoder (FailedPrecondition otherwise).
  int64_t encoder_input_size() const;
  absl::Status PreprocessImage(const RgbImageView& image, float* encoder_input) const;
  absl::Status EncodeInputs(const float* encoder_inputs, int count, float* embeddings,
                            ResNetEncoder::Workspace* workspace = nullptr,
                            const ParallelFor* parallel = nullptr) const;

  // The denoising loop for a batch that shares `options`: raw observations
  // [batch, observation_size()] (per observation step: joints, then embedding) ->
  // actions [batch, chunk_size()] in the robot's units. `noise` has one entry per sample.
  // `parallel` splits the maths; null means the Policy's own pool (PolicyOptions).
  // A sample with a prefix (SampleInputs::prefix) begins with it; prefixes are checked here
  // (INVALID_ARGUMENT naming prefix_actions or soft_overlap_steps). For bc_mlp and vinn the
  // head runs instead (the "denoise" phase of a baseline): `options`
  // and `noise` are not used (noise may be empty or have one entry per sample), and a row
  // equal to the one before it is computed once (a request's samples arrive as such rows).
  absl::Status Denoise(const float* observations, int batch, const DenoiseOptions& options,
                       std::span<const SampleInputs> noise, float* actions,
                       const ParallelFor* parallel = nullptr) const;
  // The denoising loop cut at its steps, for step-level batching (model/denoising_sample.h).
  // Starts samples.size() samples: sample i of observation observations[i * observation_size()
  // ...], with options[i] and inputs[i], checked as Denoise checks them (errors name the
  // sample). Their cond terms are computed together. Diffusion policies only
  // (FAILED_PRECONDITION for the deterministic kinds, which have no steps).
  absl::StatusOr<std::vector<DenoisingSample>> StartSamples(
      const float* observations, std::span<const DenoiseOptions> options,
      std::span<const SampleInputs> inputs, const ParallelFor* parallel = nullptr) const;
  // One step of every sample, in one U-Net pass over them all: each at its own timestep of its
  // own schedule (DDPM and DDIM, any step count). None may be done (INVALID_ARGUMENT).
  absl::Status Step(std::span<DenoisingSample* const> samples,
                    const ParallelFor* parallel = nullptr) const;
  // A done sample's chunk, chunk_size() floats in the robot's units.
  absl::Status FinishSample(const DenoisingSample& sample, float* actions) const;

  // The Policy's pool as a ParallelFor (num_threads 1 and no pool when PolicyOptions said 1).
  const ParallelFor* parallel() const { return &parallel_; }

 private:
  Policy() = default;

  std::unique_ptr<WeightsFile> weights_;
  ModelConfig config_;
  std::unique_ptr<ResNetEncoder> encoder_;
  bool encoder_bf16_ = false;
  absl::Status LoadDiffusion(const std::string& path);
  // INVALID_ARGUMENT naming the first value of `count` raw observations that is not finite.
  absl::Status CheckObservations(const float* observations, int count) const;
  absl::Status LoadBaseline();
  absl::Status RunBaseline(const float* observations, int batch, float* actions,
                           const ParallelFor* parallel) const;

  std::unique_ptr<ConditionalUnet1D> unet_;
  std::unique_ptr<BcMlp> bc_mlp_;
  std::unique_ptr<Vinn> vinn_;
  std::optional<Scheduler> scheduler_;
  std::optional<Normalizer> normalizer_;
  std::unique_ptr<ThreadPool> pool_;
  ParallelFor parallel_;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_POLICY_H_
