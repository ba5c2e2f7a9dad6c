#include "model/normalizer.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

absl::StatusOr<std::vector<float>> Read(const WeightsFile& w, const std::string& name, int n) {
  // Finite: WeightsFile::Open checks every tensor.
  DC_ASSIGN_OR_RETURN(TensorRef t, w.Get(name, {n}));
  return std::vector<float>(t.data, t.data + n);
}

}  // namespace

absl::StatusOr<Normalizer> Normalizer::Load(const WeightsFile& w, const ModelConfig& config) {
  const LayoutConfig& l = config.layout;
  Normalizer n;
  n.obs_total_ = l.n_obs_steps * l.obs_dim();
  n.action_total_ = l.horizon * l.action_dim;
  n.action_dim_ = l.action_dim;
  if (l.actions == LayoutConfig::Actions::kRelative) {
    n.latest_obs_ = (l.n_obs_steps - 1) * l.obs_dim();
  }
  n.increments_ = l.actions == LayoutConfig::Actions::kIncrements;
  if (config.normalizer.type == "mean_std") {
    // DiffClone: obs_n = (obs - mean) / std; a = mean + std * x over the flat chunk.
    DC_ASSIGN_OR_RETURN(std::vector<float> mean, Read(w, "normalizer.inp_mean", l.obs_dim()));
    DC_ASSIGN_OR_RETURN(std::vector<float> std, Read(w, "normalizer.inp_std", l.obs_dim()));
    DC_ASSIGN_OR_RETURN(std::vector<float> out_mean,
                        Read(w, "normalizer.out_mean", n.action_total_));
    DC_ASSIGN_OR_RETURN(std::vector<float> out_std, Read(w, "normalizer.out_std", n.action_total_));
    n.obs_scale_.resize(l.obs_dim());
    n.obs_offset_.resize(l.obs_dim());
    for (int i = 0; i < l.obs_dim(); ++i) {
      if (std[i] == 0) {
        return absl::InvalidArgumentError(
            absl::StrCat(w.path(), ": tensor 'normalizer.inp_std'[", i, "] is 0"));
      }
      // Kept as a division so fp32 results equal PyTorch's (x - m) / s bit for bit.
      n.obs_scale_[i] = std[i];
      n.obs_offset_[i] = mean[i];
    }
    n.action_scale_ = std::move(out_std);
    n.action_offset_ = std::move(out_mean);
    n.mean_std_ = true;
  } else {
    // LinearNormalizer: y = x * scale + offset per feature; actions invert it.
    DC_ASSIGN_OR_RETURN(std::vector<float> scale, Read(w, "normalizer.obs.scale", l.obs_dim()));
    DC_ASSIGN_OR_RETURN(std::vector<float> offset, Read(w, "normalizer.obs.offset", l.obs_dim()));
    DC_ASSIGN_OR_RETURN(std::vector<float> ascale,
                        Read(w, "normalizer.action.scale", l.action_dim));
    DC_ASSIGN_OR_RETURN(std::vector<float> aoffset,
                        Read(w, "normalizer.action.offset", l.action_dim));
    for (int i = 0; i < l.action_dim; ++i) {
      if (ascale[i] == 0) {
        return absl::InvalidArgumentError(
            absl::StrCat(w.path(), ": tensor 'normalizer.action.scale'[", i, "] is 0"));
      }
    }
    n.obs_scale_ = std::move(scale);
    n.obs_offset_ = std::move(offset);
    n.action_scale_ = std::move(ascale);
    n.action_offset_ = std::move(aoffset);
    n.mean_std_ = false;
  }
  return n;
}

void Normalizer::NormalizeObservation(const float* obs, int batch, float* out) const {
  const int period = static_cast<int>(obs_scale_.size());
  for (int i = 0; i < batch * obs_total_; ++i) {
    const int f = i % period;
    out[i] = mean_std_ ? (obs[i] - obs_offset_[f]) / obs_scale_[f]
                       : obs[i] * obs_scale_[f] + obs_offset_[f];
  }
}

std::vector<float> Normalizer::ActionOrigins(const float* obs, int batch) const {
  if (latest_obs_ < 0) return {};
  std::vector<float> origins(int64_t{batch} * action_dim_);
  for (int b = 0; b < batch; ++b) {
    std::copy_n(obs + int64_t{b} * obs_total_ + latest_obs_, action_dim_,
                origins.begin() + int64_t{b} * action_dim_);
  }
  return origins;
}

void Normalizer::UnnormalizeActions(const float* x, int batch, std::span<const float> origins,
                                    float* out) const {
  const int period = static_cast<int>(action_scale_.size());
  for (int i = 0; i < batch * action_total_; ++i) {
    const int f = i % period;
    out[i] = mean_std_ ? action_offset_[f] + action_scale_[f] * x[i]
                       : (x[i] - action_offset_[f]) / action_scale_[f];
    if (!origins.empty()) {
      out[i] += origins[int64_t{i / action_total_} * action_dim_ + i % action_dim_];
    }
    // Row r > 0 of a chunk adds to row r - 1, already a target.
    if (increments_ && i % action_total_ >= action_dim_) out[i] += out[i - action_dim_];
  }
}

void Normalizer::NormalizeActions(const float* actions, int n, std::span<const float> origin,
                                  float* out) const {
  const int period = static_cast<int>(action_scale_.size());
  for (int i = 0; i < n; ++i) {
    const int f = i % period;
    float a = origin.empty() ? actions[i] : actions[i] - origin[i % action_dim_];
    if (increments_ && i >= action_dim_) a = actions[i] - actions[i - action_dim_];
    if (!mean_std_) {
      out[i] = a * action_scale_[f] + action_offset_[f];
    } else {
      // A std of 0 (a dimension the data never moved): every sample gives the mean there.
      out[i] = action_scale_[f] == 0 ? 0.0f : (a - action_offset_[f]) / action_scale_[f];
    }
  }
}

}  // namespace diffclone
