// The --rps schedule shared by all workers: call k (numbered from 0 across the whole run, in
// the order workers claim them) may start at start + k / rps.
//
// This is ghz's constant pacer: when every worker is busy and the schedule falls behind, the
// late calls start at once on the next free workers instead of being dropped (a token bucket
// that never discards tokens), so the achieved rate is rps for as long as the server keeps
// up, and the shortfall shows in the report's rps when it does not. Claiming a call is one
// atomic increment; the waiting happens outside any lock.
#ifndef DIFFCLONE_CLIENT_LOADGEN_PACER_H_
#define DIFFCLONE_CLIENT_LOADGEN_PACER_H_

#include <chrono>
#include <cstdint>

namespace diffclone::loadgen {

using Clock = std::chrono::steady_clock;

class Pacer {
 public:
  // rps > 0.
  Pacer(double rps, Clock::time_point start) : period_ns_(1e9 / rps), start_(start) {}

  Clock::time_point ReleaseTime(uint64_t k) const {
    // Multiplying (not accumulating) keeps the schedule free of drift over long runs.
    return start_ + std::chrono::nanoseconds(static_cast<int64_t>(period_ns_ * k));
  }

 private:
  double period_ns_;
  Clock::time_point start_;
};

}  // namespace diffclone::loadgen

#endif  // DIFFCLONE_CLIENT_LOADGEN_PACER_H_
