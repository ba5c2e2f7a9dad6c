// Seeded Gaussian noise for the samplers. Own generator (splitmix64 + Box-Muller) rather than
// std::normal_distribution, whose output the C++ standard leaves to the library: a seed must
// give the same actions on every build of the server.
#ifndef DIFFCLONE_MODEL_NOISE_H_
#define DIFFCLONE_MODEL_NOISE_H_

#include <cstdint>

namespace diffclone {

class GaussianNoise {
 public:
  explicit GaussianNoise(uint64_t seed) : state_(seed) {}
  // Fills out[0..n) with independent N(0, 1) draws, continuing the sequence.
  void Fill(float* out, int64_t n);

 private:
  uint64_t NextU64();
  uint64_t state_;
  bool has_spare_ = false;
  float spare_ = 0;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_NOISE_H_
