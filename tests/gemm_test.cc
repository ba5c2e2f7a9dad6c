// GemmAccumulate (model/gemm.h) against a double-precision reference over odd shapes, for every
// stored dtype (int8 with a scale per row included), on the AVX-512 kernels (when the CPU has
// them) and the portable path.
#include "model/gemm.h"

#include <cmath>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"

#include "model/parallel.h"

namespace diffclone {
namespace {

uint16_t ToBFloat16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return static_cast<uint16_t>(u >> 16);  // Truncation: the test compares the stored value.
}

// IEEE half of a value in the normal range (the test draws from N(0, 1)).
uint16_t ToHalf(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  const uint32_t sign = (u >> 16) & 0x8000u;
  const int exp = int((u >> 23) & 0xff) - 127 + 15;
  if (exp <= 0) return static_cast<uint16_t>(sign);  // Flush tiny values to zero.
  return static_cast<uint16_t>(sign | (uint32_t(exp) << 10) | ((u >> 13) & 0x3ff));
}

struct Stored {
  std::vector<float> f32;
  std::vector<uint16_t> half;
  std::vector<int8_t> i8;
  std::vector<float> row_scale;  // i8: one per row.
  WeightMatrix View(DType dtype, int64_t rows, int64_t cols, int64_t ld) const {
    const void* p = dtype == DType::kF32  ? static_cast<const void*>(f32.data())
                    : dtype == DType::kI8 ? static_cast<const void*>(i8.data())
                                          : half.data();
    return WeightMatrix{p, dtype, rows, cols, ld, dtype == DType::kI8 ? row_scale.data() : nullptr};
  }
};

// n values in `rows` rows; i8 values span the whole range [-127, 127], each row its own scale.
Stored MakeStored(DType dtype, size_t n, std::mt19937& rng, int64_t rows = 1) {
  std::normal_distribution<float> d;
  Stored s;
  if (dtype == DType::kI8) {
    std::uniform_int_distribution<int> q(-127, 127);
    std::uniform_real_distribution<float> scale(1e-3f, 0.05f);
    s.i8.resize(n);
    for (int8_t& v : s.i8) v = static_cast<int8_t>(q(rng));
    s.row_scale.resize(size_t(rows));
    for (float& v : s.row_scale) v = scale(rng);
  } else if (dtype == DType::kF32) {
    s.f32.resize(n);
    for (float& v : s.f32) v = d(rng);
  } else {
    s.half.resize(n);
    for (uint16_t& v : s.half) v = dtype == DType::kF16 ? ToHalf(d(rng)) : ToBFloat16(d(rng));
  }
  return s;
}

void ExpectMatches(DType dtype, int64_t m, int64_t k, int64_t n, int64_t pad, GemmKernel kernel,
                   const ParallelFor* parallel) {
  std::mt19937 rng(static_cast<uint32_t>(m * 1000003 + k * 1009 + n));
  std::normal_distribution<float> d;
  // a is a column window [pad, pad + k) of an [m, k + 2 pad] matrix: strided, unaligned rows.
  const int64_t ld = k + 2 * pad;
  const Stored stored = MakeStored(dtype, size_t(m * ld), rng, m);
  const WeightMatrix a = stored.View(dtype, m, ld, ld).Cols(pad, k);
  std::vector<float> b(size_t(k * n)), out(size_t(m * n));
  for (float& v : b) v = d(rng);
  for (float& v : out) v = d(rng);
  // Where the kernel multiplies bf16 weights by bf16-rounded activations (gemm.h), the
  // reference uses the same rounded b: this checks the kernel's sums, not the rounding.
  std::vector<float> bref = b;
  if (dtype == DType::kBF16 && kernel == GemmKernel::kAuto && GemmRoundsBf16Activations()) {
    for (float& v : bref) {
      uint32_t u;
      std::memcpy(&u, &v, sizeof(u));
      u = (u + 0x7fffu + ((u >> 16) & 1u)) & 0xffff0000u;
      std::memcpy(&v, &u, sizeof(u));
    }
  }
  // Likewise int8 weights against activations quantized per column (QuantizeActivationRow).
  if (dtype == DType::kI8 && kernel == GemmKernel::kAuto && k <= kGemmInt8DotMaxK &&
      GemmQuantizesInt8Activations()) {
    std::vector<float> column(static_cast<size_t>(k));
    std::vector<uint8_t> q(static_cast<size_t>(k));
    for (int64_t j = 0; j < n; ++j) {
      for (int64_t l = 0; l < k; ++l) column[l] = b[l * n + j];
      float s;
      int32_t z;
      QuantizeActivationRow(column.data(), k, q.data(), &s, &z);
      for (int64_t l = 0; l < k; ++l) bref[l * n + j] = s * float(int(q[l]) - z);
    }
  }
  std::vector<double> expect(out.begin(), out.end());
  double scale = 0;
  for (int64_t i = 0; i < m; ++i) {
    for (int64_t j = 0; j < n; ++j) {
      double s = 0, mag = 0;
      for (int64_t l = 0; l < k; ++l) {
        s += double(a.At(i, l)) * bref[l * n + j];
        mag += std::abs(double(a.At(i, l)) * bref[l * n + j]);
      }
      expect[i * n + j] += s;
      scale = std::max(scale, mag);
    }
  }
  GemmAccumulate(a, b.data(), n, out.data(), parallel, kernel);
  for (int64_t i = 0; i < m * n; ++i) {
    ASSERT_NEAR(out[i], expect[i], 1e-5 * (1 + scale))
        << "dtype=" << DTypeName(dtype) << " m=" << m << " k=" << k << " n=" << n << " pad=" << pad
        << " kernel=" << int(kernel) << " at " << i;
  }
}

TEST(GemmTest, Bf16OnBothSidesOfTheDotKernelWidth) {
  for (int64_t n : {kGemmBf16DotMaxColumns, kGemmBf16DotMaxColumns + 1}) {
    ExpectMatches(DType::kBF16, /*m=*/7, /*k=*/33, n, /*pad=*/1, GemmKernel::kAuto, nullptr);
  }
}

// The bf16 panel kernel (wider products): K across its blocks and odd (a pair's second row
// zero), N across its 16-column vectors and 64-column strips, M across its 6-row tiles.
TEST(GemmTest, Bf16PanelAcrossItsBlocksStripsAndTiles) {
  for (int64_t k : {511, 512, 513, 1025}) {
    for (int64_t n : {17, 63, 64, 65, 200}) {
      for (int64_t m : {6, 7, 13}) {
        ExpectMatches(DType::kBF16, m, k, n, /*pad=*/1, GemmKernel::kAuto, nullptr);
      }
    }
  }
}

// A convolution's columns packed straight from its input are its im2col matrix's, to the bit,
// for every panel (bf16, int8 with its codes over each receptive field, and the broadcast
// kernel's float panel for f32 and f16 weights): taps off either end of every batch item read
// zero, at step counts below, at and above one 16-column vector, and over the bf16 and float
// panels' K blocks (5 x 110 rows); and the bias their tiles add as they write.
TEST(GemmTest, ConvolutionColumnsAreTheirIm2col) {
  std::mt19937 rng(11);
  std::normal_distribution<float> d;
  struct Case {
    int channels, batch, t, kernel, pad;
  };
  for (DType dtype : {DType::kF32, DType::kF16, DType::kBF16, DType::kI8}) {
    for (const Case& c : {Case{110, 4, 16, 5, 2}, Case{7, 9, 8, 5, 2}, Case{33, 8, 4, 3, 1},
                          Case{20, 17, 2, 3, 1}, Case{64, 2, 32, 5, 2}, Case{16, 5, 16, 1, 0}}) {
      const int64_t n = int64_t(c.batch) * c.t, k = int64_t(c.channels) * c.kernel, m = 13;
      std::vector<float> x(size_t(c.channels * n)), cols(size_t(k * n), 0.0f);
      for (float& v : x) v = d(rng);
      for (int ch = 0; ch < c.channels; ++ch) {
        for (int tap = 0; tap < c.kernel; ++tap) {
          for (int64_t j = 0; j < n; ++j) {
            const int64_t step = j % c.t + tap - c.pad;
            if (step >= 0 && step < c.t)
              cols[(ch * c.kernel + tap) * n + j] = x[ch * n + j + tap - c.pad];
          }
        }
      }
      const Stored stored = MakeStored(dtype, size_t(m * k), rng, m);
      const WeightMatrix a = stored.View(dtype, m, k, k);
      std::vector<float> want(size_t(m * n), 0.25f), got = want;
      GemmAccumulate(a, cols.data(), n, want.data());
      const ConvColumns columns{x.data(), c.channels, n, c.t, c.kernel, c.pad};
      if (!GemmConvColumns(a, columns, GemmOut{got.data()})) {
        EXPECT_FALSE(GemmUsesAvx512());
        continue;
      }
      const std::string where = absl::StrCat(DTypeName(dtype), " channels ", c.channels, " batch ",
                                             c.batch, " t ", c.t, " kernel ", c.kernel);
      EXPECT_EQ(got, want) << where;
      // The bias goes in with the product, as a separate pass before it had put it in: over
      // out's contents (accumulate) or instead of them (never read: NaN there stays out), with
      // the int8 rows' sums summed per product or precomputed (SumRows), to the bit.
      std::vector<float> bias(static_cast<size_t>(m));
      for (float& v : bias) v = d(rng);
      WeightMatrix with_sums = a;
      with_sums.SumRows();
      const WeightMatrix& summed = with_sums;
      EXPECT_EQ(summed.row_sums != nullptr, dtype == DType::kI8);
      for (const WeightMatrix* weights : {&a, &summed}) {
        for (bool accumulate : {false, true}) {
          std::vector<float> want_b(size_t(m * n));
          for (int64_t r = 0; r < m; ++r) {
            for (int64_t j = 0; j < n; ++j)
              want_b[r * n + j] = (accumulate ? 0.25f : 0.0f) + bias[r];
          }
          GemmAccumulate(a, cols.data(), n, want_b.data());
          std::vector<float> got_b(size_t(m * n), accumulate ? 0.25f : std::nanf(""));
          ASSERT_TRUE(
              GemmConvColumns(*weights, columns, GemmOut{got_b.data(), bias.data(), accumulate}));
          EXPECT_EQ(got_b, want_b) << where << " accumulate " << accumulate << " row sums "
                                   << (weights->row_sums != nullptr);
        }
      }
    }
  }
  // Widths the dot kernels take are left to the caller.
  const Stored f32 = MakeStored(DType::kF32, 16 * 5, rng, 16);
  std::vector<float> x(5 * 64, 1.0f), out(16 * 64, 0.0f);
  EXPECT_FALSE(GemmConvColumns(f32.View(DType::kF32, 16, 5, 5),
                               ConvColumns{x.data(), 1, 16, 16, 5, 2}, GemmOut{out.data()}));
  const Stored bf16 = MakeStored(DType::kBF16, 16 * 5, rng, 16);
  EXPECT_FALSE(GemmConvColumns(bf16.View(DType::kBF16, 16, 5, 5),
                               ConvColumns{x.data(), 1, kGemmBf16DotMaxColumns, 16, 5, 2},
                               GemmOut{out.data()}));
}

// The int8 dot kernel (VPDPBUSD) and the widening kernels either side of its width, and K
// across its 64-byte steps (tails of 1..63 bytes).
TEST(GemmTest, Int8OnBothSidesOfTheDotKernelWidth) {
  for (int64_t n : {kGemmInt8DotMaxColumns, kGemmInt8DotMaxColumns + 1}) {
    ExpectMatches(DType::kI8, /*m=*/7, /*k=*/33, n, /*pad=*/1, GemmKernel::kAuto, nullptr);
  }
  for (int64_t k : {63, 64, 65, 127, 128, 129, 1000}) {
    ExpectMatches(DType::kI8, /*m=*/11, k, /*n=*/9, /*pad=*/2, GemmKernel::kAuto, nullptr);
  }
}

// Activations quantize over their range with zero included and exact; AVX-512's rows (TransposedB
// kI8) are QuantizeActivationRow's, bit for bit, at any length.
TEST(GemmTest, ActivationRowsQuantizeOverTheirRange) {
  const std::vector<float> values = {0.0f, 1.0f, -0.5f, 2.0f, 0.3f};
  std::vector<uint8_t> q(values.size());
  float scale = 0;
  int32_t zero = -1;
  QuantizeActivationRow(values.data(), int64_t(values.size()), q.data(), &scale, &zero);
  EXPECT_FLOAT_EQ(scale, 2.5f / 255.0f);
  EXPECT_EQ(zero, 51);
  EXPECT_EQ(q, (std::vector<uint8_t>{51, 153, 0, 255, 82}));
  const std::vector<float> zeros(5, 0.0f);
  QuantizeActivationRow(zeros.data(), 5, q.data(), &scale, &zero);
  EXPECT_EQ(scale, 1.0f);
  EXPECT_EQ(zero, 0);
  EXPECT_EQ(q, std::vector<uint8_t>(5, 0));
  const std::vector<float> positive = {0.5f, 1.0f};  // The range starts at 0: zero point 0.
  QuantizeActivationRow(positive.data(), 2, q.data(), &scale, &zero);
  EXPECT_EQ(zero, 0);
  EXPECT_EQ(q[1], 255);

  if (TransposedB::For(WeightMatrix{nullptr, DType::kI8, 1, 100, 100}, 4) !=
      TransposedB::Layout::kI8) {
    return;
  }
  std::mt19937 rng(3);
  std::normal_distribution<float> d(0.3f, 1.0f);
  for (int64_t k : {1, 15, 16, 17, 100}) {
    std::vector<float> row(static_cast<size_t>(k));
    for (float& v : row) v = d(rng);
    TransposedB bt;
    bt.Reset(TransposedB::Layout::kI8, k, 1);
    bt.SetRow(0, row.data());
    std::vector<uint8_t> want(static_cast<size_t>(k));
    QuantizeActivationRow(row.data(), k, want.data(), &scale, &zero);
    EXPECT_EQ(bt.row_scales()[0], scale) << k;
    EXPECT_EQ(bt.row_zeros()[0], zero) << k;
    EXPECT_EQ(std::vector<uint8_t>(bt.u8(), bt.u8() + k), want) << k;
  }
}

TEST(GemmTest, MatchesReferenceOnOddShapes) {
  for (GemmKernel kernel : {GemmKernel::kAuto, GemmKernel::kPortable}) {
    for (DType dtype : {DType::kF32, DType::kF16, DType::kBF16, DType::kI8}) {
      for (int64_t m : {1, 2, 5, 7, 13, 31, 67}) {
        for (int64_t k : {1, 3, 15, 16, 17, 40, 300}) {
          for (int64_t n : {1, 3, 4, 7, 8, 9, 16, 17, 33, 64, 70, 130}) {
            ExpectMatches(dtype, m, k, n, /*pad=*/(m + k) % 3, kernel, nullptr);
          }
        }
      }
    }
  }
}

TEST(GemmTest, ParallelSplitsMatch) {
  ThreadPool pool(3);
  const ParallelFor parallel = pool.AsParallelFor();
  for (GemmKernel kernel : {GemmKernel::kAuto, GemmKernel::kPortable}) {
    for (DType dtype : {DType::kF32, DType::kBF16, DType::kI8}) {
      for (int64_t n : {4, 16, 64, 100}) {
        ExpectMatches(dtype, 257, 600, n, 1, kernel, &parallel);
        ExpectMatches(dtype, 1000, 261, n, 0, kernel, &parallel);
      }
    }
  }
}

// The AVX-512 kernels sum every element in the same order however the rows are split, so
// results are identical (Eigen's portable path blocks differently for fewer rows).
TEST(GemmTest, ParallelIsBitIdenticalToSerial) {
  if (!GemmUsesAvx512()) GTEST_SKIP() << "AVX-512 kernels not in use";
  ThreadPool pool(2);
  const ParallelFor parallel = pool.AsParallelFor();
  std::mt19937 rng(7);
  for (DType dtype : {DType::kF32, DType::kF16, DType::kBF16, DType::kI8}) {
    for (int64_t n : {4, 16, 64}) {
      const int64_t m = 301, k = 517;
      const Stored stored = MakeStored(dtype, size_t(m * k), rng, m);
      const WeightMatrix a = stored.View(dtype, m, k, k);
      std::vector<float> b(size_t(k * n), 0.5f), serial(size_t(m * n), 0.0f), split = serial;
      for (size_t i = 0; i < b.size(); ++i) b[i] = float(i % 13) - 6.0f;
      GemmAccumulate(a, b.data(), n, serial.data());
      GemmAccumulate(a, b.data(), n, split.data(), &parallel);
      EXPECT_EQ(serial, split) << DTypeName(dtype) << " n=" << n;
    }
  }
}

TEST(GemmTest, ReportsKernel) {
  std::printf("AVX-512 kernels %s; bf16 dot %s; int8 dot (VNNI) %s\n",
              GemmUsesAvx512() ? "in use" : "not available",
              GemmRoundsBf16Activations() ? "in use" : "off",
              GemmQuantizesInt8Activations() ? "in use" : "off");
}

}  // namespace
}  // namespace diffclone
