// Internal: the AVX-512 kernels of model/gemm.cc. This header is included by gemm_avx512.cc,
// which is compiled with AVX-512 enabled, so it declares only plain functions on plain types:
// any inline function or template from a shared header instantiated in that file could be
// merged by the linker into code that runs on CPUs without AVX-512.
#ifndef DIFFCLONE_MODEL_GEMM_AVX512_H_
#define DIFFCLONE_MODEL_GEMM_AVX512_H_

#include <cstdint>

namespace diffclone::gemm_avx512 {

// Stored element type of the weight matrix a.
enum ElemType : int { kF32 = 0, kF16 = 1, kBF16 = 2 };

// Rows [m0, m1) of out[M, n] += a[M, k] * b, where a has row stride lda (elements) and:
// DotRows takes b transposed, bt[n, k] (row stride ldb): for few columns (n <= ~16);
// BroadcastRows takes b[k, n] as PackPanel made it: for wide panels.
void DotRows(const void* a, int type, int64_t lda, int64_t k, int64_t m0, int64_t m1,
             const float* bt, int64_t ldb, int64_t n, float* out);
// DotRows for bf16 a against bt[n, k] rounded to bf16 (row stride ldb elements), on VDPBF16PS:
// only where the CPU has avx512_bf16.
void DotRowsBf16(const uint16_t* a, int64_t lda, int64_t k, int64_t m0, int64_t m1,
                 const uint16_t* bt, int64_t ldb, int64_t n, float* out);
void BroadcastRows(const void* a, int type, int64_t lda, int64_t k, int64_t m0, int64_t m1,
                   const float* pb, int64_t n, float* out);

// b[k, n] (row stride n) repacked for BroadcastRows into pb, which must hold
// PackedPanelFloats(k, n) floats and be 64-byte aligned: per block of K, 64-column strips of
// contiguous rows, zero-padded past n. Contiguous strips avoid the L1 set conflicts of reading
// B rows a power-of-two stride apart.
int64_t PackedPanelFloats(int64_t k, int64_t n);
void PackPanel(const float* b, int64_t k, int64_t n, float* pb);

}  // namespace diffclone::gemm_avx512

#endif  // DIFFCLONE_MODEL_GEMM_AVX512_H_
