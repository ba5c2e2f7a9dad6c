// MotionStats: how smoothly a sequence of commanded joint targets moves, as a Franka Panda's
// controller judges it. The targets are differentiated tick by tick (finite differences at the
// control rate) into each joint's velocity, acceleration and jerk, whose distribution (p99,
// max of the magnitudes) and excursions beyond the limits (by default the Franka Panda's,
// client/robot/safety_filter.h) it keeps. The fleet harness (sim_client/fleet.h) feeds it the
// targets after the safety filter, what the arm would be sent; eval's summary
// (sim_client/eval_report.h) the policy's targets unfiltered, what a filter would have to change.
#ifndef DIFFCLONE_SIM_CLIENT_MOTION_STATS_H_
#define DIFFCLONE_SIM_CLIENT_MOTION_STATS_H_

#include <array>
#include <cstdint>
#include <span>
#include <vector>

#include <nlohmann/json.hpp>

namespace diffclone::sim {

struct MotionLimits {
  std::vector<double> velocity, acceleration, jerk;  // rad/s, rad/s^2, rad/s^3, per joint.
};
// kFrankaMaxVelocity, kFrankaMaxAcceleration, kFrankaMaxJerk.
MotionLimits FrankaLimits();

struct MotionSummary {
  int64_t ticks = 0;  // Targets differentiated.
  // Per joint, of the magnitudes.
  std::vector<double> velocity_p99{}, velocity_max{};
  std::vector<double> acceleration_p99{}, acceleration_max{};
  std::vector<double> jerk_p99{}, jerk_max{};
  // Ticks on which some joint's velocity, acceleration or jerk was beyond its limit (by more
  // than a relative 1e-6, floating-point noise), in all and per quantity.
  int64_t exceeded_ticks = 0;
  int64_t velocity_exceeded_ticks = 0, acceleration_exceeded_ticks = 0, jerk_exceeded_ticks = 0;
};

// p99_velocity .. max_jerk (per joint), limit_exceeded_ticks and the exceeded ticks per
// quantity: the keys the fleet's and eval's --json use (eval's adds the summary's ticks).
nlohmann::json ToJson(const MotionSummary& summary);

class MotionStats {
 public:
  // `limits`: one value per joint for each quantity; `rate_hz`: ticks per second.
  explicit MotionStats(MotionLimits limits = FrankaLimits(), double rate_hz = 100);

  // A motion that starts at rest at `position` (an episode's start, where the safety filter's
  // MotionState starts): the next target's velocity is taken from it.
  void Start(std::span<const double> position);
  // The next tick's commanded target (as many values as the limits have joints). Without a
  // Start, the first target only starts the motion, at rest.
  void Add(std::span<const double> target);
  // Adds `other`'s samples (another robot's), for a fleet's figures.
  void Merge(const MotionStats& other);

  MotionSummary Summarize() const;
  const MotionLimits& limits() const { return limits_; }

 private:
  enum Quantity { kVelocity, kAcceleration, kJerk };
  MotionLimits limits_;
  double dt_;
  bool started_ = false;
  std::vector<double> position_, velocity_, acceleration_;
  // samples_[quantity][joint]: the magnitude on each tick.
  std::array<std::vector<std::vector<double>>, 3> samples_;
  int64_t ticks_ = 0;
  std::array<int64_t, 3> exceeded_{};
  int64_t exceeded_ticks_ = 0;
};

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_MOTION_STATS_H_
