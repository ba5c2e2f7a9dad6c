// Observation and action normalization: DiffClone's per-dimension mean/std, or Diffusion
// Policy's min-max LinearNormalizer (x * scale + offset).
#ifndef DIFFCLONE_MODEL_NORMALIZER_H_
#define DIFFCLONE_MODEL_NORMALIZER_H_

#include <vector>

#include "absl/status/statusor.h"
#include "model/model_config.h"
#include "model/weights_file.h"

namespace diffclone {

class Normalizer {
 public:
  static absl::StatusOr<Normalizer> Load(const WeightsFile& weights, const ModelConfig& config);

  // obs: [batch, n_obs_steps * obs_dim], raw -> normalized (the U-Net's global_cond).
  void NormalizeObservation(const float* obs, int batch, float* out) const;
  // x: [batch, horizon * action_dim] in the model's space -> actions.
  void UnnormalizeActions(const float* x, int batch, float* out) const;
  // The inverse: the first n values of one chunk of actions -> the model's space.
  void NormalizeActions(const float* actions, int n, float* out) const;

 private:
  // mean_std: obs_scale_/offset_ hold std/mean and actions are offset + scale * x.
  // min_max: they hold the LinearNormalizer's scale/offset and actions invert it.
  // Observation vectors repeat with period obs_dim (n_obs_steps frames), actions with the
  // length of the action vectors (the whole chunk for mean_std, action_dim for min_max).
  std::vector<float> obs_scale_, obs_offset_;
  std::vector<float> action_scale_, action_offset_;
  bool mean_std_ = true;
  int obs_total_ = 0;
  int action_total_ = 0;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_NORMALIZER_H_
