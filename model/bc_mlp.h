// TOTO's BC baseline (docs/baselines.md): an MLP from the normalized observation (joints, then
// the image embedding) to the normalized action chunk. Linear layers with a ReLU after every
// hidden one; the last layer is linear. Deterministic.
#ifndef DIFFCLONE_MODEL_BC_MLP_H_
#define DIFFCLONE_MODEL_BC_MLP_H_

#include <memory>
#include <vector>

#include "absl/status/statusor.h"
#include "model/gemm.h"
#include "model/model_config.h"
#include "model/parallel.h"
#include "model/weights_file.h"

namespace diffclone {

class BcMlp {
 public:
  // Reads bc_mlp.layers.<i>.weight [out, in] and .bias [out] for i = 0..hidden_dims.size():
  // in = obs_dim for the first, out = horizon * action_dim for the last. Weights in any
  // stored dtype are read in place; biases are f32.
  static absl::StatusOr<std::unique_ptr<BcMlp>> Load(const WeightsFile& weights,
                                                     const ModelConfig& config);

  // Normalized observations [batch, input_dim()] -> the normalized chunk [batch, output_dim()].
  void Forward(const float* observations, int batch, float* out,
               const ParallelFor* parallel = nullptr) const;

  int input_dim() const { return static_cast<int>(layers_.front().weight.cols); }
  int output_dim() const { return static_cast<int>(layers_.back().weight.rows); }
  int64_t num_parameters() const;

 private:
  struct Layer {
    WeightMatrix weight;  // [out, in]
    const float* bias = nullptr;
  };
  BcMlp() = default;

  std::vector<Layer> layers_;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_BC_MLP_H_
