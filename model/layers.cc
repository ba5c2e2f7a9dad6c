#include "model/layers.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define DIFFCLONE_SMALL_N_GEMM 1
#endif

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

using ArrayMap = Eigen::Map<Eigen::ArrayXf>;
using ConstArrayMap = Eigen::Map<const Eigen::ArrayXf>;

// Beyond this the ratio n / (n + 2) is 1 in float, so capping the exponent changes nothing.
constexpr float kMishCap = 20.0f;

// Up to this many columns Gemm uses its own small-N kernel instead of Eigen's.
constexpr int64_t kSmallGemmColumns = 8;

absl::Status CheckPositive(const std::string& prefix, const char* what, int value) {
  if (value >= 1) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrCat(prefix, ": ", what, " must be >= 1, got ", value));
}

// The dimensions both convolution kinds take, each >= 1.
absl::Status CheckConvDims(const std::string& prefix, int in_channels, int out_channels,
                           int kernel_size, int stride) {
  for (auto [what, v] : {std::pair<const char*, int>{"in_channels", in_channels},
                         {"out_channels", out_channels},
                         {"kernel_size", kernel_size},
                         {"stride", stride}}) {
    DC_RETURN_IF_ERROR(CheckPositive(prefix, what, v));
  }
  return absl::OkStatus();
}

// col[(c*K + j), b*Tout + o] = in[c, b*T + o*stride + j - pad], zero outside [0, T).
void Im2Col(const float* in, int cin, int batch, int t, int k, int stride, int pad, int tout,
            float* col, const ParallelFor* parallel) {
  const int64_t nin = int64_t(batch) * t;
  const int64_t nout = int64_t(batch) * tout;
  ParallelRanges(parallel, cin, kMinValuesPerThread / std::max<int64_t>(k * nout, 1),
                 [&](int64_t c0, int64_t c1) {
                   for (int c = static_cast<int>(c0); c < c1; ++c) {
                     for (int j = 0; j < k; ++j) {
                       float* dst = col + (int64_t(c) * k + j) * nout;
                       const float* src = in + int64_t(c) * nin;
                       for (int b = 0; b < batch; ++b, dst += tout, src += t) {
                         if (stride == 1) {
                           const int shift = j - pad;  // dst[o] = src[o + shift]
                           const int lo = std::clamp(-shift, 0, tout);
                           const int hi = std::clamp(t - shift, lo, tout);
                           std::fill(dst, dst + lo, 0.0f);
                           std::copy(src + lo + shift, src + hi + shift, dst + lo);
                           std::fill(dst + hi, dst + tout, 0.0f);
                         } else {
                           for (int o = 0; o < tout; ++o) {
                             const int s = o * stride + j - pad;
                             dst[o] = (s >= 0 && s < t) ? src[s] : 0.0f;
                           }
                         }
                       }
                     }
                   }
                 });
}

#ifdef DIFFCLONE_SMALL_N_GEMM
// out += A * B for few columns (batch 1 at the deep levels: N = B*T is 4..8), where Eigen's
// GEBP kernel, built for wide panels, streams the weights at a fraction of memory bandwidth.
// Dot-product form on B^T: an MR x NR tile of 8-lane accumulators over K, one pass over A.
inline float HorizontalSum(__m256 v) {
  __m128 lo = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  lo = _mm_add_ps(lo, _mm_movehl_ps(lo, lo));
  lo = _mm_add_ss(lo, _mm_movehdup_ps(lo));
  return _mm_cvtss_f32(lo);
}

template <int MR, int NR>
void DotTile(const float* a, int64_t k, const float* bt, float* out, int64_t ldo) {
  __m256 acc[MR][NR];
  for (int r = 0; r < MR; ++r)
    for (int c = 0; c < NR; ++c) acc[r][c] = _mm256_setzero_ps();
  int64_t i = 0;
  for (; i + 8 <= k; i += 8) {
    __m256 av[MR];
    for (int r = 0; r < MR; ++r) av[r] = _mm256_loadu_ps(a + r * k + i);
    for (int c = 0; c < NR; ++c) {
      const __m256 b = _mm256_loadu_ps(bt + c * k + i);
      for (int r = 0; r < MR; ++r) acc[r][c] = _mm256_fmadd_ps(av[r], b, acc[r][c]);
    }
  }
  for (int r = 0; r < MR; ++r) {
    for (int c = 0; c < NR; ++c) {
      float sum = HorizontalSum(acc[r][c]);
      for (int64_t j = i; j < k; ++j) sum += a[r * k + j] * bt[c * k + j];
      out[r * ldo + c] += sum;
    }
  }
}

template <int MR>
void DotRows(const float* a, int64_t k, const float* bt, int64_t n, float* out) {
  int64_t c = 0;
  for (; c + 4 <= n; c += 4) DotTile<MR, 4>(a, k, bt + c * k, out + c, n);
  for (; c + 2 <= n; c += 2) DotTile<MR, 2>(a, k, bt + c * k, out + c, n);
  for (; c < n; ++c) DotTile<MR, 1>(a, k, bt + c * k, out + c, n);
}

void SmallNGemmAccumulate(const float* a, int64_t m, int64_t k, const float* b, int64_t n,
                          float* out) {
  thread_local std::vector<float> bt;
  bt.resize(size_t(k) * n);
  for (int64_t i = 0; i < k; ++i) {
    for (int64_t j = 0; j < n; ++j) bt[j * k + i] = b[i * n + j];
  }
  int64_t r = 0;
  for (; r + 3 <= m; r += 3) DotRows<3>(a + r * k, k, bt.data(), n, out + r * n);
  for (; r < m; ++r) DotRows<1>(a + r * k, k, bt.data(), n, out + r * n);
}
#endif

}  // namespace

float Mish(float x) {
  const float e = std::exp(std::min(x, kMishCap));
  const float n = e * (e + 2.0f);
  return x * (n / (n + 2.0f));  // Ratio first: x * n could overflow.
}

void MishInPlace(float* x, int64_t n) {
  constexpr int64_t kChunk = 256;
  Eigen::Array<float, kChunk, 1> tmp;
  for (int64_t i = 0; i < n; i += kChunk) {
    const int64_t len = std::min(kChunk, n - i);
    ArrayMap a(x + i, len);
    auto e = tmp.head(len);
    e = a.min(kMishCap).exp();
    e = e * (e + 2.0f);
    a = a * (e / (e + 2.0f));
  }
}

void Gemm(const float* a, bool trans_a, int64_t m, int64_t k, const float* b, int64_t n, float* out,
          bool accumulate) {
  if (m == 0 || n == 0) return;
  MatrixMapRM c(out, m, n);
  if (k == 0) {
    if (!accumulate) c.setZero();
    return;
  }
#ifdef DIFFCLONE_SMALL_N_GEMM
  if (!trans_a && n <= kSmallGemmColumns && k >= 8) {
    if (!accumulate) c.setZero();
    SmallNGemmAccumulate(a, m, k, b, n, out);
    return;
  }
#endif
  const ConstMatrixMapRM bm(b, k, n);
  if (trans_a) {
    const ConstMatrixMapRM am(a, k, m);
    if (accumulate) {
      c.noalias() += am.transpose() * bm;
    } else {
      c.noalias() = am.transpose() * bm;
    }
  } else {
    const ConstMatrixMapRM am(a, m, k);
    if (accumulate) {
      c.noalias() += am * bm;
    } else {
      c.noalias() = am * bm;
    }
  }
}

void FillRows(const float* bias, int64_t m, int64_t n, float* out, const ParallelFor* parallel) {
  ParallelRanges(parallel, m, kMinValuesPerThread / std::max<int64_t>(n, 1),
                 [&](int64_t r0, int64_t r1) {
                   for (int64_t r = r0; r < r1; ++r) {
                     std::fill(out + r * n, out + (r + 1) * n, bias ? bias[r] : 0.f);
                   }
                 });
}

void AddRows(const float* bias, int64_t m, int64_t n, float* out, const ParallelFor* parallel) {
  ParallelRanges(parallel, m, kMinValuesPerThread / std::max<int64_t>(n, 1),
                 [&](int64_t r0, int64_t r1) {
                   for (int64_t r = r0; r < r1; ++r) ArrayMap(out + r * n, n) += bias[r];
                 });
}

// ---------------------------------------------------------------------------------------------
// Conv1d

absl::StatusOr<Conv1d> Conv1d::Load(const WeightsFile& weights, const std::string& prefix,
                                    int in_channels, int out_channels, int kernel_size, int stride,
                                    int padding) {
  DC_RETURN_IF_ERROR(CheckConvDims(prefix, in_channels, out_channels, kernel_size, stride));
  Conv1d conv;
  conv.cin_ = in_channels;
  conv.cout_ = out_channels;
  conv.k_ = kernel_size;
  conv.stride_ = stride;
  conv.pad_ = padding < 0 ? kernel_size / 2 : padding;
  DC_ASSIGN_OR_RETURN(conv.weight_, LoadWeightMatrix(weights, prefix + ".weight",
                                                     {out_channels, in_channels, kernel_size}));
  DC_ASSIGN_OR_RETURN(TensorRef b, weights.Get(prefix + ".bias", {out_channels}));
  conv.bias_ = std::move(b);
  return conv;
}

int64_t Conv1d::ScratchSize(int batch, int t) const {
  if (k_ == 1 && stride_ == 1 && pad_ == 0) return 0;
  return int64_t(cin_) * k_ * batch * OutputLength(t);
}

void Conv1d::Forward(const float* in, int batch, int t, float* scratch, float* out, bool accumulate,
                     const ParallelFor* parallel) const {
  const int tout = OutputLength(t);
  const int64_t n = int64_t(batch) * tout;
  // ConvColumns reads x with the output's row stride: only where the output is as long. The
  // panel kernels add the bias as they write out.
  if (stride_ == 1 && tout == t &&
      GemmConvColumns(weight_, ConvColumns{in, cin_, n, t, k_, pad_},
                      GemmOut{out, bias_.data, accumulate}, parallel)) {
    return;
  }
  if (accumulate) {
    AddRows(bias_.data, cout_, n, out, parallel);
  } else {
    FillRows(bias_.data, cout_, n, out, parallel);
  }
  const TransposedB::Layout layout = TransposedB::For(weight_, n);
  if (layout != TransposedB::Layout::kNone) {
    // The dot kernels' B^T straight from the input: row b*Tout + o is output o's receptive
    // field, [c * K + j] = in[c, b*T + o*stride + j - pad] (zero outside [0, T)).
    thread_local TransposedB bt;
    const int64_t kdim = int64_t(cin_) * k_, nin = int64_t(batch) * t;
    bt.Reset(layout, kdim, n);
    TransposedB* rows = &bt;  // Tasks run on other threads: capture the object, not the name.
    // Rows [j0, j1) of B^T. Rows are independent (SetRow writes row j alone), so they are
    // split over the threads when there are enough: built on one thread, they left the other
    // waiting for a tenth of a batched full-size step.
    auto build = [&, rows](int64_t j0, int64_t j1) {
      thread_local std::vector<float> field;
      field.resize(size_t(kdim));
      for (int64_t j = j0; j < j1; ++j) {
        const int b = static_cast<int>(j / tout), o = static_cast<int>(j % tout);
        float* row = layout == TransposedB::Layout::kF32 ? rows->MutableF32Row(j) : field.data();
        const int s0 = o * stride_ - pad_;
        const int lo = std::clamp(-s0, 0, k_), hi = std::clamp(t - s0, lo, k_);
        const float* src = in + int64_t(b) * t + s0;
        for (int c = 0; c < cin_; ++c, row += k_, src += nin) {
          for (int i = 0; i < lo; ++i) row[i] = 0.0f;
          for (int i = lo; i < hi; ++i) row[i] = src[i];
          for (int i = hi; i < k_; ++i) row[i] = 0.0f;
        }
        if (layout != TransposedB::Layout::kF32) rows->SetRow(j, field.data());
      }
    };
    constexpr int64_t kMinParallelValues = 1 << 16;
    ParallelRanges(parallel, n, std::max<int64_t>(1, kMinParallelValues / kdim), build);
    GemmAccumulateTransposed(weight_, bt, out, parallel);
    return;
  }
  const float* cols = in;
  if (!(k_ == 1 && stride_ == 1 && pad_ == 0)) {
    Im2Col(in, cin_, batch, t, k_, stride_, pad_, tout, scratch, parallel);
    cols = scratch;
  }
  GemmAccumulate(weight_, cols, n, out, parallel);
}

// ---------------------------------------------------------------------------------------------
// ConvTranspose1d

absl::StatusOr<ConvTranspose1d> ConvTranspose1d::Load(const WeightsFile& weights,
                                                      const std::string& prefix, int in_channels,
                                                      int out_channels, int kernel_size, int stride,
                                                      int padding) {
  DC_RETURN_IF_ERROR(CheckConvDims(prefix, in_channels, out_channels, kernel_size, stride));
  if (padding < 0) {
    return absl::InvalidArgumentError(absl::StrCat(prefix, ": padding must be >= 0"));
  }
  ConvTranspose1d conv;
  conv.cin_ = in_channels;
  conv.cout_ = out_channels;
  conv.k_ = kernel_size;
  conv.stride_ = stride;
  conv.pad_ = padding;
  DC_ASSIGN_OR_RETURN(const TensorInfo* w,
                      weights.GetRaw(prefix + ".weight", {in_channels, out_channels, kernel_size}));
  DC_ASSIGN_OR_RETURN(TensorRef b, weights.Get(prefix + ".bias", {out_channels}));
  // W^T[(co*K + j), ci] = W[ci, co, j]: rows of W^T are the columns of W read as [in, out*K].
  const int64_t rows = int64_t(out_channels) * kernel_size;
  const int elem = DTypeSize(w->dtype);
  const std::byte* src = weights.RawData(*w);
  auto wt = std::make_shared<std::vector<std::byte>>(size_t(rows) * in_channels * elem);
  for (int64_t r = 0; r < rows; ++r) {
    for (int ci = 0; ci < in_channels; ++ci) {
      std::memcpy(wt->data() + (r * in_channels + ci) * elem, src + (ci * rows + r) * elem, elem);
    }
  }
  conv.weight_ = WeightMatrix{wt->data(), w->dtype, rows, in_channels, in_channels};
  conv.weight_t_ = std::move(wt);
  if (w->dtype == DType::kI8) {
    // Scaled per output channel (axis 1 of [in, out, K]): row co*K + j of W^T has scale[co].
    if (w->scale_axis != 1) {
      return absl::InvalidArgumentError(absl::StrCat(
          weights.path(), ": tensor '", prefix, ".weight' is i8 scaled along axis ", w->scale_axis,
          "; a transposed convolution needs one scale per output channel (axis 1)"));
    }
    const float* scales = weights.Scales(*w);
    auto row_scale = std::make_shared<std::vector<float>>(size_t(rows));
    for (int64_t r = 0; r < rows; ++r) (*row_scale)[r] = scales[r / kernel_size];
    conv.weight_.row_scale = row_scale->data();
    conv.row_scale_ = std::move(row_scale);
    conv.weight_.SumRows();
  }
  conv.bias_ = std::move(b);
  return conv;
}

void ConvTranspose1d::Forward(const float* in, int batch, int t, float* scratch, float* out,
                              const ParallelFor* parallel) const {
  const int tout = OutputLength(t);
  const int64_t nin = int64_t(batch) * t;
  const int64_t nout = int64_t(batch) * tout;
  // Z[(co*K + j), b*T + i] = sum_ci W[ci, co, j] x[ci, b*T + i].
  FillRows(nullptr, int64_t(cout_) * k_, nin, scratch, parallel);
  GemmAccumulate(weight_, in, nin, scratch, parallel);
  FillRows(bias_.data, cout_, nout, out, parallel);
  // col2im: input step i with tap j lands on output step i*stride - pad + j.
  ParallelRanges(parallel, cout_, kMinValuesPerThread / std::max<int64_t>(int64_t(k_) * nin, 1),
                 [&](int64_t co0, int64_t co1) {
                   for (int co = static_cast<int>(co0); co < co1; ++co) {
                     float* orow = out + int64_t(co) * nout;
                     for (int j = 0; j < k_; ++j) {
                       const float* zrow = scratch + (int64_t(co) * k_ + j) * nin;
                       // Valid i: 0 <= i*stride - pad + j < tout.
                       const int lo_num = pad_ - j;
                       const int hi_num = tout - 1 + pad_ - j;
                       if (hi_num < 0) continue;
                       const int i_lo = lo_num <= 0 ? 0 : (lo_num + stride_ - 1) / stride_;
                       const int i_hi = std::min(t, hi_num / stride_ + 1);  // Exclusive.
                       for (int b = 0; b < batch; ++b) {
                         float* ob = orow + int64_t(b) * tout;
                         const float* zb = zrow + int64_t(b) * t;
                         for (int i = i_lo; i < i_hi; ++i) ob[i * stride_ + j - pad_] += zb[i];
                       }
                     }
                   }
                 });
}

// ---------------------------------------------------------------------------------------------
// GroupNorm

absl::StatusOr<GroupNorm> GroupNorm::Load(const WeightsFile& weights, const std::string& prefix,
                                          int groups, int channels, float eps) {
  DC_RETURN_IF_ERROR(CheckPositive(prefix, "groups", groups));
  DC_RETURN_IF_ERROR(CheckPositive(prefix, "channels", channels));
  if (channels % groups != 0) {
    return absl::InvalidArgumentError(absl::StrCat(prefix, ": channels (", channels,
                                                   ") must be divisible by groups (", groups, ")"));
  }
  GroupNorm gn;
  gn.groups_ = groups;
  gn.channels_ = channels;
  gn.eps_ = eps;
  DC_ASSIGN_OR_RETURN(TensorRef w, weights.Get(prefix + ".weight", {channels}));
  DC_ASSIGN_OR_RETURN(TensorRef b, weights.Get(prefix + ".bias", {channels}));
  gn.weight_ = std::move(w);
  gn.bias_ = std::move(b);
  return gn;
}

void GroupNorm::Forward(float* x, int batch, int t, bool mish, const ParallelFor* parallel) const {
  const int cpg = channels_ / groups_;
  const int64_t ncols = int64_t(batch) * t;
  const double count = double(cpg) * t;
  const float* gamma = weight_.data;
  const float* beta = bias_.data;
  // A group's statistics for every batch item at once, along its rows of B*T columns: per
  // (item, group) over rows of t values, the deep levels' t = 2..4 made each row a call of its
  // own, a seventh of a batched int8 step. Column sums are float over the group's rows; each
  // item's sum of its t columns is double, as its mean and variance (two passes, as before).
  auto group_range = [&](int64_t g0, int64_t g1) {
    thread_local std::vector<float> buffer;
    buffer.resize(size_t(3 * ncols));
    ArrayMap sums(buffer.data(), ncols), mean(buffer.data() + ncols, ncols),
        rstd(buffer.data() + 2 * ncols, ncols);
    auto per_item = [&](auto&& finish, ArrayMap& out) {
      for (int b = 0; b < batch; ++b) {
        double total = 0;
        for (int i = 0; i < t; ++i) total += sums[int64_t(b) * t + i];
        out.segment(int64_t(b) * t, t).setConstant(finish(total / count));
      }
    };
    for (int64_t g = g0; g < g1; ++g) {
      float* rows = x + g * cpg * ncols;
      sums.setZero();
      for (int c = 0; c < cpg; ++c) sums += ConstArrayMap(rows + c * ncols, ncols);
      per_item([](double m) { return static_cast<float>(m); }, mean);
      sums.setZero();
      for (int c = 0; c < cpg; ++c) {
        sums += (ConstArrayMap(rows + c * ncols, ncols) - mean).square();
      }
      per_item([&](double var) { return static_cast<float>(1.0 / std::sqrt(var + eps_)); }, rstd);
      for (int c = 0; c < cpg; ++c) {
        const int64_t ch = g * cpg + c;
        ArrayMap row(rows + c * ncols, ncols);
        row = (row - mean) * (rstd * gamma[ch]) + beta[ch];
      }
    }
  };
  ParallelRanges(parallel, groups_, kMinValuesPerThread / std::max<int64_t>(cpg * ncols, 1),
                 group_range);
  if (mish) {
    ParallelRanges(parallel, channels_, kMinValuesPerThread / std::max<int64_t>(ncols, 1),
                   [&](int64_t c0, int64_t c1) { MishInPlace(x + c0 * ncols, (c1 - c0) * ncols); });
  }
}

// ---------------------------------------------------------------------------------------------
// Linear

absl::StatusOr<Linear> Linear::Load(const WeightsFile& weights, const std::string& prefix,
                                    int in_features, int out_features) {
  DC_RETURN_IF_ERROR(CheckPositive(prefix, "in_features", in_features));
  DC_RETURN_IF_ERROR(CheckPositive(prefix, "out_features", out_features));
  Linear lin;
  lin.in_ = in_features;
  lin.out_ = out_features;
  DC_ASSIGN_OR_RETURN(TensorRef w, weights.Get(prefix + ".weight", {out_features, in_features}));
  DC_ASSIGN_OR_RETURN(TensorRef b, weights.Get(prefix + ".bias", {out_features}));
  lin.weight_ = std::move(w);
  lin.bias_ = std::move(b);
  return lin;
}

void Linear::Forward(const float* x, int batch, float* y) const {
  for (int r = 0; r < batch; ++r) std::memcpy(y + int64_t(r) * out_, bias_.data, out_ * 4);
  MatrixMapRM ym(y, batch, out_);
  ym.noalias() += ConstMatrixMapRM(x, batch, in_) * weight_.matrix(out_, in_).transpose();
}

// ---------------------------------------------------------------------------------------------
// SinusoidalPosEmb

SinusoidalPosEmb::SinusoidalPosEmb(int dim) : dim_(dim) {
  const int half = dim / 2;
  // PyTorch: exp(arange(half) * -f) with the product and exp in float32.
  const float neg_f = static_cast<float>(-std::log(10000.0) / (half - 1));
  freq_.resize(half);
  for (int j = 0; j < half; ++j) freq_[j] = std::exp(static_cast<float>(j) * neg_f);
}

void SinusoidalPosEmb::Forward(float t, float* out) const {
  const int half = static_cast<int>(freq_.size());
  for (int j = 0; j < half; ++j) {
    const float arg = t * freq_[j];
    out[j] = static_cast<float>(std::sin(double(arg)));
    out[half + j] = static_cast<float>(std::cos(double(arg)));
  }
}

}  // namespace diffclone
