// Open-loop arrival times (--arrival poisson): each client asks on its own clock, a Poisson
// process of `rate` requests per second, whether or not its earlier calls have been answered.
//
// The gaps are exponential with mean 1/rate, drawn by inversion from a std::mt19937_64 seeded
// through std::seed_seq with (seed, stream): both are fully specified by the C++ standard (the
// library's std::exponential_distribution is not), so a seed gives the same schedule with any
// standard library. `stream` (the client's index) picks one of the seed's independent
// schedules, so clients do not ask in lockstep. Times are kept as the exact running sum, so
// rounding to nanoseconds never drifts.
#ifndef DIFFCLONE_CLIENT_LOADGEN_ARRIVALS_H_
#define DIFFCLONE_CLIENT_LOADGEN_ARRIVALS_H_

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>

namespace diffclone::loadgen {

class PoissonArrivals {
 public:
  // rate > 0, per second.
  PoissonArrivals(double rate, uint64_t seed, uint64_t stream) : mean_gap_ns_(1e9 / rate) {
    std::seed_seq seq{static_cast<uint32_t>(seed), static_cast<uint32_t>(seed >> 32),
                      static_cast<uint32_t>(stream), static_cast<uint32_t>(stream >> 32)};
    engine_.seed(seq);
  }

  // The next arrival, in nanoseconds from the run's start: the first one gap after it, then
  // strictly increasing (a gap that rounds to nothing still advances by 1 ns).
  int64_t Next() {
    // u uniform in [0, 1) from the top 53 bits; -log(1 - u) is Exp(1).
    const double u = static_cast<double>(engine_() >> 11) * 0x1.0p-53;
    sum_ns_ += -std::log1p(-u) * mean_gap_ns_;
    last_ns_ = std::max(last_ns_ + 1, static_cast<int64_t>(std::llround(sum_ns_)));
    return last_ns_;
  }

 private:
  double mean_gap_ns_;
  std::mt19937_64 engine_;
  double sum_ns_ = 0;
  int64_t last_ns_ = 0;
};

}  // namespace diffclone::loadgen

#endif  // DIFFCLONE_CLIENT_LOADGEN_ARRIVALS_H_
