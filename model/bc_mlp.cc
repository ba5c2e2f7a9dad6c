#include "model/bc_mlp.h"

#include <algorithm>
#include <string>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone {

absl::StatusOr<std::unique_ptr<BcMlp>> BcMlp::Load(const WeightsFile& weights,
                                                   const ModelConfig& config) {
  std::vector<int> dims = {config.layout.obs_dim()};
  dims.insert(dims.end(), config.policy.hidden_dims.begin(), config.policy.hidden_dims.end());
  dims.push_back(config.layout.horizon * config.layout.action_dim);
  std::unique_ptr<BcMlp> mlp(new BcMlp());
  for (size_t i = 0; i + 1 < dims.size(); ++i) {
    const std::string prefix = absl::StrCat("bc_mlp.layers.", i, ".");
    const int in = dims[i], out = dims[i + 1];
    DC_ASSIGN_OR_RETURN(WeightMatrix w, LoadWeightMatrix(weights, prefix + "weight", {out, in}));
    DC_ASSIGN_OR_RETURN(TensorRef b, weights.Get(prefix + "bias", {out}));
    mlp->layers_.push_back({w, b.data});
  }
  return mlp;
}

int64_t BcMlp::num_parameters() const {
  int64_t n = 0;
  for (const Layer& l : layers_) n += l.weight.rows * (l.weight.cols + 1);
  return n;
}

void BcMlp::Forward(const float* observations, int batch, float* out,
                    const ParallelFor* parallel) const {
  // Activations are [features, batch], so each layer is one GEMM of its stored weights
  // ([out, in], read in place in their dtype) with the whole batch.
  const int64_t in_dim = input_dim();
  std::vector<float> x(in_dim * batch), y;
  for (int b = 0; b < batch; ++b) {
    for (int64_t f = 0; f < in_dim; ++f) x[f * batch + b] = observations[b * in_dim + f];
  }
  for (size_t i = 0; i < layers_.size(); ++i) {
    const Layer& layer = layers_[i];
    const int64_t rows = layer.weight.rows;
    y.resize(rows * batch);
    for (int64_t r = 0; r < rows; ++r) {
      std::fill(y.begin() + r * batch, y.begin() + (r + 1) * batch, layer.bias[r]);
    }
    GemmAccumulate(layer.weight, x.data(), batch, y.data(), parallel);
    if (i + 1 < layers_.size()) {
      for (float& v : y) v = std::max(v, 0.0f);
    }
    std::swap(x, y);
  }
  const int64_t out_dim = output_dim();
  for (int b = 0; b < batch; ++b) {
    for (int64_t f = 0; f < out_dim; ++f) out[b * out_dim + f] = x[f * batch + b];
  }
}

}  // namespace diffclone
