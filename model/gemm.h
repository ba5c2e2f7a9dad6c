// The weight-times-activation product every U-Net layer runs: out[M, N] += W[M, K] * X[K, N],
// with W read in place in its stored type (f32, f16 or bf16: half weights stay half in memory,
// so a batch-1 step streams half the bytes) and X, out float32. Accumulation is always fp32.
//
// int8 weights (one scale per row) are widened and scaled in registers the same way: weight-only
// quantization, with activations and accumulation in fp32.
// Two kernels, chosen at run time:
//  - AVX-512 (model/gemm_avx512.cc), used when the CPU has avx512f/bw/vl: a dot-product kernel
//    for few columns (batch 1: N = B*T is 4..16, where the weights are streamed once and the
//    product is memory-bound) and a register-blocked broadcast kernel for wide panels.
//  - Portable (AVX2 at the x86-64-v3 floor): f32 weights go straight to layers.h's Gemm (the
//    pre-existing exact path); half weights are widened a block of rows at a time first.
// Both split the output rows over a ParallelFor.
#ifndef DIFFCLONE_MODEL_GEMM_H_
#define DIFFCLONE_MODEL_GEMM_H_

#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

#include "absl/status/statusor.h"
#include "model/parallel.h"
#include "model/weights_file.h"

namespace diffclone {

// A row-major matrix view in a stored dtype; row r starts `ld` elements after row r-1.
// kI8 matrices have one scale per row: element (r, c) is q(r, c) * row_scale[r].
struct WeightMatrix {
  const void* data = nullptr;
  DType dtype = DType::kF32;
  int64_t rows = 0, cols = 0, ld = 0;
  const float* row_scale = nullptr;  // kI8 only: `rows` values.
  // kI8, when known: each row's sum of its `cols` codes, which the int8 panel kernel subtracts
  // times a column's zero point (summed per product otherwise: a fortieth of an int8 step).
  std::shared_ptr<const std::vector<int32_t>> row_sums = nullptr;

  // Columns [first, first + count) of this matrix (same rows and ld; no row sums).
  WeightMatrix Cols(int64_t first, int64_t count) const;
  // Fills row_sums (kI8; other types are left as they are). LoadWeightMatrix does.
  void SumRows();
  float At(int64_t r, int64_t c) const;  // Slow: for tests and references.
};

// The tensor `name` of `weights`, which must have shape `shape`, as a [shape[0], rest] matrix
// (a Linear's [out, in], a Conv1d's [out, in, k]: a row per output channel). An i8 tensor must
// be scaled along axis 0, one scale per row. Errors name the file and the tensor.
absl::StatusOr<WeightMatrix> LoadWeightMatrix(const WeightsFile& weights, const std::string& name,
                                              const Shape& shape);

enum class GemmKernel {
  kAuto,      // AVX-512 when the CPU has it, unless DIFFCLONE_GEMM=portable is set.
  kPortable,  // Always the portable path (tests, and comparing the two).
};

// True when kAuto picks the AVX-512 kernels on this machine.
bool GemmUsesAvx512();

// True when the CPU has avx512_bf16 (VDPBF16PS), whatever the environment variables say.
bool CpuHasAvx512Bf16();

// True when kAuto multiplies bf16 weights by b rounded to bf16 (VDPBF16PS) at every width, as
// on CPUs with avx512_bf16 unless DIFFCLONE_BF16_DOT=0; accumulation stays fp32.
bool GemmRoundsBf16Activations();
// True when the CPU has avx512_vnni (VPDPBUSD), whatever the environment variables say.
bool CpuHasAvx512Vnni();

// True when kAuto multiplies int8 weights by activations quantized to 8 bits (VPDPBUSD, four
// multiply-adds per lane per instruction) at every width (K up to kGemmInt8DotMaxK), as on
// CPUs with avx512_vnni unless DIFFCLONE_INT8_DOT=0. Each column of B (a receptive field) gets
// its own range at run time (QuantizeActivationRow): no calibration set, and no activation
// outlier elsewhere in the batch coarsens it. Sums are exact in int32; the scales are applied
// in fp32. Elsewhere int8 weights are widened (int8/f32).
bool GemmQuantizesInt8Activations();
// Up to this width int8 weights run on the VPDPBUSD dot kernel (B^T rows), wider on the
// VPDPBUSD panel kernel (as kGemmBf16DotMaxColumns for bf16).
inline constexpr int64_t kGemmInt8DotMaxColumns = 16;
// The int8 dot kernel's int32 sums hold 255 * 127 * K: K is bounded to keep them exact.
inline constexpr int64_t kGemmInt8DotMaxK = 1 << 16;

// Up to this width bf16 weights run on the VDPBF16PS dot kernel (B^T rows, a weight stream);
// wider, on the VDPBF16PS panel kernel (register tiles of 6 rows x 64 columns over a packed
// panel of column pairs). Measured on the full-size U-Net (2026-12-25, AMD EPYC Zen 5): the
// panel past 16 columns made a step at B=4 8% faster and at B=8 28%, at B=2 4% slower.
inline constexpr int64_t kGemmBf16DotMaxColumns = 16;

// Where a product's result goes, out[M, N] (row stride N): data = [data +] bias + product, with
// one bias value per row (when bias is not null) and data's prior contents added only when
// `accumulate` (never read otherwise). A layer's bias goes in with its product: a pass of its
// own over out (FillRows) was a twentieth of a batched int8 step.
struct GemmOut {
  float* data = nullptr;
  const float* bias = nullptr;
  bool accumulate = true;
};

// out[M, N] += a[M, K] * b[K, N]; b and out are row-major float with row strides n. `parallel`
// (may be null) splits the rows of out. out must not overlap b.
void GemmAccumulate(const WeightMatrix& a, const float* b, int64_t n, float* out,
                    const ParallelFor* parallel = nullptr, GemmKernel kernel = GemmKernel::kAuto);

// A stride-1 convolution's im2col matrix, described instead of stored: row c * kernel + j,
// column col is x[c, col + j - pad] when 0 <= col % t + j - pad < t, else 0. x is [channels, n]
// row-major, n = batch * t (batch items of t steps side by side).
struct ConvColumns {
  const float* x = nullptr;
  int64_t channels = 0, n = 0;
  int t = 1, kernel = 1, pad = 0;
};

// out (M x n) gets a * columns, as GemmOut says, where the AVX-512 kernels run past the dot
// kernels' widths (TransposedB::For is kNone): on the bf16 panel (bf16 a on avx512_bf16), the
// int8 panel (int8 a on avx512_vnni) or the broadcast kernel's float panel (the rest). The
// panel is packed straight from x, skipping im2col's pass over memory (for f16 weights, as the
// int8 files' outer level keeps, that pass and the plain packing were a tenth of a B=16 step).
// Returns false, having done nothing, elsewhere (and where a.cols is 0 or not channels *
// kernel): the caller multiplies another way (an explicit im2col into GemmAccumulate, or
// TransposedB).
bool GemmConvColumns(const WeightMatrix& a, const ConvColumns& columns, const GemmOut& out,
                     const ParallelFor* parallel = nullptr);

// The dot kernels read B transposed: n rows of K values, float or rounded to bf16. A producer
// that can write those rows directly (a convolution's receptive fields) fills a TransposedB
// and calls GemmAccumulateTransposed, saving GemmAccumulate's own pass over B: at batch 1 that
// pass ran on one thread while the other waited, a sixth of a U-Net step.
class TransposedB {
 public:
  // kI8: each row quantized to uint8 with its own scale s and zero point z:
  // value = s * (u8 - z).
  enum class Layout { kNone, kF32, kBf16, kI8 };

  // The layout GemmAccumulate would use for a times n columns: kNone = it wants B row-major.
  static Layout For(const WeightMatrix& a, int64_t n, GemmKernel kernel = GemmKernel::kAuto);

  // Sizes the storage (kept across calls) for n rows of k values; rows past k are zero.
  void Reset(Layout layout, int64_t k, int64_t n);
  // Row j's k values, stored (rounded to bf16 in the kBf16 layout, quantized in kI8).
  void SetRow(int64_t j, const float* values);
  // For kF32 producers that write row j in place (k floats).
  float* MutableF32Row(int64_t j) { return f32_.data() + j * stride_; }

  Layout layout() const { return layout_; }
  int64_t k() const { return k_; }
  int64_t n() const { return n_; }
  int64_t stride() const { return stride_; }
  const float* f32() const { return f32_.data(); }
  const uint16_t* bf16() const { return bf16_.data(); }
  const uint8_t* u8() const { return u8_.data(); }
  const float* row_scales() const { return row_scale_.data(); }  // kI8: one per row.
  const int32_t* row_zeros() const { return row_zero_.data(); }  // kI8: one per row.

 private:
  Layout layout_ = Layout::kNone;
  int64_t k_ = 0, n_ = 0, stride_ = 0;
  std::vector<float> f32_;
  std::vector<uint16_t> bf16_;
  std::vector<uint8_t> u8_;
  std::vector<float> row_scale_;
  std::vector<int32_t> row_zero_;
};

// The kI8 layout's quantization of k values, asymmetric: over [lo, hi] = [min(v, 0), max(v, 0)],
// *scale = (hi - lo) / 255 (1 when all are zero), *zero = round(-lo / *scale), u8[i] =
// round(v[i] / *scale) + *zero clamped to [0, 255] (rounding to nearest even). Zero is exact (the
// padding of a receptive field), and a Mish output, which is never below -0.31, gets nearly all
// 256 levels on its positive side, where a symmetric code would spend half of them on negative
// values it never takes. (Exposed for the kernel tests.)
void QuantizeActivationRow(const float* values, int64_t k, uint8_t* u8, float* scale,
                           int32_t* zero);

// out[M, N] += a[M, K] * B, with B given by bt (made for this a: bt.layout() == For(a, n),
// not kNone; bt.k() == K).
void GemmAccumulateTransposed(const WeightMatrix& a, const TransposedB& bt, float* out,
                              const ParallelFor* parallel = nullptr);

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_GEMM_H_
