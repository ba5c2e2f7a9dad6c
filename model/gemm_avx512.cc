// AVX-512 GEMM kernels: out += A * B with A in f32, f16, bf16 or int8 with a scale per row
// (widened in registers) and B,
// out in float32. This file alone is compiled with -mavx512f/bw/vl (model/CMakeLists.txt) and
// is entered only after gemm.cc has checked the CPU. Everything here has internal linkage and
// no standard-library header is included, so no AVX-512 code can leak into shared inline or
// template instances (see gemm_avx512.h).
#include "model/gemm_avx512.h"

// GCC 12's _mm512_undefined_ps() and friends self-initialize, which -Wuninitialized reports at
// every inlined intrinsic that uses them (cvtph, extract, reduce). The pragma must precede the
// header because the diagnostics are located there.
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <immintrin.h>

namespace diffclone::gemm_avx512 {
namespace {

inline int64_t Min(int64_t a, int64_t b) { return a < b ? a : b; }
inline __mmask16 TailMask(int64_t count) { return static_cast<__mmask16>((1u << count) - 1); }

// 16 elements of A as floats: full and masked (tail) loads, per stored type.
// kScaled types carry integers: a row's sums are multiplied by its scale at the end.
struct F32 {
  using T = float;
  static constexpr bool kInPlace = true;
  static constexpr bool kScaled = false;
  static __m512 Load(const T* p) { return _mm512_loadu_ps(p); }
  static __m512 Load(const T* p, __mmask16 m) { return _mm512_maskz_loadu_ps(m, p); }
};
struct F16 {
  using T = uint16_t;
  static constexpr bool kInPlace = false;
  static constexpr bool kScaled = false;
  static __m512 Load(const T* p) {
    return _mm512_cvtph_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)));
  }
  static __m512 Load(const T* p, __mmask16 m) {
    return _mm512_cvtph_ps(_mm256_maskz_loadu_epi16(m, p));
  }
};
struct BF16 {  // bfloat16 is the top half of a float: widen and shift.
  using T = uint16_t;
  static constexpr bool kInPlace = false;
  static constexpr bool kScaled = false;
  static __m512 Widen(__m256i v) {
    return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(v), 16));
  }
  static __m512 Load(const T* p) {
    return Widen(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)));
  }
  static __m512 Load(const T* p, __mmask16 m) { return Widen(_mm256_maskz_loadu_epi16(m, p)); }
};
struct I8 {  // Sign-extended to int32, converted exactly to float.
  using T = int8_t;
  static constexpr bool kInPlace = false;
  static constexpr bool kScaled = true;
  static __m512 Widen(__m128i v) { return _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(v)); }
  static __m512 Load(const T* p) {
    return Widen(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
  }
  static __m512 Load(const T* p, __mmask16 m) { return Widen(_mm_maskz_loadu_epi8(m, p)); }
};

// ---------------------------------------------------------------------------------------------
// Dot-product kernel (few columns). An MR x NR tile of out is MR*NR 16-lane dot products over
// K: each A row is read once per tile, straight from the weights, and B^T (N x K floats, at
// most a few hundred KB) stays in cache. This is the batch-1 path, bound by the weight stream.

// How far ahead of its loads each weight row is prefetched. The hardware prefetcher alone
// keeps too few lines in flight for 3..5 concurrent row streams per thread: measured here, a
// streaming read reaches ~17 GB/s on two threads without and ~23 GB/s with 4 KB lookahead.
// Past a row's end the prefetch touches the next rows, which are read next anyway.
constexpr int kPrefetchBytes = 4096;

template <class E, int MR, int NR>
void DotTile(const typename E::T* a, int64_t lda, const float* scale, int64_t k, const float* bt,
             int64_t ldb, float* out, int64_t ldo) {
  __m512 acc[MR][NR];
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r)
      _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) acc[r][c] = _mm512_setzero_ps();
  int64_t i = 0;
  for (; i + 16 <= k; i += 16) {
    __m512 av[MR];
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
      _mm_prefetch(reinterpret_cast<const char*>(a + r * lda + i) + kPrefetchBytes, _MM_HINT_T0);
      av[r] = E::Load(a + r * lda + i);
    }
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const __m512 b = _mm512_loadu_ps(bt + c * ldb + i);
      _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) acc[r][c] =
          _mm512_fmadd_ps(av[r], b, acc[r][c]);
    }
  }
  if (i < k) {
    const __mmask16 m = TailMask(k - i);
    __m512 av[MR];
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) av[r] = E::Load(a + r * lda + i, m);
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const __m512 b = _mm512_maskz_loadu_ps(m, bt + c * ldb + i);
      _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) acc[r][c] =
          _mm512_fmadd_ps(av[r], b, acc[r][c]);
    }
  }
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const float sum = _mm512_reduce_add_ps(acc[r][c]);
      if constexpr (E::kScaled) {
        out[r * ldo + c] += scale[r] * sum;
      } else {
        out[r * ldo + c] += sum;
      }
    }
  }
}

// MR rows against every column: 8-wide tiles, then 4, then single columns.
template <class E, int MR>
void DotRowBlock(const typename E::T* a, int64_t lda, const float* scale, int64_t k,
                 const float* bt, int64_t ldb, int64_t n, float* out) {
  int64_t c = 0;
  if constexpr (MR <= 3) {
    for (; c + 8 <= n; c += 8) DotTile<E, MR, 8>(a, lda, scale, k, bt + c * ldb, ldb, out + c, n);
  }
  for (; c + 4 <= n; c += 4) DotTile<E, MR, 4>(a, lda, scale, k, bt + c * ldb, ldb, out + c, n);
  for (; c < n; ++c) DotTile<E, MR, 1>(a, lda, scale, k, bt + c * ldb, ldb, out + c, n);
}

// Row blocks of 3 when 8-column tiles apply (24 accumulators), else of 5 (4 columns: 20).
template <class E>
void DotRowsT(const void* av, int64_t lda, const float* scale, int64_t k, int64_t m0, int64_t m1,
              const float* bt, int64_t ldb, int64_t n, float* out) {
  const typename E::T* a = static_cast<const typename E::T*>(av);
  // Row r's scale (read only by kScaled types; others may pass null).
  auto sr = [&](int64_t r) { return E::kScaled ? scale + r : nullptr; };
  int64_t r = m0;
  if (n >= 8) {
    for (; r + 3 <= m1; r += 3)
      DotRowBlock<E, 3>(a + r * lda, lda, sr(r), k, bt, ldb, n, out + r * n);
  } else {
    for (; r + 5 <= m1; r += 5)
      DotRowBlock<E, 5>(a + r * lda, lda, sr(r), k, bt, ldb, n, out + r * n);
    for (; r + 3 <= m1; r += 3)
      DotRowBlock<E, 3>(a + r * lda, lda, sr(r), k, bt, ldb, n, out + r * n);
  }
  for (; r < m1; ++r) DotRowBlock<E, 1>(a + r * lda, lda, sr(r), k, bt, ldb, n, out + r * n);
}

// ---------------------------------------------------------------------------------------------
// bf16 dot-product kernel: bf16 weights against bf16-rounded activations with VDPBF16PS, which
// does 32 multiply-adds (pairs of bf16 products into 16 fp32 lanes) per instruction. The fp32
// kernel above is bound by the core's FMA rate at batch 1 (one 512-bit FMA per cycle on this
// class of CPU, ~100 GFLOP/s, while a step is ~0.65 GFLOP), not by the weight stream; this one
// halves the instructions per weight and needs no widening of A. Accumulation stays fp32.
#define DIFFCLONE_BF16_TARGET __attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16")))

template <int MR, int NR>
DIFFCLONE_BF16_TARGET void DpTile(const uint16_t* a, int64_t lda, int64_t k, const uint16_t* bt,
                                  int64_t ldb, float* out, int64_t ldo) {
  __m512 acc[MR][NR];
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r)
      _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) acc[r][c] = _mm512_setzero_ps();
  int64_t i = 0;
  for (; i + 32 <= k; i += 32) {
    __m512i av[MR];
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
      _mm_prefetch(reinterpret_cast<const char*>(a + r * lda + i) + kPrefetchBytes, _MM_HINT_T0);
      av[r] = _mm512_loadu_si512(a + r * lda + i);
    }
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const __m512i b = _mm512_loadu_si512(bt + c * ldb + i);
      _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) acc[r][c] =
          _mm512_dpbf16_ps(acc[r][c], (__m512bh)av[r], (__m512bh)b);
    }
  }
  if (i < k) {  // Both sides masked: a zero times stale padding could otherwise be NaN.
    const __mmask32 m = static_cast<__mmask32>((uint64_t(1) << (k - i)) - 1);
    __m512i av[MR];
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) av[r] =
        _mm512_maskz_loadu_epi16(m, a + r * lda + i);
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const __m512i b = _mm512_maskz_loadu_epi16(m, bt + c * ldb + i);
      _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) acc[r][c] =
          _mm512_dpbf16_ps(acc[r][c], (__m512bh)av[r], (__m512bh)b);
    }
  }
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r)
      _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) out[r * ldo + c] +=
      _mm512_reduce_add_ps(acc[r][c]);
}

// ---------------------------------------------------------------------------------------------
// int8 dot-product kernel: int8 weights against activations quantized to uint8 (zero point z
// per column) with VPDPBUSD, 64 multiply-adds (four u8 x s8 products into each of 16 int32
// lanes) per instruction, twice VDPBF16PS's. sum_k (u8 - z) w = sum_k u8 w - z sum_k w: each
// row's sum_k w is found once per row block (VPDPBUSD against ones, a pass that also brings the
// rows into cache); then out += scale_a[r] * scale_b[c] * exact_int32_sum.
// (Measured on the full-size U-Net at B=16: blocking K to keep B^T in L2 was slower, 27.5
// against 25.9 ms, and recomputing sum_k w in every tile cost 15%.)
#define DIFFCLONE_VNNI_TARGET __attribute__((target("avx512f,avx512bw,avx512vl,avx512vnni")))

inline __mmask64 ByteMask(int64_t count) {
  return count >= 64 ? ~__mmask64{0} : (__mmask64{1} << count) - 1;
}

// out[r, c] += a_scale[r] * bt_scale[c] * (sum_{i < k} bt[c, i] a[r, i] - bt_zero[c] *
// wsum[r]) for an MR x NR tile.
template <int MR, int NR>
DIFFCLONE_VNNI_TARGET void I8Tile(const int8_t* a, int64_t lda, const float* a_scale,
                                  const int* wsum, int64_t k, const uint8_t* bt, int64_t ldb,
                                  const float* bt_scale, const int32_t* bt_zero, float* out,
                                  int64_t ldo) {
  __m512i acc[MR][NR];
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r)
      _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) acc[r][c] = _mm512_setzero_si512();
  int64_t i = 0;
  for (; i + 64 <= k; i += 64) {
    __m512i av[MR];
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) av[r] =
        _mm512_loadu_si512(a + r * lda + i);
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const __m512i b = _mm512_loadu_si512(bt + c * ldb + i);
      _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) acc[r][c] =
          _mm512_dpbusd_epi32(acc[r][c], b, av[r]);
    }
  }
  if (i < k) {  // Both sides masked: padding contributes nothing.
    const __mmask64 m = ByteMask(k - i);
    __m512i av[MR];
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) av[r] =
        _mm512_maskz_loadu_epi8(m, a + r * lda + i);
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const __m512i b = _mm512_maskz_loadu_epi8(m, bt + c * ldb + i);
      _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) acc[r][c] =
          _mm512_dpbusd_epi32(acc[r][c], b, av[r]);
    }
  }
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const int sum = _mm512_reduce_add_epi32(acc[r][c]) - bt_zero[c] * wsum[r];
      out[r * ldo + c] += a_scale[r] * bt_scale[c] * float(sum);
    }
  }
}

// MR rows against every column.
template <int MR>
DIFFCLONE_VNNI_TARGET void I8RowBlock(const int8_t* a, int64_t lda, const float* a_scale, int64_t k,
                                      const uint8_t* bt, int64_t ldb, const float* bt_scale,
                                      const int32_t* bt_zero, int64_t n, float* out) {
  int wsum[MR];
  const __m512i ones = _mm512_set1_epi8(1);
  for (int r = 0; r < MR; ++r) {
    __m512i w = _mm512_setzero_si512();
    for (int64_t i = 0; i < k; i += 64) {
      _mm_prefetch(reinterpret_cast<const char*>(a + r * lda + i) + kPrefetchBytes, _MM_HINT_T0);
      w = _mm512_dpbusd_epi32(w, ones, _mm512_maskz_loadu_epi8(ByteMask(k - i), a + r * lda + i));
    }
    wsum[r] = _mm512_reduce_add_epi32(w);
  }
  int64_t c = 0;
  if constexpr (MR <= 3) {
    for (; c + 8 <= n; c += 8)
      I8Tile<MR, 8>(a, lda, a_scale, wsum, k, bt + c * ldb, ldb, bt_scale + c, bt_zero + c, out + c,
                    n);
  }
  for (; c + 4 <= n; c += 4)
    I8Tile<MR, 4>(a, lda, a_scale, wsum, k, bt + c * ldb, ldb, bt_scale + c, bt_zero + c, out + c,
                  n);
  for (; c < n; ++c)
    I8Tile<MR, 1>(a, lda, a_scale, wsum, k, bt + c * ldb, ldb, bt_scale + c, bt_zero + c, out + c,
                  n);
}

template <int MR>
DIFFCLONE_BF16_TARGET void DpRowBlock(const uint16_t* a, int64_t lda, int64_t k, const uint16_t* bt,
                                      int64_t ldb, int64_t n, float* out) {
  int64_t c = 0;
  if constexpr (MR <= 3) {
    for (; c + 8 <= n; c += 8) DpTile<MR, 8>(a, lda, k, bt + c * ldb, ldb, out + c, n);
  }
  for (; c + 4 <= n; c += 4) DpTile<MR, 4>(a, lda, k, bt + c * ldb, ldb, out + c, n);
  for (; c < n; ++c) DpTile<MR, 1>(a, lda, k, bt + c * ldb, ldb, out + c, n);
}

// ---------------------------------------------------------------------------------------------
// Broadcast kernel (wide panels). For a block of kKc steps of K, MR rows of A are read in place
// (f32) or widened and packed k-major (pack[kk * MR + r]; measured, the scatter that packs f32
// rows cost a third of the B=16 step); each MR x (16*NV) tile of out is then kept in registers
// while every k broadcasts MR values of A against NV vectors of a B row. B's kKc x N panel is
// reused by every row block from L2 (the two SMT threads share it).

constexpr int kMr = 6;        // Rows per tile: 6 x 4 accumulators + 4 B vectors + 1 broadcast.
constexpr int kNv = 4;        // 16-float vectors per tile row (64 columns).
constexpr int64_t kKc = 256;  // K block: a 256 x 256-column B panel is 256 KB.

// pb: kc rows of 64 floats (one 64-column strip of the packed B panel, zero-padded past n).
// A's value for row r and step kk is pa[r * sr + kk * sk]: the packed layout (sr = 1, sk = MR)
// or f32 weights in place (sr = lda, sk = 1), which broadcasts straight from the weight rows.
template <int MR, int NV>
void BroadcastTile(const float* pa, int64_t sr, int64_t sk, int64_t kc, const float* pb, float* c,
                   int64_t ldc, __mmask16 last) {
  const float* rows[MR];
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) rows[r] = pa + r * sr;
  __m512 acc[MR][NV];
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
    _Pragma("GCC unroll 32") for (int v = 0; v < NV - 1; ++v) acc[r][v] =
        _mm512_loadu_ps(c + r * ldc + 16 * v);
    acc[r][NV - 1] = _mm512_maskz_loadu_ps(last, c + r * ldc + 16 * (NV - 1));
  }
  for (int64_t kk = 0; kk < kc; ++kk) {
    __m512 bv[NV];
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) bv[v] =
        _mm512_load_ps(pb + kk * 16 * kNv + 16 * v);
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
      const __m512 av = _mm512_set1_ps(rows[r][kk * sk]);
      _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] =
          _mm512_fmadd_ps(av, bv[v], acc[r][v]);
    }
  }
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
    _Pragma("GCC unroll 32") for (int v = 0; v < NV - 1; ++v)
        _mm512_storeu_ps(c + r * ldc + 16 * v, acc[r][v]);
    _mm512_mask_storeu_ps(c + r * ldc + 16 * (NV - 1), last, acc[r][NV - 1]);
  }
}

using TileFn = void (*)(const float*, int64_t, int64_t, int64_t, const float*, float*, int64_t,
                        __mmask16);

template <int MR>
TileFn TileFor(int nv) {
  switch (nv) {
    case 1:
      return BroadcastTile<MR, 1>;
    case 2:
      return BroadcastTile<MR, 2>;
    case 3:
      return BroadcastTile<MR, 3>;
    default:
      return BroadcastTile<MR, 4>;
  }
}

TileFn TileFor(int mr, int nv) {
  switch (mr) {
    case 1:
      return TileFor<1>(nv);
    case 2:
      return TileFor<2>(nv);
    case 3:
      return TileFor<3>(nv);
    case 4:
      return TileFor<4>(nv);
    case 5:
      return TileFor<5>(nv);
    default:
      return TileFor<6>(nv);
  }
}

// pack[kk * mr + r] = a[r, kk] for r < mr, kk < kc, widened to float (times scale[r] for
// kScaled types: the pack holds the dequantized values), a scatter per 16.
template <class E>
void PackRows(const typename E::T* a, int64_t lda, const float* scale, int mr, int64_t kc,
              float* pack) {
  const __m512i index =
      _mm512_mullo_epi32(_mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
                         _mm512_set1_epi32(mr));
  for (int r = 0; r < mr; ++r) {
    const typename E::T* row = a + r * lda;
    const __m512 s = _mm512_set1_ps(E::kScaled ? scale[r] : 1.0f);
    auto load = [&](const typename E::T* p) {
      return E::kScaled ? _mm512_mul_ps(E::Load(p), s) : E::Load(p);
    };
    int64_t i = 0;
    for (; i + 16 <= kc; i += 16) _mm512_i32scatter_ps(pack + i * mr + r, index, load(row + i), 4);
    if (i < kc) {
      const __mmask16 m = TailMask(kc - i);
      const __m512 v = E::kScaled ? _mm512_mul_ps(E::Load(row + i, m), s) : E::Load(row + i, m);
      _mm512_mask_i32scatter_ps(pack + i * mr + r, m, index, v, 4);
    }
  }
}

template <class E>
void BroadcastRowsT(const void* av, int64_t lda, const float* scale, int64_t k, int64_t m0,
                    int64_t m1, const float* pb, int64_t n, float* out) {
  const typename E::T* a = static_cast<const typename E::T*>(av);
  alignas(64) float pack[kKc * kMr];
  constexpr int64_t kStrip = 16 * kNv;
  const int64_t npad = (n + kStrip - 1) / kStrip * kStrip;
  for (int64_t k0 = 0; k0 < k; k0 += kKc) {
    const int64_t kc = Min(kKc, k - k0);
    const float* panel = pb + k0 * npad;
    for (int64_t r0 = m0; r0 < m1; r0 += kMr) {
      const int mr = static_cast<int>(Min(kMr, m1 - r0));
      // f32 rows are broadcast in place; half rows are widened into the pack first.
      const float* pa;
      int64_t sr, sk;
      if constexpr (E::kInPlace) {
        pa = reinterpret_cast<const float*>(a + r0 * lda + k0);
        sr = lda;
        sk = 1;
      } else {
        PackRows<E>(a + r0 * lda + k0, lda, E::kScaled ? scale + r0 : nullptr, mr, kc, pack);
        pa = pack;
        sr = 1;
        sk = mr;
      }
      for (int64_t j = 0; j < n; j += kStrip) {
        const int64_t cols = Min(kStrip, n - j);
        const int nv = static_cast<int>((cols + 15) / 16);
        const __mmask16 last = TailMask(cols - 16 * (nv - 1));
        TileFor(mr, nv)(pa, sr, sk, kc, panel + j * kc, out + r0 * n + j, n, last);
      }
    }
  }
}

// Row blocks as in DotRowsT: 3 rows x 8 columns (24 accumulators), else 5 x 4.
DIFFCLONE_BF16_TARGET void DpRows(const uint16_t* a, int64_t lda, int64_t k, int64_t m0, int64_t m1,
                                  const uint16_t* bt, int64_t ldb, int64_t n, float* out) {
  int64_t r = m0;
  if (n >= 8) {
    for (; r + 3 <= m1; r += 3) DpRowBlock<3>(a + r * lda, lda, k, bt, ldb, n, out + r * n);
  } else {
    for (; r + 5 <= m1; r += 5) DpRowBlock<5>(a + r * lda, lda, k, bt, ldb, n, out + r * n);
    for (; r + 3 <= m1; r += 3) DpRowBlock<3>(a + r * lda, lda, k, bt, ldb, n, out + r * n);
  }
  for (; r < m1; ++r) DpRowBlock<1>(a + r * lda, lda, k, bt, ldb, n, out + r * n);
}

// Row blocks as in DotRowsT: 3 rows x 8 columns (24 accumulators), else 5 x 4.
DIFFCLONE_VNNI_TARGET void I8Rows(const int8_t* a, int64_t lda, const float* a_scale, int64_t k,
                                  int64_t m0, int64_t m1, const uint8_t* bt, int64_t ldb,
                                  const float* bt_scale, const int32_t* bt_zero, int64_t n,
                                  float* out) {
  int64_t r = m0;
  if (n >= 8) {
    for (; r + 3 <= m1; r += 3)
      I8RowBlock<3>(a + r * lda, lda, a_scale + r, k, bt, ldb, bt_scale, bt_zero, n, out + r * n);
  } else {
    for (; r + 5 <= m1; r += 5)
      I8RowBlock<5>(a + r * lda, lda, a_scale + r, k, bt, ldb, bt_scale, bt_zero, n, out + r * n);
    for (; r + 3 <= m1; r += 3)
      I8RowBlock<3>(a + r * lda, lda, a_scale + r, k, bt, ldb, bt_scale, bt_zero, n, out + r * n);
  }
  for (; r < m1; ++r)
    I8RowBlock<1>(a + r * lda, lda, a_scale + r, k, bt, ldb, bt_scale, bt_zero, n, out + r * n);
}

}  // namespace

int64_t PackedPanelFloats(int64_t k, int64_t n) {
  return k * ((n + 16 * kNv - 1) / (16 * kNv)) * 16 * kNv;
}

void PackPanel(const float* b, int64_t k, int64_t n, float* pb) {
  constexpr int64_t kStrip = 16 * kNv;
  const int64_t npad = (n + kStrip - 1) / kStrip * kStrip;
  for (int64_t k0 = 0; k0 < k; k0 += kKc) {
    const int64_t kc = Min(kKc, k - k0);
    float* panel = pb + k0 * npad;
    for (int64_t j = 0; j < npad; j += kStrip) {
      float* strip = panel + j * kc;
      for (int64_t kk = 0; kk < kc; ++kk) {
        const float* src = b + (k0 + kk) * n + j;
        for (int64_t v = 0; v < kStrip; v += 16) {
          const int64_t left = n - j - v;
          const __m512 x = left >= 16 ? _mm512_loadu_ps(src + v)
                           : left > 0 ? _mm512_maskz_loadu_ps(TailMask(left), src + v)
                                      : _mm512_setzero_ps();
          _mm512_store_ps(strip + kk * kStrip + v, x);
        }
      }
    }
  }
}

void DotRows(const void* a, int type, int64_t lda, const float* scale, int64_t k, int64_t m0,
             int64_t m1, const float* bt, int64_t ldb, int64_t n, float* out) {
  switch (type) {
    case kF16:
      return DotRowsT<F16>(a, lda, scale, k, m0, m1, bt, ldb, n, out);
    case kBF16:
      return DotRowsT<BF16>(a, lda, scale, k, m0, m1, bt, ldb, n, out);
    case kI8:
      return DotRowsT<I8>(a, lda, scale, k, m0, m1, bt, ldb, n, out);
    default:
      return DotRowsT<F32>(a, lda, scale, k, m0, m1, bt, ldb, n, out);
  }
}

void DotRowsBf16(const uint16_t* a, int64_t lda, int64_t k, int64_t m0, int64_t m1,
                 const uint16_t* bt, int64_t ldb, int64_t n, float* out) {
  DpRows(a, lda, k, m0, m1, bt, ldb, n, out);
}

void DotRowsI8(const int8_t* a, int64_t lda, const float* a_scale, int64_t k, int64_t m0,
               int64_t m1, const uint8_t* bt, int64_t ldb, const float* bt_scale,
               const int32_t* bt_zero, int64_t n, float* out) {
  I8Rows(a, lda, a_scale, k, m0, m1, bt, ldb, bt_scale, bt_zero, n, out);
}

void QuantizeRowU8(const float* values, int64_t k, uint8_t* u8, float* scale, int32_t* zero) {
  __m512 lo = _mm512_setzero_ps(), hi = _mm512_setzero_ps();
  int64_t i = 0;
  for (; i + 16 <= k; i += 16) {
    const __m512 v = _mm512_loadu_ps(values + i);
    lo = _mm512_min_ps(lo, v);
    hi = _mm512_max_ps(hi, v);
  }
  if (i < k) {  // Masked-out lanes load 0, which the range includes anyway.
    const __m512 v = _mm512_maskz_loadu_ps(TailMask(k - i), values + i);
    lo = _mm512_min_ps(lo, v);
    hi = _mm512_max_ps(hi, v);
  }
  const float low = _mm512_reduce_min_ps(lo), high = _mm512_reduce_max_ps(hi);
  *scale = high > low ? (high - low) / 255.0f : 1.0f;
  const float inverse_s = 1.0f / *scale;
  // As QuantizeActivationRow: round to nearest even (std::nearbyint in the default mode).
  const float z =
      __builtin_fminf(__builtin_fmaxf(__builtin_nearbyintf(-low * inverse_s), 0.0f), 255.0f);
  *zero = static_cast<int32_t>(z);
  const __m512 inverse = _mm512_set1_ps(inverse_s), zf = _mm512_set1_ps(z);
  const __m512 top = _mm512_set1_ps(255.0f), bottom = _mm512_setzero_ps();
  auto quantize = [&](__m512 v) {
    const __m512 q =
        _mm512_add_ps(_mm512_roundscale_ps(_mm512_mul_ps(v, inverse),
                                           _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC),
                      zf);
    return _mm512_cvtepi32_epi8(_mm512_cvtps_epi32(_mm512_min_ps(_mm512_max_ps(q, bottom), top)));
  };
  for (i = 0; i + 16 <= k; i += 16) {
    _mm_storeu_si128(reinterpret_cast<__m128i*>(u8 + i), quantize(_mm512_loadu_ps(values + i)));
  }
  if (i < k) {
    const __mmask16 m = TailMask(k - i);
    _mm_mask_storeu_epi8(u8 + i, m, quantize(_mm512_maskz_loadu_ps(m, values + i)));
  }
}

void BroadcastRows(const void* a, int type, int64_t lda, const float* scale, int64_t k, int64_t m0,
                   int64_t m1, const float* pb, int64_t n, float* out) {
  switch (type) {
    case kF16:
      return BroadcastRowsT<F16>(a, lda, scale, k, m0, m1, pb, n, out);
    case kBF16:
      return BroadcastRowsT<BF16>(a, lda, scale, k, m0, m1, pb, n, out);
    case kI8:
      return BroadcastRowsT<I8>(a, lda, scale, k, m0, m1, pb, n, out);
    default:
      return BroadcastRowsT<F32>(a, lda, scale, k, m0, m1, pb, n, out);
  }
}

}  // namespace diffclone::gemm_avx512
