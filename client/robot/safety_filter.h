// The last check between the policy and the arm: every target diffclone_robot sends passes
// through a SafetyFilter. It keeps targets inside the joint limits (less a margin), limits how
// far any joint's target may move in one tick, and refuses non-finite values, so that no
// sample, however wrong, and no jump between chunks reaches the controller.
#ifndef DIFFCLONE_CLIENT_ROBOT_SAFETY_FILTER_H_
#define DIFFCLONE_CLIENT_ROBOT_SAFETY_FILTER_H_

#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace diffclone::robot {

struct JointLimits {
  std::vector<double> lower, upper;  // rad, one per joint.
  std::vector<double> max_velocity;  // rad/s, one per joint, or empty: no per-joint limit.
};

struct SafetyOptions {
  double position_margin = 0.01;  // rad kept clear of each position limit.
  double max_joint_speed = 2.0;   // rad/s for any joint's target (capped by max_velocity).
  double rate_hz = 100;           // Ticks per second: the speed becomes a step per tick.
};

struct FilteredTarget {
  std::vector<double> target;
  bool clamped = false;       // Some joint was outside its limits.
  bool rate_limited = false;  // Some joint moved further than a tick allows.
  bool rejected = false;      // Non-finite or wrong size: the previous target is kept.
};

class SafetyFilter {
 public:
  // INVALID_ARGUMENT, naming the field, for limits that are empty, of different sizes, not
  // lower < upper after the margin, or not finite, and for options that are not positive.
  static absl::StatusOr<SafetyFilter> Create(const JointLimits& limits,
                                             const SafetyOptions& options);

  // The target to send this tick, given the one sent last tick.
  FilteredTarget Apply(std::span<const double> proposed, std::span<const double> previous) const;
  // `q` moved inside the limits: where to hold when the arm starts outside them.
  std::vector<double> Clamp(std::span<const double> q) const;

  int joints() const { return static_cast<int>(lower_.size()); }
  const std::vector<double>& max_step() const { return max_step_; }  // rad per tick.
  const std::vector<double>& lower() const { return lower_; }        // With the margin.
  const std::vector<double>& upper() const { return upper_; }

 private:
  SafetyFilter() = default;
  std::vector<double> lower_, upper_, max_step_;
};

}  // namespace diffclone::robot

#endif  // DIFFCLONE_CLIENT_ROBOT_SAFETY_FILTER_H_
