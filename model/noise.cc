#include "model/noise.h"

#include <cmath>
#include <numbers>

namespace diffclone {

uint64_t GaussianNoise::NextU64() {
  uint64_t z = (state_ += 0x9e3779b97f4a7c15ull);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  return z ^ (z >> 31);
}

void GaussianNoise::Fill(float* out, int64_t n) {
  for (int64_t i = 0; i < n; ++i) {
    if (has_spare_) {
      out[i] = spare_;
      has_spare_ = false;
      continue;
    }
    // u1 in (0, 1], u2 in [0, 1): 53-bit uniforms, so log(u1) is finite.
    const double u1 = (double(NextU64() >> 11) + 1.0) * 0x1.0p-53;
    const double u2 = double(NextU64() >> 11) * 0x1.0p-53;
    const double r = std::sqrt(-2.0 * std::log(u1));
    const double a = 2.0 * std::numbers::pi * u2;
    out[i] = static_cast<float>(r * std::cos(a));
    spare_ = static_cast<float>(r * std::sin(a));
    has_spare_ = true;
  }
}

}  // namespace diffclone
