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
  // relative to: with layout.actions 'relative' or 'dct_relative', the latest step's first
  // action_dim joint positions, [batch, action_dim]; otherwise empty (absolute targets).
  std::vector<float> ActionOrigins(const float* obs, int batch) const;
  // x: [batch, horizon * action_dim] in the model's space -> actions (joint targets; with
  // layout.actions 'increments' the rows are summed up, with 'dct' and 'dct_relative' the
  // coefficients transformed back to rows). `origins`: what ActionOrigins gave
  // for the batch's observations (ignored when empty).
  void UnnormalizeActions(const float* x, int batch, std::span<const float> origins,
                          float* out) const;
  // The inverse for one chunk: its first n values (whole rows) -> the model's space, relative
  // to `origin` (one observation's ActionOrigins; ignored when empty). With dct(), whose
  // coefficients each depend on every row, the rows' space instead: what RowsFromModel gives
  // for the chunk that has these targets.
  void NormalizeActions(const float* actions, int n, std::span<const float> origin,
                        float* out) const;

  // layout.actions 'dct' and 'dct_relative': the model's space is not row by row. A chunk x in it
  // is dct_offset + RowsFromModel(x) in targets, and RowsFromModel is linear: an inpainting prefix
  // is imposed on RowsFromModel(x) by MatchRows and MeetRows (PrefixState).
  bool dct() const { return !dct_.empty(); }
  // One chunk, [horizon * action_dim]; dct() only. May write over x.
  void RowsFromModel(const float* x, float* rows) const;
  // dct(): moves the chunk x by the smallest change in the model's space that makes the first
  // n values (whole rows) of RowsFromModel(x) equal `rows` where `weights` is 1, and pulls
  // them toward `rows` where it is in (0, 1) (0: not at all). The model's space divides each
  // coefficient by its spread in the data, so the change goes into the coefficients the data
  // moves most, the slow ones: the chunk bends smoothly to meet the rows. (Replacing the rows,
  // or blending them row by row, and mapping back would put steps into the chunk, which in
  // the fast coefficients are many times their spread.) It is the posterior mean of a Gaussian
  // on the coefficients with the data's spreads, around x, given the rows: the hard ones
  // (weight 1, which come first) exactly, the soft ones as observations whose variance is
  // (1 - w) / w times the row's variance given the hard rows (one soft row alone is pulled w
  // of the way, as a row-by-row blend would).
  void MatchRows(const float* rows, const float* weights, int n, float* x) const;
  // dct(): makes the first n values (whole rows) of RowsFromModel(x) equal `rows` exactly, and
  // bends the rows after them to leave the last of those rows at its position and slope, the
  // bend faded out to nothing over kMeetFadeRows rows (a raised cosine), so that the chunk
  // continues the prefix's motion without a step in position or velocity and returns to its
  // own plan.
  void MeetRows(const float* rows, int n, float* x) const;
  // A longer bend asks less acceleration (its slope term's falls as 1/F, its position term's as
  // 1/F^2) but keeps the old plan longer: over 24 rows, real-time pours fell from 100% to 70%
  // all poured (docs/results.md, "The bend's length").
  static constexpr int kMeetFadeRows = 16;
  int chunk_size() const { return action_total_; }

 private:
  void InitDct(int horizon);
  // Coefficients (unnormalized, one chunk) -> rows: D^T c per action dimension.
  void FromCoefficients(const float* c, float* rows) const;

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
  // dct(): the orthonormal DCT-II, dct_[k * horizon + r] (coefficients = D rows, rows = D^T
  // coefficients), and the targets of x = 0, D^T action_offset_.
  std::vector<float> dct_, dct_offset_;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_NORMALIZER_H_
