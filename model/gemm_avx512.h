// Internal: the AVX-512 kernels of model/gemm.cc. This header is included by gemm_avx512.cc,
// which is compiled with AVX-512 enabled, so it declares only plain functions on plain types:
// any inline function or template from a shared header instantiated in that file could be
// merged by the linker into code that runs on CPUs without AVX-512.
#ifndef DIFFCLONE_MODEL_GEMM_AVX512_H_
#define DIFFCLONE_MODEL_GEMM_AVX512_H_

#include <cstdint>

namespace diffclone::gemm_avx512 {

// Stored element type of the weight matrix a.
// kI8 rows are scaled: element (r, c) is a[r, c] * scale[r].
enum ElemType : int { kF32 = 0, kF16 = 1, kBF16 = 2, kI8 = 3 };

// Rows [m0, m1) of out[M, n] += a[M, k] * b (BroadcastRows: as its bias and accumulate say),
// where a has row stride lda (elements) and: DotRows takes b transposed, bt[n, k] (row stride
// ldb): for few columns (n <= ~16); BroadcastRows takes b[k, n] as PackConvPanel made it: for
// wide panels.
// `scale` (kI8 only, else ignored) holds one value per row of a.
void DotRows(const void* a, int type, int64_t lda, const float* scale, int64_t k, int64_t m0,
             int64_t m1, const float* bt, int64_t ldb, int64_t n, float* out);
// DotRows for bf16 a against bt[n, k] rounded to bf16 (row stride ldb elements), on VDPBF16PS:
// only where the CPU has avx512_bf16.
void DotRowsBf16(const uint16_t* a, int64_t lda, int64_t k, int64_t m0, int64_t m1,
                 const uint16_t* bt, int64_t ldb, int64_t n, float* out);
// DotRows for int8 a (row scales a_scale) against bt[n, k] quantized to uint8 (row j's value
// = bt_scale[j] * (bt - bt_zero[j]), row stride ldb bytes), on VPDPBUSD: only where the CPU
// has avx512_vnni. Exact int32 sums for k <= 2^16.
void DotRowsI8(const int8_t* a, int64_t lda, const float* a_scale, int64_t k, int64_t m0,
               int64_t m1, const uint8_t* bt, int64_t ldb, const float* bt_scale,
               const int32_t* bt_zero, int64_t n, float* out);
// QuantizeActivationRow (model/gemm.h) in AVX-512, bit for bit the same.
void QuantizeRowU8(const float* values, int64_t k, uint8_t* u8, float* scale, int32_t* zero);
// BroadcastRows' out gets bias and accumulate as BroadcastRowsBf16's.
void BroadcastRows(const void* a, int type, int64_t lda, const float* scale, int64_t k, int64_t m0,
                   int64_t m1, const float* pb, int64_t n, float* out, const float* bias,
                   bool accumulate);

// The float panel of B[k, n] for BroadcastRows, a stride-1 convolution's im2col matrix read
// from its input x as PackConvPanelBf16 reads it (same x, valid, kernel and pad; a plain B[k, n]
// is kernel 1, pad 0), into pb, which must hold PackedPanelFloats(k, n) floats and be 64-byte
// aligned: per block of K, 64-column strips of contiguous rows, zero-padded past n. Contiguous
// strips avoid the L1 set conflicts of reading B rows a power-of-two stride apart. Writes rows
// [r0, r1): disjoint ranges may be packed concurrently.
int64_t PackedPanelFloats(int64_t k, int64_t n);
void PackConvPanel(const float* x, int64_t n, int kernel, int pad, int64_t k, const uint16_t* valid,
                   int64_t r0, int64_t r1, float* pb);

// The bf16 panel of B[k, n], a stride-1 convolution's im2col matrix read from its input x
// [channels, n] (row stride n, n = batch * t) without writing the matrix out: row r = c *
// kernel + tap, column j is x[c, j + tap - pad] where valid[tap * (npad / 16) + j / 16] has j's
// bit (npad is n rounded up to 64; a set bit promises 0 <= j % t + tap - pad < t and j < n),
// else 0. (A plain B[k, n] is the case kernel 1, pad 0.) Rounded to bf16 (as DotRowsBf16's B^T
// is) and packed for BroadcastRowsBf16 into pb, which must hold PackedPanelBf16Elements(k, n)
// values and be 64-byte aligned: per block of K, 64-column strips of row pairs, each column's
// two values of a pair side by side (VDPBF16PS's operand), zero past n and past an odd k.
// PackConvPanelBf16 writes the pairs [p0, p1) of rows (2p, 2p + 1): disjoint ranges may be
// packed concurrently.
int64_t PackedPanelBf16Elements(int64_t k, int64_t n);
void PackConvPanelBf16(const float* x, int64_t n, int kernel, int pad, int64_t k,
                       const uint16_t* valid, int64_t p0, int64_t p1, uint16_t* pb);
// Rows [m0, m1) of out[M, n] = (accumulate ? out : 0) + bias[r] (when bias is not null; one
// value per row of out) + a[M, k] (bf16, row stride lda) * the packed panel, on VDPBF16PS: only
// where the CPU has avx512_bf16. Without accumulate, out's prior contents are never read.
void BroadcastRowsBf16(const uint16_t* a, int64_t lda, int64_t k, int64_t m0, int64_t m1,
                       const uint16_t* pb, int64_t n, float* out, const float* bias,
                       bool accumulate);

// The int8 panel: columns of activations quantized to uint8 (column j's value = scale[j] *
// (u8 - zero[j]), its range over the whole column as QuantizeRowU8's over a B^T row), four K
// rows side by side per column (VPDPBUSD's operand), per 64-column strip the whole of K. Past
// k the bytes hold the zero point and past n zeros: the kernel reads 0 for the weights past k,
// and stores nothing past n. inverse[j] = 1 / scale[j]; inverse and zero hold n rounded up to
// 64 values, 64-byte aligned (past n: inverse 1, zero 0). PackConvPanelI8 packs it from a
// convolution's input as PackConvPanelBf16 does, quads [q0, q1) of rows (4q .. 4q + 3);
// disjoint ranges may be packed concurrently.
int64_t PackedPanelI8Bytes(int64_t k, int64_t n);
void PackConvPanelI8(const float* x, int64_t n, int kernel, int pad, int64_t k,
                     const uint16_t* valid, const float* inverse, const int32_t* zero, int64_t q0,
                     int64_t q1, uint8_t* pb);
// lo[j] = min(0, min_r b[r, j]) and hi[j] = max(0, max_r b[r, j]) over rows [0, rows) of
// b[rows, n], for columns [j0, j1).
void ColumnRanges(const float* b, int64_t rows, int64_t n, int64_t j0, int64_t j1, float* lo,
                  float* hi);
// Rows [m0, m1) of out[M, n] = (accumulate ? out : 0) + bias (as BroadcastRowsBf16) + a[M, k]
// (int8, row scales a_scale, row stride lda) * the int8 panel, on VPDPBUSD: only where the CPU
// has avx512_vnni. Exact int32 sums for k <= 2^16. row_sums: each row's sum of its k codes
// (WeightMatrix::row_sums), or null to sum them here.
void BroadcastRowsI8(const int8_t* a, int64_t lda, const float* a_scale, const int32_t* row_sums,
                     int64_t k, int64_t m0, int64_t m1, const uint8_t* pb, const float* col_scale,
                     const int32_t* col_zero, int64_t n, float* out, const float* bias,
                     bool accumulate);

}  // namespace diffclone::gemm_avx512

#endif  // DIFFCLONE_MODEL_GEMM_AVX512_H_
