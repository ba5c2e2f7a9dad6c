// Observation and action normalization: DiffClone's per-dimension mean/std, or Diffusion
// Policy's min-max LinearNormalizer (x * scale + offset).
#ifndef DIFFCLONE_MODEL_NORMALIZER_H_
#define DIFFCLONE_MODEL_NORMALIZER_H_

#include <span>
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
  // What the actions of each of `batch` observations (raw, as for NormalizeObservation) are
  // relative to: with layout.actions 'relative', the latest step's first action_dim joint
  // positions, [batch, action_dim]; otherwise empty (absolute targets).
  std::vector<float> ActionOrigins(const float* obs, int batch) const;
  // x: [batch, horizon * action_dim] in the model's space -> actions (joint targets; with
  // layout.actions 'increments' the rows are summed up). `origins`: what ActionOrigins gave
  // for the batch's observations (ignored when empty).
  void UnnormalizeActions(const float* x, int batch, std::span<const float> origins,
                          float* out) const;
  // The inverse for one chunk: its first n values (whole rows) -> the model's space, relative
  // to `origin` (one observation's ActionOrigins; ignored when empty).
  void NormalizeActions(const float* actions, int n, std::span<const float> origin,
                        float* out) const;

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
  int action_dim_ = 0;
  int latest_obs_ = -1;  // Offset of the latest observation step's joints; -1: not relative.
  bool increments_ = false;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_NORMALIZER_H_
