#include "model/gemm.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <vector>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"
#include "model/gemm_avx512.h"
#include "model/layers.h"

namespace diffclone {
namespace {

// Up to this many columns the dot-product kernel wins: each weight row is used for so few
// columns that the product is a weight stream, and the broadcast kernel would spend its
// registers on partial vectors.
constexpr int64_t kDotMaxColumns = 16;

// Below this many multiply-adds a product runs on the calling thread: waking a worker costs a
// few microseconds.
constexpr int64_t kMinParallelMacs = 1 << 17;
// Tasks per thread: the pool hands them out dynamically, which evens out a busy sibling.
constexpr int kTasksPerThread = 4;
// The fewest row pairs a thread packs into a bf16 panel (a few thousand values at N = 16).
constexpr int64_t kMinPanelPairsPerThread = 64;
// Floats' bytes the portable path widens at a time (a block of rows, at least one).
constexpr int64_t kWidenBytes = 1 << 20;

int ElemTypeOf(DType d) {
  switch (d) {
    case DType::kF16:
      return gemm_avx512::kF16;
    case DType::kBF16:
      return gemm_avx512::kBF16;
    case DType::kI8:
      return gemm_avx512::kI8;
    case DType::kF32:
      break;
  }
  return gemm_avx512::kF32;
}

bool DetectAvx512() {
  const char* env = std::getenv("DIFFCLONE_GEMM");
  if (env != nullptr && std::strcmp(env, "portable") == 0) return false;
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
         __builtin_cpu_supports("avx512vl");
}

// bf16 weights multiply bf16-rounded activations (VDPBF16PS, twice the fp32 FMA
// rate) unless DIFFCLONE_BF16_DOT=0: bf16 files are a speed mode, whose weights already carry
// bf16's 2^-9 rounding; fp32 and f16 weights never take this path.
bool DetectBf16Dot() {
  if (!GemmUsesAvx512()) return false;
  const char* env = std::getenv("DIFFCLONE_BF16_DOT");
  if (env != nullptr && std::strcmp(env, "0") == 0) return false;
  return CpuHasAvx512Bf16();
}

bool DetectInt8Dot() {
  if (!GemmUsesAvx512()) return false;
  const char* env = std::getenv("DIFFCLONE_INT8_DOT");
  if (env != nullptr && std::strcmp(env, "0") == 0) return false;
  return CpuHasAvx512Vnni();
}

// Round to nearest even, as VDPBF16PS's own conversions do (activations are finite).
uint16_t FloatToBf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, sizeof(u));
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<uint16_t>(u >> 16);
}

// Row i of a widened into dst[0, cols).
void WidenRow(const WeightMatrix& a, int64_t i, float* dst) {
  const int64_t off = i * a.ld;
  if (a.dtype == DType::kF32) {
    std::memcpy(dst, static_cast<const float*>(a.data) + off, a.cols * sizeof(float));
    return;
  }
  if (a.dtype == DType::kI8) {
    const int8_t* src = static_cast<const int8_t*>(a.data) + off;
    for (int64_t c = 0; c < a.cols; ++c) dst[c] = float(src[c]) * a.row_scale[i];
    return;
  }
  const uint16_t* src = static_cast<const uint16_t*>(a.data) + off;
  if (a.dtype == DType::kF16) {
    for (int64_t c = 0; c < a.cols; ++c) dst[c] = HalfToFloat(src[c]);
  } else {
    for (int64_t c = 0; c < a.cols; ++c) dst[c] = BFloat16ToFloat(src[c]);
  }
}

// Rows [m0, m1) on the portable path: f32 with packed rows goes to Gemm in place (the exact
// pre-existing maths); anything else is widened a block of rows at a time.
void PortableRows(const WeightMatrix& a, int64_t m0, int64_t m1, const float* b, int64_t n,
                  float* out) {
  const int64_t k = a.cols;
  if (a.dtype == DType::kF32 && a.ld == k) {
    Gemm(static_cast<const float*>(a.data) + m0 * k, /*trans_a=*/false, m1 - m0, k, b, n,
         out + m0 * n, /*accumulate=*/true);
    return;
  }
  thread_local std::vector<float> widened;
  const int64_t block = std::max<int64_t>(1, kWidenBytes / int64_t(sizeof(float)) / k);
  for (int64_t r0 = m0; r0 < m1; r0 += block) {
    const int64_t rows = std::min(block, m1 - r0);
    widened.resize(size_t(rows * k));
    for (int64_t r = 0; r < rows; ++r) WidenRow(a, r0 + r, widened.data() + r * k);
    Gemm(widened.data(), /*trans_a=*/false, rows, k, b, n, out + r0 * n, /*accumulate=*/true);
  }
}

}  // namespace

WeightMatrix WeightMatrix::Cols(int64_t first, int64_t count) const {
  WeightMatrix sub = *this;
  sub.data = static_cast<const std::byte*>(data) + first * DTypeSize(dtype);
  sub.cols = count;
  sub.row_sums.reset();
  return sub;
}

void WeightMatrix::SumRows() {
  if (dtype != DType::kI8) return;
  auto sums = std::make_shared<std::vector<int32_t>>(size_t(rows));
  for (int64_t r = 0; r < rows; ++r) {
    const int8_t* row = static_cast<const int8_t*>(data) + r * ld;
    int32_t total = 0;
    for (int64_t c = 0; c < cols; ++c) total += row[c];
    (*sums)[r] = total;
  }
  row_sums = std::move(sums);
}

float WeightMatrix::At(int64_t r, int64_t c) const {
  const int64_t i = r * ld + c;
  switch (dtype) {
    case DType::kF16:
      return HalfToFloat(static_cast<const uint16_t*>(data)[i]);
    case DType::kBF16:
      return BFloat16ToFloat(static_cast<const uint16_t*>(data)[i]);
    case DType::kI8:
      return float(static_cast<const int8_t*>(data)[i]) * row_scale[r];
    case DType::kF32:
      break;
  }
  return static_cast<const float*>(data)[i];
}

absl::StatusOr<WeightMatrix> LoadWeightMatrix(const WeightsFile& weights, const std::string& name,
                                              const Shape& shape) {
  DC_ASSIGN_OR_RETURN(const TensorInfo* info, weights.GetRaw(name, shape));
  if (info->dtype == DType::kI8 && info->scale_axis != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(weights.path(), ": tensor '", name, "' is i8 scaled along axis ",
                     info->scale_axis, "; its layer needs one scale per output channel (axis 0)"));
  }
  int64_t cols = 1;
  for (size_t d = 1; d < shape.size(); ++d) cols *= shape[d];
  WeightMatrix matrix{weights.RawData(*info), info->dtype, shape[0], cols, cols,
                      weights.Scales(*info)};
  matrix.SumRows();
  return matrix;
}

bool CpuHasAvx512Bf16() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512bf16");
}

bool CpuHasAvx512Vnni() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512vnni");
}

bool GemmQuantizesInt8Activations() {
  static const bool int8_dot = DetectInt8Dot();
  return int8_dot;
}

namespace {

// QuantizeActivationRow's code for values over [lo, hi] (lo <= 0 <= hi): the scale, its
// inverse (what values are multiplied by) and the zero point.
void ActivationCode(float lo, float hi, float* scale, float* inverse, float* zero) {
  *scale = hi > lo ? (hi - lo) / 255.0f : 1.0f;
  *inverse = 1.0f / *scale;
  *zero = std::clamp(std::nearbyint(-lo * *inverse), 0.0f, 255.0f);
}

}  // namespace

void QuantizeActivationRow(const float* values, int64_t k, uint8_t* u8, float* scale,
                           int32_t* zero) {
  float lo = 0, hi = 0;
  for (int64_t i = 0; i < k; ++i) {
    lo = std::min(lo, values[i]);
    hi = std::max(hi, values[i]);
  }
  float inverse, z;
  ActivationCode(lo, hi, scale, &inverse, &z);
  *zero = static_cast<int32_t>(z);
  for (int64_t i = 0; i < k; ++i) {
    const float q = std::clamp(std::nearbyint(values[i] * inverse) + z, 0.0f, 255.0f);
    u8[i] = static_cast<uint8_t>(q);
  }
}

bool GemmUsesAvx512() {
  static const bool avx512 = DetectAvx512();
  return avx512;
}

bool GemmRoundsBf16Activations() {
  static const bool bf16_dot = DetectBf16Dot();
  return bf16_dot;
}

TransposedB::Layout TransposedB::For(const WeightMatrix& a, int64_t n, GemmKernel kernel) {
  const bool avx512 = kernel == GemmKernel::kAuto && GemmUsesAvx512();
  if (!avx512) return Layout::kNone;
  if (a.dtype == DType::kBF16 && n <= kGemmBf16DotMaxColumns && GemmRoundsBf16Activations()) {
    return Layout::kBf16;
  }
  if (a.dtype == DType::kI8 && n <= kGemmInt8DotMaxColumns && a.cols <= kGemmInt8DotMaxK &&
      GemmQuantizesInt8Activations()) {
    return Layout::kI8;
  }
  return n <= kDotMaxColumns ? Layout::kF32 : Layout::kNone;
}

// Row strides are padded to an odd number of cache lines: a stride that is a multiple of 4 KB
// (K = 1024, 2048, 5120 floats...) would put every row in the same L1 sets.
void TransposedB::Reset(Layout layout, int64_t k, int64_t n) {
  layout_ = layout;
  k_ = k;
  n_ = n;
  if (layout == Layout::kBf16) {
    stride_ = ((k + 31) / 32 | 1) * 32;
    bf16_.resize(size_t(n * stride_));
  } else if (layout == Layout::kI8) {
    stride_ = ((k + 63) / 64 | 1) * 64;
    u8_.resize(size_t(n * stride_));
    row_scale_.resize(size_t(n));
    row_zero_.resize(size_t(n));
  } else {
    stride_ = ((k + 15) / 16 | 1) * 16;
    f32_.resize(size_t(n * stride_));
  }
}

void TransposedB::SetRow(int64_t j, const float* values) {
  if (layout_ == Layout::kBf16) {
    uint16_t* row = bf16_.data() + j * stride_;
    for (int64_t i = 0; i < k_; ++i) row[i] = FloatToBf16(values[i]);
  } else if (layout_ == Layout::kI8) {  // (Only made where the AVX-512 kernels run.)
    gemm_avx512::QuantizeRowU8(values, k_, u8_.data() + j * stride_, row_scale_.data() + j,
                               row_zero_.data() + j);
  } else {
    std::memcpy(f32_.data() + j * stride_, values, size_t(k_) * sizeof(float));
  }
}

namespace {

// Task boundaries on multiples of 30 rows keep every kernel's row blocks (3, 5, 6) whole; the
// panel and broadcast kernels' blocks are 6 rows.
constexpr int64_t kDotRowGrain = 30;
constexpr int64_t kPanelRowGrain = 6;

// Splits the rows of out over `parallel`, in tasks of whole grains whose sizes are within one
// grain of each other (but the last, cut at m), and runs rows(m0, m1) on each. (Tasks of a fixed
// ceil-rounded size left 1024 rows in 6 x 150 + 124, one thread running 4 of the 7 tasks: a sixth
// longer than an even split, on the layers holding most of the U-Net's arithmetic.)
template <typename Rows>
void SplitRows(int64_t m, int64_t k, int64_t n, const ParallelFor* parallel, const Rows& rows,
               int64_t grain = kDotRowGrain) {
  const int threads = ParallelThreads(parallel);
  if (threads <= 1 || m * k * n < kMinParallelMacs) {
    rows(0, m);
    return;
  }
  const int64_t grains = (m + grain - 1) / grain;
  const int64_t tasks = std::min<int64_t>(grains, int64_t(threads) * kTasksPerThread);
  (*parallel)(static_cast<int>(tasks), [&](int t) {
    rows(std::min(m, t * grains / tasks * grain), std::min(m, (t + 1) * grains / tasks * grain));
  });
}

}  // namespace

void GemmAccumulateTransposed(const WeightMatrix& a, const TransposedB& bt, float* out,
                              const ParallelFor* parallel) {
  const int64_t m = a.rows, k = a.cols, n = bt.n();
  if (m == 0 || n == 0 || k == 0) return;
  if (bt.layout() == TransposedB::Layout::kI8) {
    const uint8_t* b8 = bt.u8();
    const float* b_scale = bt.row_scales();
    const int32_t* b_zero = bt.row_zeros();
    SplitRows(m, k, n, parallel, [&](int64_t m0, int64_t m1) {
      gemm_avx512::DotRowsI8(static_cast<const int8_t*>(a.data), a.ld, a.row_scale, k, m0, m1, b8,
                             bt.stride(), b_scale, b_zero, n, out);
    });
  } else if (bt.layout() == TransposedB::Layout::kBf16) {
    const uint16_t* b16 = bt.bf16();  // Tasks run on other threads: capture data, not names.
    SplitRows(m, k, n, parallel, [&](int64_t m0, int64_t m1) {
      gemm_avx512::DotRowsBf16(static_cast<const uint16_t*>(a.data), a.ld, k, m0, m1, b16,
                               bt.stride(), n, out);
    });
  } else {
    const float* b32 = bt.f32();
    SplitRows(m, k, n, parallel, [&](int64_t m0, int64_t m1) {
      gemm_avx512::DotRows(a.data, ElemTypeOf(a.dtype), a.ld, a.row_scale, k, m0, m1, b32,
                           bt.stride(), n, out);
    });
  }
}

namespace {

// bf16 weights meet a bf16 panel wherever VDPBF16PS runs: the dot kernel's rounding of the
// activations, at every width, so a row's numerics do not depend on how wide its batch is.
bool UsesBf16Panel(const WeightMatrix& a) {
  return a.dtype == DType::kBF16 && GemmRoundsBf16Activations();
}

// Room for `count` values in `storage` from a 64-byte boundary (the panels' aligned loads);
// returns that boundary.
template <typename T>
T* Aligned64(std::vector<T>& storage, int64_t count) {
  storage.resize(size_t(count) + 64 / sizeof(T));
  T* p = storage.data();
  while (reinterpret_cast<uintptr_t>(p) % 64 != 0) ++p;
  return p;
}

// The calling thread's panel storage for k x n, 64-byte aligned (kept across calls).
uint16_t* Bf16Panel(int64_t k, int64_t n) {
  thread_local std::vector<uint16_t> storage;
  return Aligned64(storage, gemm_avx512::PackedPanelBf16Elements(k, n));
}

void MultiplyBf16Panel(const WeightMatrix& a, const uint16_t* pb, int64_t n, const GemmOut& out,
                       const ParallelFor* parallel) {
  const int64_t m = a.rows, k = a.cols;
  SplitRows(
      m, k, n, parallel,
      [&](int64_t m0, int64_t m1) {
        gemm_avx512::BroadcastRowsBf16(static_cast<const uint16_t*>(a.data), a.ld, k, m0, m1, pb, n,
                                       out.data, out.bias, out.accumulate);
      },
      kPanelRowGrain);
}

// int8 weights meet an int8 panel wherever VPDPBUSD runs and the int32 sums stay exact.
bool UsesI8Panel(const WeightMatrix& a) {
  return a.dtype == DType::kI8 && a.cols <= kGemmInt8DotMaxK && GemmQuantizesInt8Activations();
}

// The int8 panel's storage and its columns' codes (the calling thread's, kept across calls).
struct I8Panel {
  uint8_t* bytes;
  float *lo, *hi, *scale, *inverse;
  int32_t* zero;
};

I8Panel MakeI8Panel(int64_t k, int64_t n) {
  const int64_t npad = (n + 63) / 64 * 64;
  thread_local std::vector<uint8_t> bytes;
  thread_local std::vector<float> floats;
  thread_local std::vector<int32_t> zeros;
  float* f = Aligned64(floats, 4 * npad);
  return I8Panel{Aligned64(bytes, gemm_avx512::PackedPanelI8Bytes(k, n)),
                 f,
                 f + npad,
                 f + 2 * npad,
                 f + 3 * npad,
                 Aligned64(zeros, npad)};
}

// Each column's code from its range (lo/hi over [0, n)); past n: scale 1, zero 0.
void CodeColumns(const I8Panel& panel, int64_t n) {
  const int64_t npad = (n + 63) / 64 * 64;
  for (int64_t j = 0; j < npad; ++j) {
    float z = 0;
    if (j < n) {
      ActivationCode(panel.lo[j], panel.hi[j], &panel.scale[j], &panel.inverse[j], &z);
    } else {
      panel.scale[j] = panel.inverse[j] = 1.0f;
    }
    panel.zero[j] = static_cast<int32_t>(z);
  }
}

void MultiplyI8Panel(const WeightMatrix& a, const I8Panel& panel, int64_t n, const GemmOut& out,
                     const ParallelFor* parallel) {
  const int64_t m = a.rows, k = a.cols;
  const int32_t* row_sums = a.row_sums != nullptr ? a.row_sums->data() : nullptr;
  SplitRows(
      m, k, n, parallel,
      [&](int64_t m0, int64_t m1) {
        gemm_avx512::BroadcastRowsI8(static_cast<const int8_t*>(a.data), a.ld, a.row_scale,
                                     row_sums, k, m0, m1, panel.bytes, panel.scale, panel.zero, n,
                                     out.data, out.bias, out.accumulate);
      },
      kPanelRowGrain);
}

// The fewest 16-column groups a thread takes the ranges of.
constexpr int64_t kMinRangeGroupsPerThread = 2;

// lo/hi of b[rows, n]'s columns, split over the threads by 16-column groups.
void RangesOfColumns(const float* b, int64_t rows, int64_t n, float* lo, float* hi,
                     const ParallelFor* parallel) {
  ParallelRanges(parallel, (n + 15) / 16, kMinRangeGroupsPerThread, [&](int64_t g0, int64_t g1) {
    gemm_avx512::ColumnRanges(b, rows, n, 16 * g0, std::min(n, 16 * g1), lo, hi);
  });
}

}  // namespace

bool GemmConvColumns(const WeightMatrix& a, const ConvColumns& columns, const GemmOut& out,
                     const ParallelFor* parallel) {
  const int64_t n = columns.n, k = columns.channels * columns.kernel;
  if (!GemmUsesAvx512()) return false;
  const bool bf16 = UsesBf16Panel(a) && n > kGemmBf16DotMaxColumns;
  const bool i8 = UsesI8Panel(a) && n > kGemmInt8DotMaxColumns;
  // Other weights past the dot kernel's width: the broadcast kernel, on a float panel.
  const bool broadcast = !bf16 && !i8 && TransposedB::For(a, n) == TransposedB::Layout::kNone;
  if ((!bf16 && !i8 && !broadcast) || a.cols != k || k == 0) return false;
  if (a.rows == 0 || n == 0) return true;
  // valid[tap][group]: which of the group's 16 columns the tap reads inside its batch item.
  const int64_t npad = (n + 63) / 64 * 64, groups = npad / 16;
  thread_local std::vector<uint16_t> valid;
  valid.assign(size_t(columns.kernel * groups), 0);
  for (int tap = 0; tap < columns.kernel; ++tap) {
    for (int64_t j = 0; j < n; ++j) {
      const int64_t step = j % columns.t + tap - columns.pad;
      if (step >= 0 && step < columns.t) valid[tap * groups + j / 16] |= uint16_t(1u << (j % 16));
    }
  }
  const uint16_t* masks = valid.data();  // Tasks run on other threads: not the thread_local.
  if (broadcast) {
    thread_local std::vector<float> storage;
    float* pb = Aligned64(storage, gemm_avx512::PackedPanelFloats(k, n));
    ParallelRanges(parallel, k, 2 * kMinPanelPairsPerThread, [&](int64_t r0, int64_t r1) {
      gemm_avx512::PackConvPanel(columns.x, n, columns.kernel, columns.pad, k, masks, r0, r1, pb);
    });
    SplitRows(
        a.rows, k, n, parallel,
        [&](int64_t m0, int64_t m1) {
          gemm_avx512::BroadcastRows(a.data, ElemTypeOf(a.dtype), a.ld, a.row_scale, k, m0, m1, pb,
                                     n, out.data, out.bias, out.accumulate);
        },
        kPanelRowGrain);
    return true;
  }
  if (i8) {
    // A column's range is over its receptive field: the ranges of the positions its valid taps
    // read (and 0, which every range holds).
    const I8Panel panel = MakeI8Panel(k, n);
    thread_local std::vector<float> position_ranges;
    position_ranges.resize(size_t(2 * n));
    float* pos_lo = position_ranges.data();
    float* pos_hi = pos_lo + n;
    RangesOfColumns(columns.x, columns.channels, n, pos_lo, pos_hi, parallel);
    for (int64_t j = 0; j < n; ++j) {
      float lo = 0, hi = 0;
      for (int tap = 0; tap < columns.kernel; ++tap) {
        if (masks[tap * groups + j / 16] >> (j % 16) & 1) {
          lo = std::min(lo, pos_lo[j + tap - columns.pad]);
          hi = std::max(hi, pos_hi[j + tap - columns.pad]);
        }
      }
      panel.lo[j] = lo;
      panel.hi[j] = hi;
    }
    CodeColumns(panel, n);
    ParallelRanges(parallel, (k + 3) / 4, kMinPanelPairsPerThread / 2, [&](int64_t q0, int64_t q1) {
      gemm_avx512::PackConvPanelI8(columns.x, n, columns.kernel, columns.pad, k, masks,
                                   panel.inverse, panel.zero, q0, q1, panel.bytes);
    });
    MultiplyI8Panel(a, panel, n, out, parallel);
    return true;
  }
  uint16_t* pb = Bf16Panel(k, n);
  ParallelRanges(parallel, (k + 1) / 2, kMinPanelPairsPerThread, [&](int64_t p0, int64_t p1) {
    gemm_avx512::PackConvPanelBf16(columns.x, n, columns.kernel, columns.pad, k, masks, p0, p1, pb);
  });
  MultiplyBf16Panel(a, pb, n, out, parallel);
  return true;
}

void GemmAccumulate(const WeightMatrix& a, const float* b, int64_t n, float* out,
                    const ParallelFor* parallel, GemmKernel kernel) {
  const int64_t m = a.rows, k = a.cols;
  if (m == 0 || n == 0 || k == 0) return;
  const TransposedB::Layout layout = TransposedB::For(a, n, kernel);
  if (layout != TransposedB::Layout::kNone) {
    // B^T made on this thread; thread_local so repeated products reuse the storage.
    thread_local TransposedB bt;
    thread_local std::vector<float> column;
    bt.Reset(layout, k, n);
    column.resize(size_t(k));
    for (int64_t j = 0; j < n; ++j) {
      for (int64_t i = 0; i < k; ++i) column[i] = b[i * n + j];
      bt.SetRow(j, column.data());
    }
    GemmAccumulateTransposed(a, bt, out, parallel);
    return;
  }
  // Past the dot kernels' widths the panel kernels run (AVX-512): b is the im2col matrix of a
  // convolution with one tap and one item.
  if (kernel == GemmKernel::kAuto && GemmUsesAvx512() && n <= std::numeric_limits<int>::max() &&
      GemmConvColumns(a, ConvColumns{b, k, n, static_cast<int>(n), 1, 0}, GemmOut{out}, parallel)) {
    return;
  }
  SplitRows(m, k, n, parallel, [&](int64_t m0, int64_t m1) { PortableRows(a, m0, m1, b, n, out); });
}

}  // namespace diffclone
