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

// acc + the u8 x s8 products of each lane's four bytes (VPDPBUSD). Through asm because GCC 12,
// given _mm512_dpbusd_epi32, keeps a 3 x 8 tile's accumulators in memory (a stack store and a
// register copy per instruction; the bf16 tile's VDPBF16PS stays in registers): measured on a
// full-size U-Net step at B=16, 27.7 ms with the intrinsic.
DIFFCLONE_VNNI_TARGET inline __m512i DpBusd(__m512i acc, __m512i u8, __m512i s8) {
  asm("vpdpbusd %2, %1, %0" : "+v"(acc) : "v"(u8), "v"(s8));
  return acc;
}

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
      _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) acc[r][c] = DpBusd(acc[r][c], b, av[r]);
    }
  }
  if (i < k) {  // Both sides masked: padding contributes nothing.
    const __mmask64 m = ByteMask(k - i);
    __m512i av[MR];
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) av[r] =
        _mm512_maskz_loadu_epi8(m, a + r * lda + i);
    _Pragma("GCC unroll 32") for (int c = 0; c < NR; ++c) {
      const __m512i b = _mm512_maskz_loadu_epi8(m, bt + c * ldb + i);
      _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) acc[r][c] = DpBusd(acc[r][c], b, av[r]);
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
// (f32) or widened row by row into a pack (PackRows); each MR x (16*NV) tile of out is then kept in
// registers while every k broadcasts MR values of A against NV vectors of a B row. B's kKc x N
// panel is reused by every row block from L2 (the two SMT threads share it).

constexpr int kMr = 6;        // Rows per tile: 6 x 4 accumulators + 4 B vectors + 1 broadcast.
constexpr int kNv = 4;        // 16-float vectors per tile row (64 columns).
constexpr int64_t kKc = 256;  // K block: a 256 x 256-column B panel is 256 KB.

// The value a tile's row r starts from (adds its product to): out's (when accumulate), plus
// bias[r] (when bias is not null), else 0. The sum is formed in the order the separate bias pass
// (FillRows / AddRows) had formed it, so fusing the bias changed no result.
inline __attribute__((always_inline)) __m512 TileBase(const float* c, __mmask16 m,
                                                      const float* bias, int r, bool accumulate) {
  const __m512 b = bias != nullptr ? _mm512_set1_ps(bias[r]) : _mm512_setzero_ps();
  return accumulate ? (bias != nullptr ? _mm512_add_ps(_mm512_maskz_loadu_ps(m, c), b)
                                       : _mm512_maskz_loadu_ps(m, c))
                    : b;
}

// pb: kc rows of 64 floats (one 64-column strip of the packed B panel, zero-padded past n).
// A's value for row r and step kk is pa[r * sr + kk * sk]: the pack (sr = kc, sk = 1) or f32
// weights in place (sr = lda, sk = 1), which broadcasts straight from the weight rows.
// A float tile's accumulators from TileBase: c's MR rows of 16 * NV columns (the last vector
// masked by `last`).
template <int MR, int NV>
inline __attribute__((always_inline)) void StartTile(__m512 (&acc)[MR][NV], const float* c,
                                                     int64_t ldc, __mmask16 last, const float* bias,
                                                     bool accumulate) {
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] =
        TileBase(c + r * ldc + 16 * v, v == NV - 1 ? last : __mmask16(0xffff), bias, r, accumulate);
  }
}

// c's rows start from TileBase(bias, accumulate).
template <int MR, int NV>
void BroadcastTile(const float* pa, int64_t sr, int64_t sk, int64_t kc, const float* pb, float* c,
                   int64_t ldc, __mmask16 last, const float* bias, bool accumulate) {
  const float* rows[MR];
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) rows[r] = pa + r * sr;
  __m512 acc[MR][NV];
  StartTile(acc, c, ldc, last, bias, accumulate);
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

// The tile function for mr rows (1..kMr) and nv vectors (1..kNv) of a tile template: Tiles is
// a struct whose `template <int MR, int NV> static constexpr Fn kTile` names it.
template <class Tiles, int MR>
typename Tiles::Fn TileWithRows(int nv) {
  switch (nv) {
    case 1:
      return Tiles::template kTile<MR, 1>;
    case 2:
      return Tiles::template kTile<MR, 2>;
    case 3:
      return Tiles::template kTile<MR, 3>;
    default:
      return Tiles::template kTile<MR, 4>;
  }
}

template <class Tiles>
typename Tiles::Fn TileFor(int mr, int nv) {
  switch (mr) {
    case 1:
      return TileWithRows<Tiles, 1>(nv);
    case 2:
      return TileWithRows<Tiles, 2>(nv);
    case 3:
      return TileWithRows<Tiles, 3>(nv);
    case 4:
      return TileWithRows<Tiles, 4>(nv);
    case 5:
      return TileWithRows<Tiles, 5>(nv);
    default:
      return TileWithRows<Tiles, 6>(nv);
  }
}

struct BroadcastTiles {
  using Fn = void (*)(const float*, int64_t, int64_t, int64_t, const float*, float*, int64_t,
                      __mmask16, const float*, bool);
  template <int MR, int NV>
  static constexpr Fn kTile = BroadcastTile<MR, NV>;
};

// pack[r * kc + kk] = a[r, kk] for r < mr, kk < kc, widened to float (times scale[r] for
// kScaled types: the pack holds the dequantized values). Row by row, as the rows are stored: the
// tile broadcasts from the pack as from f32 rows in place. (Packed k-major, pack[kk * mr + r],
// the widening was a scatter per 16 values, a fifth of an f16 product at B=16.)
template <class E>
void PackRows(const typename E::T* a, int64_t lda, const float* scale, int mr, int64_t kc,
              float* pack) {
  for (int r = 0; r < mr; ++r) {
    const typename E::T* row = a + r * lda;
    float* dst = pack + r * kc;
    const __m512 s = _mm512_set1_ps(E::kScaled ? scale[r] : 1.0f);
    int64_t i = 0;
    for (; i + 16 <= kc; i += 16) {
      const __m512 v = E::Load(row + i);
      _mm512_storeu_ps(dst + i, E::kScaled ? _mm512_mul_ps(v, s) : v);
    }
    if (i < kc) {
      const __mmask16 m = TailMask(kc - i);
      const __m512 v = E::Load(row + i, m);
      _mm512_mask_storeu_ps(dst + i, m, E::kScaled ? _mm512_mul_ps(v, s) : v);
    }
  }
}

template <class E>
void BroadcastRowsT(const void* av, int64_t lda, const float* scale, int64_t k, int64_t m0,
                    int64_t m1, const float* pb, int64_t n, float* out, const float* bias,
                    bool accumulate) {
  const typename E::T* a = static_cast<const typename E::T*>(av);
  alignas(64) float pack[kKc * kMr];
  constexpr int64_t kStrip = 16 * kNv;
  const int64_t npad = (n + kStrip - 1) / kStrip * kStrip;
  for (int64_t k0 = 0; k0 < k; k0 += kKc) {
    const int64_t kc = Min(kKc, k - k0);
    const float* panel = pb + k0 * npad;
    for (int64_t r0 = m0; r0 < m1; r0 += kMr) {
      const int mr = static_cast<int>(Min(kMr, m1 - r0));
      // f32 rows are broadcast in place; other rows are widened into the pack first.
      const float* pa;
      int64_t sr, sk;
      if constexpr (E::kInPlace) {
        pa = reinterpret_cast<const float*>(a + r0 * lda + k0);
        sr = lda;
        sk = 1;
      } else {
        PackRows<E>(a + r0 * lda + k0, lda, E::kScaled ? scale + r0 : nullptr, mr, kc, pack);
        pa = pack;
        sr = kc;
        sk = 1;
      }
      for (int64_t j = 0; j < n; j += kStrip) {
        const int64_t cols = Min(kStrip, n - j);
        const int nv = static_cast<int>((cols + 15) / 16);
        const __mmask16 last = TailMask(cols - 16 * (nv - 1));
        TileFor<BroadcastTiles>(mr, nv)(pa, sr, sk, kc, panel + j * kc, out + r0 * n + j, n, last,
                                        k0 == 0 && bias != nullptr ? bias + r0 : nullptr,
                                        k0 > 0 || accumulate);
      }
    }
  }
}

// ---------------------------------------------------------------------------------------------
// bf16 panel kernel (wide panels of bf16 weights). The broadcast kernel's register blocking with
// VDPBF16PS: the packed panel holds, for each pair of K rows, each column's two values side by
// side (the instruction's operand layout), so one 32-bit broadcast of a weight row's pair meets
// 16 columns' pairs per vector. No horizontal sums and no B^T per column: the dot kernel's
// 3 x 8 tiles read 11 vectors per 24 instructions from a B^T of a few MB, past L2 at batch 16.

// K block: 256 pairs x 64 columns of bf16 pairs is 64 KB of a strip, read from L2 by every row
// block (measured at B=16 and 64: 128 rows slower, 256 to 4096 alike).
constexpr int64_t kBfKc = 512;

// acc[r][v] += the pair of weight row r (two bf16 in an int32) times pair row pbp's vector v.
template <int MR, int NV>
DIFFCLONE_BF16_TARGET inline __attribute__((always_inline)) void PanelStepBf16(
    __m512 (&acc)[MR][NV], const int32_t (&pair)[MR], const uint16_t* pbp) {
  __m512i bv[NV];
  _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) bv[v] = _mm512_load_si512(pbp + 32 * v);
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
    const __m512i av = _mm512_set1_epi32(pair[r]);
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] =
        _mm512_dpbf16_ps(acc[r][v], (__m512bh)av, (__m512bh)bv[v]);
  }
}

// pb: `pairs` rows of 64 columns' pairs (128 bf16 each); a: MR weight rows at its pair 0.
// `odd`: the block's last pair has only its first K row (a's second is past the block).
// c's rows start from TileBase(bias, accumulate).
template <int MR, int NV>
DIFFCLONE_BF16_TARGET void PanelTileBf16(const uint16_t* a, int64_t lda, int64_t pairs, bool odd,
                                         const uint16_t* pb, float* c, int64_t ldc, __mmask16 last,
                                         const float* bias, bool accumulate) {
  __m512 acc[MR][NV];
  StartTile(acc, c, ldc, last, bias, accumulate);
  const int64_t full = odd ? pairs - 1 : pairs;
  int32_t pair[MR];
  for (int64_t p = 0; p < full; ++p) {
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r)
        __builtin_memcpy(&pair[r], a + r * lda + 2 * p, sizeof(int32_t));
    PanelStepBf16<MR, NV>(acc, pair, pb + p * 128);
  }
  if (odd) {  // The pair's second value is 0 on both sides.
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) pair[r] = a[r * lda + 2 * full];
    PanelStepBf16<MR, NV>(acc, pair, pb + full * 128);
  }
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
    _Pragma("GCC unroll 32") for (int v = 0; v < NV - 1; ++v)
        _mm512_storeu_ps(c + r * ldc + 16 * v, acc[r][v]);
    _mm512_mask_storeu_ps(c + r * ldc + 16 * (NV - 1), last, acc[r][NV - 1]);
  }
}

struct PanelTilesBf16 {
  using Fn = void (*)(const uint16_t*, int64_t, int64_t, bool, const uint16_t*, float*, int64_t,
                      __mmask16, const float*, bool);
  template <int MR, int NV>
  static constexpr Fn kTile = PanelTileBf16<MR, NV>;
};

// 16 floats rounded to bf16 as FloatToBf16 (model/gemm.cc) does, in the low half of each lane.
DIFFCLONE_BF16_TARGET inline __m512i RoundToBf16(__m512 x) {
  const __m512i u = _mm512_castps_si512(x);
  const __m512i odd = _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1));
  return _mm512_srli_epi32(_mm512_add_epi32(_mm512_add_epi32(u, _mm512_set1_epi32(0x7fff)), odd),
                           16);
}

// Row blocks of kMr as the broadcast kernel's, 64-column strips, per K block; the first block
// starts from TileBase(bias, accumulate), the others from its sums.
DIFFCLONE_BF16_TARGET void PanelRowsBf16(const uint16_t* a, int64_t lda, int64_t k, int64_t m0,
                                         int64_t m1, const uint16_t* pb, int64_t n, float* out,
                                         const float* bias, bool accumulate) {
  constexpr int64_t kStrip = 16 * kNv;
  const int64_t npad = (n + kStrip - 1) / kStrip * kStrip;
  for (int64_t k0 = 0; k0 < k; k0 += kBfKc) {
    const int64_t kc = Min(kBfKc, k - k0), pairs = (kc + 1) / 2;
    const uint16_t* block = pb + k0 * npad;
    for (int64_t r0 = m0; r0 < m1; r0 += kMr) {
      const int mr = static_cast<int>(Min(kMr, m1 - r0));
      for (int64_t j = 0; j < n; j += kStrip) {
        const int64_t cols = Min(kStrip, n - j);
        const int nv = static_cast<int>((cols + 15) / 16);
        const __mmask16 last = TailMask(cols - 16 * (nv - 1));
        TileFor<PanelTilesBf16>(mr, nv)(a + r0 * lda + k0, lda, pairs, kc % 2 == 1,
                                        block + j / kStrip * pairs * 2 * kStrip, out + r0 * n + j,
                                        n, last, k0 == 0 && bias != nullptr ? bias + r0 : nullptr,
                                        k0 > 0 || accumulate);
      }
    }
  }
}

// ---------------------------------------------------------------------------------------------
// int8 panel kernel (wide panels of int8 weights): the bf16 panel's tiles with VPDPBUSD. The
// panel holds each column's activations quantized to uint8 (its own scale and zero point over
// its whole receptive field, as the dot kernel's B^T rows), four K rows side by side per
// column. A tile sums the whole of K in int32 (exact), so a strip (K x 64 bytes, at most a few
// hundred KB) is read from L2 once per row block; the scales are applied once at the end.

// acc[r][v] += weight row r's four bytes (an int32) times quad row pbp's vector v.
template <int MR, int NV>
DIFFCLONE_VNNI_TARGET inline __attribute__((always_inline)) void PanelStepI8(
    __m512i (&acc)[MR][NV], const int32_t (&quad)[MR], const uint8_t* pbp) {
  __m512i bv[NV];
  _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) bv[v] = _mm512_load_si512(pbp + 64 * v);
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
    const __m512i av = _mm512_set1_epi32(quad[r]);
    _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] = DpBusd(acc[r][v], bv[v], av);
  }
}

// pb: `quads` rows of 64 columns' quads (256 bytes each); a: MR weight rows; `tail`: K's bytes
// in the last quad when K is not a multiple of 4 (0: every quad full). out = TileBase(bias,
// accumulate) + a_scale[r] * col_scale[c] * (sum - col_zero[c] * wsum[r]), as the dot kernel's
// tiles.
// `next` (or null): kMr weight rows to bring into cache meanwhile, a line of each every 16
// quads (the next row block's, read first by its row sums: fetched from memory there, not
// overlapped with any arithmetic, they took a tenth of a B=16 step).
template <int MR, int NV>
DIFFCLONE_VNNI_TARGET void PanelTileI8(const int8_t* a, int64_t lda, const float* a_scale,
                                       const int32_t* wsum, int64_t quads, int tail,
                                       const uint8_t* pb, const float* col_scale,
                                       const int32_t* col_zero, float* c, int64_t ldc,
                                       __mmask16 last, const int8_t* next, const float* bias,
                                       bool accumulate) {
  __m512i acc[MR][NV];
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r)
      _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_si512();
  const int64_t full = tail ? quads - 1 : quads;
  int32_t quad[MR];
  for (int64_t q = 0; q < full; ++q) {
    if (next != nullptr && q % 16 == 0) {
      for (int r = 0; r < kMr; ++r) {
        _mm_prefetch(reinterpret_cast<const char*>(next + r * lda + 4 * q), _MM_HINT_T1);
      }
    }
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r)
        __builtin_memcpy(&quad[r], a + r * lda + 4 * q, sizeof(int32_t));
    PanelStepI8<MR, NV>(acc, quad, pb + q * 256);
  }
  if (tail) {  // Bytes past K are 0 on the weights' side: the activations there do not count.
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
      uint32_t w = 0;
      for (int i = 0; i < tail; ++i) w |= uint32_t(uint8_t(a[r * lda + 4 * full + i])) << (8 * i);
      quad[r] = int32_t(w);
    }
    PanelStepI8<MR, NV>(acc, quad, pb + full * 256);
  }
  _Pragma("GCC unroll 32") for (int v = 0; v < NV; ++v) {
    const __mmask16 m = v == NV - 1 ? last : __mmask16(0xffff);
    const __m512i zero = _mm512_maskz_loadu_epi32(m, col_zero + 16 * v);
    const __m512 scale = _mm512_maskz_loadu_ps(m, col_scale + 16 * v);
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) {
      const __m512i sum =
          _mm512_sub_epi32(acc[r][v], _mm512_mullo_epi32(zero, _mm512_set1_epi32(wsum[r])));
      const __m512 product =
          _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(a_scale[r]), scale), _mm512_cvtepi32_ps(sum));
      float* dst = c + r * ldc + 16 * v;
      _mm512_mask_storeu_ps(dst, m, _mm512_add_ps(TileBase(dst, m, bias, r, accumulate), product));
    }
  }
}

struct PanelTilesI8 {
  using Fn = void (*)(const int8_t*, int64_t, const float*, const int32_t*, int64_t, int,
                      const uint8_t*, const float*, const int32_t*, float*, int64_t, __mmask16,
                      const int8_t*, const float*, bool);
  template <int MR, int NV>
  static constexpr Fn kTile = PanelTileI8<MR, NV>;
};

// sum_k a[r, k] for each of MR rows (VPDPBUSD against ones, masked past k). The rows' sums
// advance together: one chain of dependent VPDPBUSDs at a time left the core waiting on their
// latency, a tenth of an int8 U-Net step at B=16 where a product is one strip wide.
template <int MR>
DIFFCLONE_VNNI_TARGET void WeightRowSums(const int8_t* a, int64_t lda, int64_t k, int32_t* wsum) {
  const __m512i ones = _mm512_set1_epi8(1);
  __m512i w[MR];
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) w[r] = _mm512_setzero_si512();
  for (int64_t i = 0; i < k; i += 64) {
    const __mmask64 m = ByteMask(k - i);
    _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) w[r] =
        DpBusd(w[r], ones, _mm512_maskz_loadu_epi8(m, a + r * lda + i));
  }
  _Pragma("GCC unroll 32") for (int r = 0; r < MR; ++r) wsum[r] = _mm512_reduce_add_epi32(w[r]);
}

DIFFCLONE_VNNI_TARGET void PanelRowsI8(const int8_t* a, int64_t lda, const float* a_scale,
                                       const int32_t* row_sums, int64_t k, int64_t m0, int64_t m1,
                                       const uint8_t* pb, const float* col_scale,
                                       const int32_t* col_zero, int64_t n, float* out,
                                       const float* bias, bool accumulate) {
  constexpr int64_t kStrip = 16 * kNv;
  const int64_t quads = (k + 3) / 4;
  const int tail = static_cast<int>(k % 4);
  for (int64_t r0 = m0; r0 < m1; r0 += kMr) {
    const int mr = static_cast<int>(Min(kMr, m1 - r0));
    int32_t wsum[kMr];
    if (row_sums != nullptr) {
      for (int r = 0; r < mr; ++r) wsum[r] = row_sums[r0 + r];
    } else if (mr == kMr) {
      WeightRowSums<kMr>(a + r0 * lda, lda, k, wsum);
    } else {
      for (int r = 0; r < mr; ++r) WeightRowSums<1>(a + (r0 + r) * lda, lda, k, wsum + r);
    }
    for (int64_t j = 0; j < n; j += kStrip) {
      const int64_t cols = Min(kStrip, n - j);
      const int nv = static_cast<int>((cols + 15) / 16);
      const __mmask16 last = TailMask(cols - 16 * (nv - 1));
      // The first strip brings the next full row block in (a partial one is left alone: its
      // rows may end the matrix).
      const int8_t* next = j == 0 && r0 + 2 * kMr <= m1 ? a + (r0 + kMr) * lda : nullptr;
      TileFor<PanelTilesI8>(mr, nv)(a + r0 * lda, lda, a_scale + r0, wsum, quads, tail,
                                    pb + j * 4 * quads, col_scale + j, col_zero + j,
                                    out + r0 * n + j, n, last, next,
                                    bias != nullptr ? bias + r0 : nullptr, accumulate);
    }
  }
}

// 16 values quantized as QuantizeRowU8 does, in the low byte of each int32 lane.
DIFFCLONE_VNNI_TARGET inline __m512i QuantizeU8Lanes(__m512 v, __m512 inverse, __m512 zero) {
  const __m512 q =
      _mm512_add_ps(_mm512_roundscale_ps(_mm512_mul_ps(v, inverse),
                                         _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC),
                    zero);
  return _mm512_cvtps_epi32(
      _mm512_min_ps(_mm512_max_ps(q, _mm512_setzero_ps()), _mm512_set1_ps(255.0f)));
}

// Quad q's 64 bytes for columns [j, j + 16) from four rows' values.
DIFFCLONE_VNNI_TARGET inline __m512i QuadLanes(const __m512 (&rows)[4], const float* inverse,
                                               const int32_t* zero, int64_t j) {
  const __m512 inv = _mm512_load_ps(inverse + j);
  const __m512 z = _mm512_cvtepi32_ps(_mm512_load_si512(zero + j));
  __m512i packed = _mm512_setzero_si512();
  _Pragma("GCC unroll 4") for (int i = 0; i < 4; ++i) packed =
      _mm512_or_si512(packed, _mm512_slli_epi32(QuantizeU8Lanes(rows[i], inv, z), 8 * i));
  return packed;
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

void PackConvPanel(const float* x, int64_t n, int kernel, int pad, int64_t k, const uint16_t* valid,
                   int64_t r0, int64_t r1, float* pb) {
  constexpr int64_t kStrip = 16 * kNv;
  const int64_t npad = (n + kStrip - 1) / kStrip * kStrip, groups = npad / 16;
  for (int64_t r = r0; r < r1; ++r) {
    // Row r: channel r / kernel at tap r % kernel, in its K block's strips.
    const int64_t tap = r % kernel, k0 = r / kKc * kKc, kc = Min(kKc, k - k0);
    const float* src = x + (r / kernel) * n + (tap - pad);
    const uint16_t* mask = valid + tap * groups;
    float* row = pb + k0 * npad + (r - k0) * kStrip;
    for (int64_t j = 0; j < npad; j += 16) {
      _mm512_store_ps(row + j / kStrip * kc * kStrip + j % kStrip,
                      _mm512_maskz_loadu_ps(mask[j / 16], src + j));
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

int64_t PackedPanelBf16Elements(int64_t k, int64_t n) {
  constexpr int64_t kStrip = 16 * kNv;
  return (k + 1) / 2 * 2 * ((n + kStrip - 1) / kStrip * kStrip);
}

DIFFCLONE_BF16_TARGET void PackConvPanelBf16(const float* x, int64_t n, int kernel, int pad,
                                             int64_t k, const uint16_t* valid, int64_t p0,
                                             int64_t p1, uint16_t* pb) {
  constexpr int64_t kStrip = 16 * kNv;
  const int64_t npad = (n + kStrip - 1) / kStrip * kStrip, groups = npad / 16;
  for (int64_t p = p0; p < p1; ++p) {
    const int64_t k0 = 2 * p / kBfKc * kBfKc, pairs = (Min(kBfKc, k - k0) + 1) / 2;
    uint16_t* dst = pb + k0 * npad + (p - k0 / 2) * 2 * kStrip;
    // Rows 2p and 2p + 1: channel r / kernel at tap r % kernel, x's row shifted by tap - pad
    // (lanes off the batch item's steps are masked off, never read). Past k: zeros.
    const int64_t c0 = 2 * p / kernel, tap0 = 2 * p % kernel;
    const int64_t c1 = (2 * p + 1) / kernel, tap1 = (2 * p + 1) % kernel;
    const bool has1 = 2 * p + 1 < k;
    const float* x0 = x + c0 * n + (tap0 - pad);
    const float* x1 = has1 ? x + c1 * n + (tap1 - pad) : x0;
    const uint16_t* v0 = valid + tap0 * groups;
    const uint16_t* v1 = valid + tap1 * groups;
    for (int64_t j = 0; j < npad; j += 16) {
      const __m512i lo = RoundToBf16(_mm512_maskz_loadu_ps(v0[j / 16], x0 + j));
      const __m512i hi =
          has1 ? RoundToBf16(_mm512_maskz_loadu_ps(v1[j / 16], x1 + j)) : _mm512_setzero_si512();
      _mm512_store_si512(dst + j / kStrip * pairs * 2 * kStrip + 2 * (j % kStrip),
                         _mm512_or_si512(lo, _mm512_slli_epi32(hi, 16)));
    }
  }
}

DIFFCLONE_VNNI_TARGET void ColumnRanges(const float* b, int64_t rows, int64_t n, int64_t j0,
                                        int64_t j1, float* lo, float* hi) {
  for (int64_t j = j0; j < j1; j += 16) {
    const __mmask16 m = j1 - j >= 16 ? __mmask16(0xffff) : TailMask(j1 - j);
    __m512 l = _mm512_setzero_ps(), h = _mm512_setzero_ps();
    for (int64_t r = 0; r < rows; ++r) {
      const __m512 v = _mm512_maskz_loadu_ps(m, b + r * n + j);
      l = _mm512_min_ps(l, v);
      h = _mm512_max_ps(h, v);
    }
    _mm512_mask_storeu_ps(lo + j, m, l);
    _mm512_mask_storeu_ps(hi + j, m, h);
  }
}

int64_t PackedPanelI8Bytes(int64_t k, int64_t n) {
  constexpr int64_t kStrip = 16 * kNv;
  return (k + 3) / 4 * 4 * ((n + kStrip - 1) / kStrip * kStrip);
}

DIFFCLONE_VNNI_TARGET void PackConvPanelI8(const float* x, int64_t n, int kernel, int pad,
                                           int64_t k, const uint16_t* valid, const float* inverse,
                                           const int32_t* zero, int64_t q0, int64_t q1,
                                           uint8_t* pb) {
  constexpr int64_t kStrip = 16 * kNv;
  const int64_t npad = (n + kStrip - 1) / kStrip * kStrip, groups = npad / 16;
  const int64_t quads = (k + 3) / 4;
  for (int64_t q = q0; q < q1; ++q) {
    // Rows 4q..4q+3: channel r / kernel at tap r % kernel (as PackConvPanelBf16); past k: 0.
    const float* src[4];
    const uint16_t* mask[4];
    for (int i = 0; i < 4; ++i) {
      const int64_t r = 4 * q + i, tap = r % kernel;
      src[i] = r < k ? x + (r / kernel) * n + (tap - pad) : nullptr;
      mask[i] = valid + tap * groups;
    }
    for (int64_t j = 0; j < npad; j += 16) {
      __m512 rows[4];
      _Pragma("GCC unroll 4") for (int i = 0; i < 4; ++i) rows[i] =
          src[i] ? _mm512_maskz_loadu_ps(mask[i][j / 16], src[i] + j) : _mm512_setzero_ps();
      _mm512_store_si512(pb + (j / kStrip * quads + q) * 4 * kStrip + 4 * (j % kStrip),
                         QuadLanes(rows, inverse, zero, j));
    }
  }
}

void BroadcastRowsI8(const int8_t* a, int64_t lda, const float* a_scale, const int32_t* row_sums,
                     int64_t k, int64_t m0, int64_t m1, const uint8_t* pb, const float* col_scale,
                     const int32_t* col_zero, int64_t n, float* out, const float* bias,
                     bool accumulate) {
  PanelRowsI8(a, lda, a_scale, row_sums, k, m0, m1, pb, col_scale, col_zero, n, out, bias,
              accumulate);
}

void BroadcastRowsBf16(const uint16_t* a, int64_t lda, int64_t k, int64_t m0, int64_t m1,
                       const uint16_t* pb, int64_t n, float* out, const float* bias,
                       bool accumulate) {
  PanelRowsBf16(a, lda, k, m0, m1, pb, n, out, bias, accumulate);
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
                   int64_t m1, const float* pb, int64_t n, float* out, const float* bias,
                   bool accumulate) {
  switch (type) {
    case kF16:
      return BroadcastRowsT<F16>(a, lda, scale, k, m0, m1, pb, n, out, bias, accumulate);
    case kBF16:
      return BroadcastRowsT<BF16>(a, lda, scale, k, m0, m1, pb, n, out, bias, accumulate);
    case kI8:
      return BroadcastRowsT<I8>(a, lda, scale, k, m0, m1, pb, n, out, bias, accumulate);
    default:
      return BroadcastRowsT<F32>(a, lda, scale, k, m0, m1, pb, n, out, bias, accumulate);
  }
}

}  // namespace diffclone::gemm_avx512
