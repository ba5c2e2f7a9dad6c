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

// Rows [m0, m1) of out[M, n] += a[M, k] * b, where a has row stride lda (elements) and:
// DotRows takes b transposed, bt[n, k] (row stride ldb): for few columns (n <= ~16);
// BroadcastRows takes b[k, n] as PackPanel made it: for wide panels.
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
void BroadcastRows(const void* a, int type, int64_t lda, const float* scale, int64_t k, int64_t m0,
                   int64_t m1, const float* pb, int64_t n, float* out);

// b[k, n] (row stride n) repacked for BroadcastRows into pb, which must hold
// PackedPanelFloats(k, n) floats and be 64-byte aligned: per block of K, 64-column strips of
// contiguous rows, zero-padded past n. Contiguous strips avoid the L1 set conflicts of reading
// B rows a power-of-two stride apart.
int64_t PackedPanelFloats(int64_t k, int64_t n);
void PackPanel(const float* b, int64_t k, int64_t n, float* pb);

}  // namespace diffclone::gemm_avx512

#endif  // DIFFCLONE_MODEL_GEMM_AVX512_H_
