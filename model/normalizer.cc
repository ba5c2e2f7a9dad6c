#include "model/normalizer.h"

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

void Normalizer::UnnormalizeActions(const float* x, int batch, float* out) const {
  const int period = static_cast<int>(action_scale_.size());
  for (int i = 0; i < batch * action_total_; ++i) {
    const int f = i % period;
    out[i] = mean_std_ ? action_offset_[f] + action_scale_[f] * x[i]
                       : (x[i] - action_offset_[f]) / action_scale_[f];
  }
}

void Normalizer::NormalizeActions(const float* actions, int n, float* out) const {
  const int period = static_cast<int>(action_scale_.size());
  for (int i = 0; i < n; ++i) {
    const int f = i % period;
    if (!mean_std_) {
      out[i] = actions[i] * action_scale_[f] + action_offset_[f];
    } else {
      // A std of 0 (a dimension the data never moved): every sample gives the mean there.
      out[i] = action_scale_[f] == 0 ? 0.0f : (actions[i] - action_offset_[f]) / action_scale_[f];
    }
  }
}

}  // namespace diffclone
