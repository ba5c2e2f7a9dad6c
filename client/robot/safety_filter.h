// The last check between the policy and the arm: every target diffclone_robot sends passes
// through a SafetyFilter. It keeps targets inside the joint limits (less a margin), refuses
// non-finite values, and shapes the motion so that the commanded targets, differentiated tick
// by tick, stay within each joint's velocity, acceleration and jerk limits: what a Franka's
// controller checks before it stops the arm with a reflex error, and what libfranka's own rate
// limiter (franka::limitRate) clips. The defaults are the Franka Panda's documented limits.
//
// Unlike limitRate, which clips the velocity that the next target asks for and so rings around
// a target that jumped, the filter tracks the target with a velocity it can brake from: the
// target's own velocity, plus a correction toward it no faster than what the acceleration limit
// can stop within the remaining distance. A target that moves within the limits passes
// unchanged; a jump (a new chunk that starts elsewhere) is reached smoothly, without overshoot.
#ifndef DIFFCLONE_CLIENT_ROBOT_SAFETY_FILTER_H_
#define DIFFCLONE_CLIENT_ROBOT_SAFETY_FILTER_H_

#include <array>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace diffclone::robot {

// The Franka Panda's joint limits (Franka's "Robot and interface specifications").
inline constexpr std::array<double, 7> kFrankaMaxVelocity = {2.175, 2.175, 2.175, 2.175,
                                                             2.61,  2.61,  2.61};  // rad/s
inline constexpr std::array<double, 7> kFrankaMaxAcceleration = {15, 7.5, 10, 12.5,
                                                                 15, 20,  20};  // rad/s^2
inline constexpr std::array<double, 7> kFrankaMaxJerk = {7500, 3750,  5000, 6250,
                                                         7500, 10000, 10000};  // rad/s^3

// What the robot reports of itself (RobotInfo).
struct JointLimits {
  std::vector<double> lower, upper;  // rad, one per joint.
  std::vector<double> max_velocity;  // rad/s, one per joint, or empty: no per-joint limit.
};

struct SafetyOptions {
  double position_margin = 0.01;  // rad kept clear of each position limit.
  // true (the default, --motion_limits franka): velocity, acceleration and jerk limits, and a
  // hold that brakes (the Franka profile below): what a Franka's controller would accept.
  // false (--motion_limits velocity): the velocity limit alone, per tick, and a hold that stops
  // the target dead, as diffclone_robot did before chunks continued the motion (docs/hardware.md,
  // "Safety"); its commanded accelerations reach hundreds of rad/s^2.
  bool limit_acceleration = true;
  // rad/s for every joint, on top of the per-joint limits; 0: none.
  double max_joint_speed = 2.0;
  // Per joint; empty: the Franka Panda's (for a 7-joint arm; any other arm must name its own),
  // except max_velocity without limit_acceleration, which is then unlimited. The velocity is
  // also capped by JointLimits::max_velocity and max_joint_speed.
  std::vector<double> max_velocity;      // rad/s
  std::vector<double> max_acceleration;  // rad/s^2
  std::vector<double> max_jerk;          // rad/s^3
  double rate_hz = 100;                  // Ticks per second.
};

// Where the commanded motion is: the last target sent, its velocity and acceleration (finite
// differences over the ticks), and the last target the policy proposed. The control loop keeps
// one per session; SafetyFilter::Start makes it.
struct MotionState {
  std::vector<double> position, velocity, acceleration;
  std::vector<double> proposed;  // The last proposed target, inside the position limits.
};

struct FilteredTarget {
  std::vector<double> target;
  bool clamped = false;       // Some joint's proposed target was outside its limits.
  bool rate_limited = false;  // The motion limits changed the target (beyond 1e-9 rad).
  bool rejected = false;      // Non-finite or wrong size: the filter held instead.
};

class SafetyFilter {
 public:
  // INVALID_ARGUMENT, naming the field, for limits or options that are empty where needed, of
  // the wrong size, not lower < upper after the margin, not finite or not positive.
  static absl::StatusOr<SafetyFilter> Create(const JointLimits& limits,
                                             const SafetyOptions& options);

  // The motion at rest at `measured`, moved inside the limits' margin.
  MotionState Start(std::span<const double> measured) const;
  // This tick's target toward `proposed`; advances `state`.
  FilteredTarget Apply(std::span<const double> proposed, MotionState* state) const;
  // This tick's target when there is nothing to follow (no chunk, a lost server): the arm
  // brakes as hard as the limits allow and stays where it stops. Advances `state`.
  FilteredTarget Hold(MotionState* state) const;

  int joints() const { return static_cast<int>(lower_.size()); }
  const std::vector<double>& lower() const { return lower_; }  // With the margin.
  const std::vector<double>& upper() const { return upper_; }
  const std::vector<double>& max_velocity() const { return max_velocity_; }  // Effective.
  const std::vector<double>& max_acceleration() const { return max_acceleration_; }
  const std::vector<double>& max_jerk() const { return max_jerk_; }

 private:
  SafetyFilter() = default;
  // One tick toward the velocity `desired` (per joint), within the limits.
  FilteredTarget Step(const std::vector<double>& desired, MotionState* state) const;

  std::vector<double> lower_, upper_, max_velocity_, max_acceleration_, max_jerk_;
  bool limit_acceleration_ = false;
  double dt_ = 0.01;
};

}  // namespace diffclone::robot

#endif  // DIFFCLONE_CLIENT_ROBOT_SAFETY_FILTER_H_
