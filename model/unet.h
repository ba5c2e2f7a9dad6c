// Diffusion Policy's ConditionalUnet1D (CNN variant, FiLM conditioning), as DiffClone uses it,
// for any UnetConfig. Weights are read in place from the WeightsFile under "unet.", which must
// outlive the model. Activations are (C, B*T) row-major (model/layers.h).
//
// Conditioning uses the exact linear-algebra split of every residual block's FiLM encoder:
//   Linear(Mish([temb(t); obs])) = W_t Mish(temb(t)) + (W_o Mish(obs) + b)
// where W_t / W_o are the first step_dim / last global_cond_dim columns of the weight. The obs
// term is per request (PrecomputeCond, reused over all denoising steps); the time term depends
// only on the integer timestep and is cached inside the model.
//
// The time-term cache is filled lazily, one entry per distinct timestep, under a mutex (one
// uncontended lock per Forward). It is not precomputed at load because the U-Net does not know
// the scheduler's num_train_timesteps and a DDIM request touches only a few steps; an entry
// costs embed_size floats (full model: 14,336 floats = 56 KB, 5.6 MB for all 100 steps) and
// about 7 MFLOP once. WarmTimestepCache(N) fills it ahead so no request pays for it.
#ifndef DIFFCLONE_MODEL_UNET_H_
#define DIFFCLONE_MODEL_UNET_H_

#include <cstdint>
#include <memory>
#include <mutex>
#include <span>
#include <unordered_map>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "model/layers.h"
#include "model/model_config.h"
#include "model/parallel.h"
#include "model/weights_file.h"

namespace diffclone {

class ConditionalUnet1D {
 public:
  // The per-request FiLM terms W_o Mish(global_cond) + b of every residual block, for each
  // batch item. Immutable once made; may be shared by threads.
  class CondCache {
   public:
    CondCache() = default;
    int batch() const { return batch_; }
    // Batch item b's terms (embed_size floats), for ForwardRows.
    const float* row(int b) const { return data_.data() + int64_t(b) * embed_size_; }

   private:
    friend class ConditionalUnet1D;
    int batch_ = 0;
    int64_t embed_size_ = 0;
    std::vector<float> data_;  // [batch, embed_size]: block i at columns [offset_i, +channels_i).
  };

  // Scratch memory for Forward. Not thread-safe: one per thread (or per call). It grows to the
  // largest (batch, horizon) it has seen and is then reused without allocating.
  class Workspace {
   private:
    friend class ConditionalUnet1D;
    std::vector<float> buffer_;
  };

  static absl::StatusOr<std::unique_ptr<ConditionalUnet1D>> Load(const WeightsFile& weights,
                                                                 const UnetConfig& config);

  ConditionalUnet1D(const ConditionalUnet1D&) = delete;
  ConditionalUnet1D& operator=(const ConditionalUnet1D&) = delete;

  const UnetConfig& config() const { return config_; }
  int num_levels() const { return static_cast<int>(config_.down_dims.size()); }
  // Horizons must be divisible by this (2^(levels-1)).
  int horizon_multiple() const { return 1 << (num_levels() - 1); }
  // OK when Forward accepts (batch, horizon); otherwise says why.
  absl::Status CheckShape(int batch, int horizon) const;

  // global_cond [batch, global_cond_dim] row-major (may be null when global_cond_dim is 0).
  // `parallel` (may be null, here and in Forward) splits the GEMMs' rows over threads.
  CondCache PrecomputeCond(const float* global_cond, int batch,
                           const ParallelFor* parallel = nullptr) const;

  // sample, out: [batch, horizon, input_dim] row-major (PyTorch's (B, T, C) layout); out may
  // equal sample. `cond` must come from PrecomputeCond with the same batch. Thread-safe: many
  // threads may call Forward on one model at once. With ws == nullptr a thread-local
  // Workspace is used. Preconditions (CheckShape, cond.batch() == batch) abort when violated.
  void Forward(const float* sample, int batch, int horizon, int timestep, const CondCache& cond,
               float* out, Workspace* ws = nullptr, const ParallelFor* parallel = nullptr) const;
  // The same pass over rows that need not share anything but the horizon: row b is at
  // timesteps[b] and conditioned by cond_rows[b] (a CondCache::row of any cache of this model).
  // What step-level batching runs: rows of different requests, each at its own denoising step.
  // A row's output does not depend on what the other rows are beyond the kernels' choice by
  // batch width (model/gemm.h: the portable path gives every row the same bits at any batch).
  void ForwardRows(const float* sample, int batch, int horizon, std::span<const int> timesteps,
                   std::span<const float* const> cond_rows, float* out, Workspace* ws = nullptr,
                   const ParallelFor* parallel = nullptr) const;
  // Convenience: PrecomputeCond + Forward.
  void Forward(const float* sample, int batch, int horizon, int timestep, const float* global_cond,
               float* out) const;

  // Fills the timestep cache for timesteps 0..n-1 (optional: entries are made on first use).
  void WarmTimestepCache(int n) const;
  size_t TimestepCacheSize() const;
  // Timesteps beyond this many distinct values are computed per call, not cached.
  static constexpr size_t kMaxCachedTimesteps = 4096;

 private:
  struct ResBlock {
    int cin = 0, cout = 0;
    Conv1d conv0, conv1;
    GroupNorm norm0, norm1;
    bool has_residual = false;
    Conv1d residual;
    WeightMatrix cond_weight;  // [channels, step_dim + global_cond_dim], stored dtype.
    TensorRef cond_bias;       // [channels]
    int channels = 0;          // 2*cout with FiLM scale, else cout.
    int64_t offset = 0;        // Column of this block's terms in the [*, embed_size] caches.
  };
  struct Level {
    ResBlock block0, block1;
    bool has_down = false;
    Conv1d down;
  };
  struct UpLevel {
    ResBlock block0, block1;
    ConvTranspose1d up;
  };

  explicit ConditionalUnet1D(const UnetConfig& config);
  absl::Status LoadBlock(const WeightsFile& weights, const std::string& prefix, int cin, int cout,
                         ResBlock* block);
  std::vector<const ResBlock*> Blocks() const;

  // W_t Mish(temb(t)) for every block, [embed_size]; cached per timestep.
  std::shared_ptr<const std::vector<float>> TimeTerms(int timestep) const;
  std::vector<float> ComputeTimeTerms(int timestep) const;

  // time_rows[b], cond_rows[b]: row b's W_t Mish(temb) and cond terms ([embed_size] each).
  void RunBlock(const ResBlock& rb, const float* x, int batch, int t, const float* const* time_rows,
                const float* const* cond_rows, float* a, float* scratch, float* out,
                const ParallelFor* parallel) const;

  UnetConfig config_;
  Linear step_fc1_, step_fc2_;
  SinusoidalPosEmb pos_emb_;
  std::vector<Level> down_;
  ResBlock mid_[2];
  std::vector<UpLevel> up_;
  Conv1d final_conv_;
  GroupNorm final_norm_;
  Conv1d final_out_;
  int64_t embed_size_ = 0;  // Sum of every block's channels.

  mutable std::mutex cache_mu_;
  mutable std::unordered_map<int, std::shared_ptr<const std::vector<float>>> time_cache_;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_UNET_H_
