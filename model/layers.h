// The 1-D layers of the U-Net, on activations laid out channel-major with the batch folded into
// the columns: a (C, B*T) row-major float matrix whose column b*T + t is time step t of batch
// item b. A convolution is then one GEMM of the weight, read in place from the weights file,
// with an im2col buffer. Layers hold only views into the WeightsFile, which must outlive them.
#ifndef DIFFCLONE_MODEL_LAYERS_H_
#define DIFFCLONE_MODEL_LAYERS_H_

#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "model/gemm.h"
#include "model/parallel.h"
#include "model/tensor.h"
#include "model/weights_file.h"

namespace diffclone {

// x * tanh(softplus(x)), computed as x * (n / (n + 2)) with n = e^x (e^x + 2), which equals
// tanh(log1p(e^x)) and is safe for any x (the exponent is capped where the ratio is 1).
float Mish(float x);
void MishInPlace(float* x, int64_t n);

// out[M, N] (row-major) = op(A) * B, or += with `accumulate`; B is [K, N] row-major and op(A)
// is A stored row-major as [M, K], or with `trans_a` the transpose of A stored as [K, M]. Every
// layer's maths goes through this one product so a tuned kernel can replace it in one place.
void Gemm(const float* a, bool trans_a, int64_t m, int64_t k, const float* b, int64_t n, float* out,
          bool accumulate);
// Sets every row r of out[M, N] to bias[r] (0 where bias is null); AddRows adds it instead.
// Rows are split over `parallel` when there are enough values.
void FillRows(const float* bias, int64_t m, int64_t n, float* out,
              const ParallelFor* parallel = nullptr);
void AddRows(const float* bias, int64_t m, int64_t n, float* out,
             const ParallelFor* parallel = nullptr);

// The fewest values an element-wise pass hands a thread (ParallelRanges' min_items, counted in
// values): below it, waking the other core costs more than the pass.
inline constexpr int64_t kMinValuesPerThread = 1 << 13;

// torch.nn.Conv1d(in, out, kernel_size, stride, padding) with zero padding per batch item.
// weight [out, in, K] is used as the row-major matrix [out, in*K], in its stored dtype.
class Conv1d {
 public:
  // padding < 0 means kernel_size / 2. Fetches `prefix.weight` and `prefix.bias`.
  static absl::StatusOr<Conv1d> Load(const WeightsFile& weights, const std::string& prefix,
                                     int in_channels, int out_channels, int kernel_size,
                                     int stride = 1, int padding = -1);

  int in_channels() const { return cin_; }
  int out_channels() const { return cout_; }
  int kernel_size() const { return k_; }
  int OutputLength(int t) const { return (t + 2 * pad_ - k_) / stride_ + 1; }
  // Floats of scratch Forward needs for `batch` items of length `t` (0 for 1x1 convs).
  int64_t ScratchSize(int batch, int t) const;

  // in [Cin, B*T] -> out [Cout, B*Tout]. accumulate: out += conv(in) instead of out = conv(in).
  // `out` must not overlap `in` or `scratch`. `parallel` (may be null) splits the GEMM's rows.
  void Forward(const float* in, int batch, int t, float* scratch, float* out,
               bool accumulate = false, const ParallelFor* parallel = nullptr) const;

  const WeightMatrix& weight() const { return weight_; }
  const TensorRef& bias() const { return bias_; }

 private:
  WeightMatrix weight_;
  TensorRef bias_;
  int cin_ = 0, cout_ = 0, k_ = 1, stride_ = 1, pad_ = 0;
};

// torch.nn.ConvTranspose1d(in, out, kernel_size, stride, padding), weight [in, out, K]. Computed
// as Z = W^T X then col2im: no zero-stuffed input. W^T [out*K, in] is made once at load, in the
// stored dtype (the full model's two are 5 MB in f32), so every GEMM reads weights row-major.
class ConvTranspose1d {
 public:
  static absl::StatusOr<ConvTranspose1d> Load(const WeightsFile& weights, const std::string& prefix,
                                              int in_channels, int out_channels, int kernel_size,
                                              int stride, int padding);

  int OutputLength(int t) const { return (t - 1) * stride_ - 2 * pad_ + k_; }
  int64_t ScratchSize(int batch, int t) const { return int64_t(cout_) * k_ * batch * t; }
  // in [Cin, B*T] -> out [Cout, B*OutputLength(T)].
  void Forward(const float* in, int batch, int t, float* scratch, float* out,
               const ParallelFor* parallel = nullptr) const;

 private:
  std::shared_ptr<const std::vector<std::byte>> weight_t_;  // Owns weight_'s memory.
  std::shared_ptr<const std::vector<float>> row_scale_;     // i8: owns weight_.row_scale.
  WeightMatrix weight_;                                     // W^T [out*K, in].
  TensorRef bias_;
  int cin_ = 0, cout_ = 0, k_ = 1, stride_ = 1, pad_ = 0;
};

// torch.nn.GroupNorm(groups, channels, eps=1e-5, affine=True): statistics per batch item and
// group over (channels in group) x T, biased variance.
class GroupNorm {
 public:
  static absl::StatusOr<GroupNorm> Load(const WeightsFile& weights, const std::string& prefix,
                                        int groups, int channels, float eps = 1e-5f);

  // In place on x [C, B*T]; with `mish`, Mish follows (the Conv1dBlock tail). Whole groups
  // are split over `parallel`; each is computed as on one thread.
  void Forward(float* x, int batch, int t, bool mish, const ParallelFor* parallel = nullptr) const;

 private:
  TensorRef weight_, bias_;
  int groups_ = 1, channels_ = 0;
  float eps_ = 1e-5f;
};

// torch.nn.Linear(in, out): y[B, out] = x[B, in] W^T + b, W [out, in].
class Linear {
 public:
  static absl::StatusOr<Linear> Load(const WeightsFile& weights, const std::string& prefix,
                                     int in_features, int out_features);

  int in_features() const { return in_; }
  int out_features() const { return out_; }
  void Forward(const float* x, int batch, float* y) const;

  const TensorRef& weight() const { return weight_; }
  const TensorRef& bias() const { return bias_; }

 private:
  TensorRef weight_, bias_;
  int in_ = 0, out_ = 0;
};

// Diffusion Policy's SinusoidalPosEmb(dim): half = dim / 2, f = ln(10000) / (half - 1),
// freq_j = exp(-j f), out = [sin(t freq), cos(t freq)], computed in float32 as PyTorch does.
class SinusoidalPosEmb {
 public:
  explicit SinusoidalPosEmb(int dim);
  int dim() const { return dim_; }
  void Forward(float t, float* out) const;  // out [dim]

 private:
  int dim_;
  std::vector<float> freq_;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_LAYERS_H_
