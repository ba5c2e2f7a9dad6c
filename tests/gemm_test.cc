// GemmAccumulate (model/gemm.h) against a double-precision reference over odd shapes, for every
// stored dtype, on the AVX-512 kernels (when the CPU has them) and the portable path.
#include "model/gemm.h"

#include <cmath>
#include <cstring>
#include <random>
#include <vector>

#include <gtest/gtest.h>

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
  WeightMatrix View(DType dtype, int64_t rows, int64_t cols, int64_t ld) const {
    const void* p = dtype == DType::kF32 ? static_cast<const void*>(f32.data()) : half.data();
    return WeightMatrix{p, dtype, rows, cols, ld};
  }
};

Stored MakeStored(DType dtype, size_t n, std::mt19937& rng) {
  std::normal_distribution<float> d;
  Stored s;
  if (dtype == DType::kF32) {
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
  const Stored stored = MakeStored(dtype, size_t(m * ld), rng);
  const WeightMatrix a = stored.View(dtype, m, ld, ld).Cols(pad, k);
  std::vector<float> b(size_t(k * n)), out(size_t(m * n));
  for (float& v : b) v = d(rng);
  for (float& v : out) v = d(rng);
  // Where the kernel multiplies bf16 weights by bf16-rounded activations (gemm.h), the
  // reference uses the same rounded b: this checks the kernel's sums, not the rounding.
  std::vector<float> bref = b;
  if (dtype == DType::kBF16 && kernel == GemmKernel::kAuto && n <= kGemmBf16DotMaxColumns &&
      GemmRoundsBf16Activations()) {
    for (float& v : bref) {
      uint32_t u;
      std::memcpy(&u, &v, sizeof(u));
      u = (u + 0x7fffu + ((u >> 16) & 1u)) & 0xffff0000u;
      std::memcpy(&v, &u, sizeof(u));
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

TEST(GemmTest, MatchesReferenceOnOddShapes) {
  for (GemmKernel kernel : {GemmKernel::kAuto, GemmKernel::kPortable}) {
    for (DType dtype : {DType::kF32, DType::kF16, DType::kBF16}) {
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
    for (DType dtype : {DType::kF32, DType::kBF16}) {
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
  for (int64_t n : {4, 16, 64}) {
    const int64_t m = 301, k = 517;
    const Stored stored = MakeStored(DType::kBF16, size_t(m * k), rng);
    const WeightMatrix a = stored.View(DType::kBF16, m, k, k);
    std::vector<float> b(size_t(k * n), 0.5f), serial(size_t(m * n), 0.0f), split = serial;
    for (size_t i = 0; i < b.size(); ++i) b[i] = float(i % 13) - 6.0f;
    GemmAccumulate(a, b.data(), n, serial.data());
    GemmAccumulate(a, b.data(), n, split.data(), &parallel);
    EXPECT_EQ(serial, split) << "n=" << n;
  }
}

TEST(GemmTest, ReportsKernel) {
  std::printf("AVX-512 kernels %s\n", GemmUsesAvx512() ? "in use" : "not available");
}

}  // namespace
}  // namespace diffclone
