#include "client/robot/safety_filter.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "absl/strings/str_cat.h"

namespace diffclone::robot {
namespace {

// `values` (one per joint) for `field`, or the Franka profile when it is empty and the arm has
// its 7 joints.
absl::StatusOr<std::vector<double>> PerJoint(const std::vector<double>& values,
                                             const std::array<double, 7>& franka, size_t joints,
                                             const char* field) {
  if (values.empty()) {
    if (joints != franka.size()) {
      return absl::InvalidArgumentError(
          absl::StrCat(field, ": the default is the Franka Panda's 7 joints; this arm has ", joints,
                       ", so give one value per joint"));
    }
    return std::vector<double>(franka.begin(), franka.end());
  }
  if (values.size() != joints) {
    return absl::InvalidArgumentError(
        absl::StrCat(field, ": ", values.size(), " values for ", joints, " joints"));
  }
  for (size_t j = 0; j < joints; ++j) {
    if (!(values[j] > 0) || !std::isfinite(values[j])) {
      return absl::InvalidArgumentError(
          absl::StrCat(field, "[", j, "]: ", values[j], " is not positive"));
    }
  }
  return values;
}

// The speed v from which a joint can still stop within `distance` (>= 0), this tick's motion
// included: braking at the acceleration limit a over whole ticks of dt, after the jerk limit j
// has turned the acceleration around (up to 2a/j), covers v^2 / 2a + v (dt/2 + 2a/j), so
// v = sqrt(c^2 + 2a distance) - c with c = a (dt/2 + 2a/j).
double BrakingSpeed(double distance, double a_max, double j_max, double dt) {
  const double c = a_max * (dt / 2 + 2 * a_max / j_max);
  return std::sqrt(c * c + 2 * a_max * std::max(distance, 0.0)) - c;
}

}  // namespace

absl::StatusOr<SafetyFilter> SafetyFilter::Create(const JointLimits& limits,
                                                  const SafetyOptions& options) {
  const size_t n = limits.lower.size();
  if (n == 0) return absl::InvalidArgumentError("joint_lower: no joints");
  if (limits.upper.size() != n) {
    return absl::InvalidArgumentError(
        absl::StrCat("joint_upper: ", limits.upper.size(), " values for ", n, " joints"));
  }
  if (!limits.max_velocity.empty() && limits.max_velocity.size() != n) {
    return absl::InvalidArgumentError(absl::StrCat(
        "max_joint_velocity: ", limits.max_velocity.size(), " values for ", n, " joints"));
  }
  if (!(options.position_margin >= 0) || !std::isfinite(options.position_margin)) {
    return absl::InvalidArgumentError(
        absl::StrCat("position_margin: ", options.position_margin, " is not >= 0"));
  }
  if (!(options.max_joint_speed >= 0) || !std::isfinite(options.max_joint_speed)) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_joint_speed: ", options.max_joint_speed, " is not >= 0"));
  }
  if (!(options.rate_hz > 0) || !std::isfinite(options.rate_hz)) {
    return absl::InvalidArgumentError(
        absl::StrCat("rate_hz: ", options.rate_hz, " is not positive"));
  }
  SafetyFilter filter;
  filter.dt_ = 1.0 / options.rate_hz;
  filter.limit_acceleration_ = options.limit_acceleration;
  absl::StatusOr<std::vector<double>> velocity =
      std::vector<double>(n, std::numeric_limits<double>::infinity());
  if (options.limit_acceleration || !options.max_velocity.empty()) {
    velocity = PerJoint(options.max_velocity, kFrankaMaxVelocity, n, "max_velocity");
  }
  if (!velocity.ok()) return velocity.status();
  if (options.limit_acceleration) {
    auto acceleration =
        PerJoint(options.max_acceleration, kFrankaMaxAcceleration, n, "max_acceleration");
    if (!acceleration.ok()) return acceleration.status();
    auto jerk = PerJoint(options.max_jerk, kFrankaMaxJerk, n, "max_jerk");
    if (!jerk.ok()) return jerk.status();
    filter.max_acceleration_ = *std::move(acceleration);
    filter.max_jerk_ = *std::move(jerk);
  } else {
    filter.max_acceleration_.assign(n, std::numeric_limits<double>::infinity());
    filter.max_jerk_.assign(n, std::numeric_limits<double>::infinity());
  }
  for (size_t j = 0; j < n; ++j) {
    const double lo = limits.lower[j] + options.position_margin;
    const double hi = limits.upper[j] - options.position_margin;
    if (!std::isfinite(lo) || !std::isfinite(hi) || !(lo < hi)) {
      return absl::InvalidArgumentError(
          absl::StrCat("joint ", j, ": limits [", limits.lower[j], ", ", limits.upper[j],
                       "] leave nothing inside a margin of ", options.position_margin));
    }
    double speed = (*velocity)[j];
    if (options.max_joint_speed > 0) speed = std::min(speed, options.max_joint_speed);
    if (!limits.max_velocity.empty()) {
      const double v = limits.max_velocity[j];
      if (!(v > 0) || !std::isfinite(v)) {
        return absl::InvalidArgumentError(
            absl::StrCat("max_joint_velocity[", j, "]: ", v, " is not positive"));
      }
      speed = std::min(speed, v);
    }
    if (!std::isfinite(speed)) {
      return absl::InvalidArgumentError(absl::StrCat(
          "joint ", j, ": no velocity limit (the bridge gives none, and neither do the options)"));
    }
    filter.lower_.push_back(lo);
    filter.upper_.push_back(hi);
    filter.max_velocity_.push_back(speed);
  }
  return filter;
}

MotionState SafetyFilter::Start(std::span<const double> measured) const {
  MotionState state;
  state.position.assign(measured.begin(), measured.end());
  state.position.resize(lower_.size(), 0.0);
  for (size_t j = 0; j < lower_.size(); ++j) {
    state.position[j] = std::clamp(state.position[j], lower_[j], upper_[j]);
  }
  state.velocity.assign(lower_.size(), 0.0);
  state.acceleration.assign(lower_.size(), 0.0);
  state.proposed = state.position;
  return state;
}

FilteredTarget SafetyFilter::Step(const std::vector<double>& desired, MotionState* state) const {
  FilteredTarget out;
  out.target.resize(lower_.size());
  if (!limit_acceleration_) {  // `desired` is within the velocity limit: one tick of it.
    for (size_t j = 0; j < lower_.size(); ++j) {
      const double q = std::clamp(state->position[j] + desired[j] * dt_, lower_[j], upper_[j]);
      const double v = (q - state->position[j]) / dt_;
      state->acceleration[j] = (v - state->velocity[j]) / dt_;
      state->velocity[j] = v;
      state->position[j] = q;
      out.target[j] = q;
    }
    return out;
  }
  for (size_t j = 0; j < lower_.size(); ++j) {
    const double v_max = max_velocity_[j], a_max = max_acceleration_[j], j_max = max_jerk_[j];
    const double q0 = state->position[j], v0 = state->velocity[j], a0 = state->acceleration[j];
    // Never toward a position limit faster than the joint can stop before it.
    const double v_wanted =
        std::clamp(desired[j], -std::min(v_max, BrakingSpeed(q0 - lower_[j], a_max, j_max, dt_)),
                   std::min(v_max, BrakingSpeed(upper_[j] - q0, a_max, j_max, dt_)));
    // The acceleration that reaches it this tick, within the jerk limit, then within the
    // acceleration limit: near the velocity limit, no more than the jerk limit can take back
    // before the velocity passes it (libfranka's bound), and never past the velocity limit
    // within the tick (which libfranka's bound alone allows at ticks longer than amax / jmax).
    double a = std::clamp((v_wanted - v0) / dt_, a0 - j_max * dt_, a0 + j_max * dt_);
    const double a_hi = std::min({a_max, j_max / a_max * (v_max - v0), (v_max - v0) / dt_});
    const double a_lo = std::max({-a_max, j_max / a_max * (-v_max - v0), (-v_max - v0) / dt_});
    a = std::clamp(a, std::min(a_lo, a_hi), std::max(a_lo, a_hi));
    double v = v0 + a * dt_;
    double q = q0 + v * dt_;
    // The position limits are hard, even when stopping at them takes more than the
    // acceleration limit (the targets toward them are clamped, so only an overshoot gets here).
    if (q < lower_[j] || q > upper_[j]) {
      q = std::clamp(q, lower_[j], upper_[j]);
      v = (q - q0) / dt_;
      a = (v - v0) / dt_;
    }
    state->position[j] = q;
    state->velocity[j] = v;
    state->acceleration[j] = a;
    out.target[j] = q;
  }
  return out;
}

FilteredTarget SafetyFilter::Apply(std::span<const double> proposed, MotionState* state) const {
  const size_t n = lower_.size();
  bool valid = proposed.size() == n;
  for (size_t j = 0; valid && j < n; ++j) valid = std::isfinite(proposed[j]);
  if (!valid) {
    FilteredTarget held = Hold(state);
    held.rejected = true;
    return held;
  }
  std::vector<double> target(n), desired(n);
  bool clamped = false;
  for (size_t j = 0; j < n; ++j) {
    target[j] = std::clamp(proposed[j], lower_[j], upper_[j]);
    clamped |= target[j] != proposed[j];
    if (!limit_acceleration_) {  // The velocity limit alone: no more than a tick's worth.
      desired[j] =
          std::clamp((target[j] - state->position[j]) / dt_, -max_velocity_[j], max_velocity_[j]);
      continue;
    }
    // The target's own velocity, plus a correction for how far the motion lags the previous
    // target: no faster than the speed from which braking stops within that distance, so that a
    // jump is reached without overshoot. On track, the correction is 0 and the target passes
    // unchanged.
    const double follow =
        std::clamp((target[j] - state->proposed[j]) / dt_, -max_velocity_[j], max_velocity_[j]);
    const double lag = state->proposed[j] - state->position[j];
    const double catch_up = std::min(
        std::abs(lag) / dt_, BrakingSpeed(std::abs(lag), max_acceleration_[j], max_jerk_[j], dt_));
    desired[j] = follow + std::copysign(catch_up, lag);
  }
  state->proposed = target;
  FilteredTarget out = Step(desired, state);
  out.clamped = clamped;
  for (size_t j = 0; j < n; ++j) out.rate_limited |= std::abs(out.target[j] - target[j]) > 1e-9;
  return out;
}

FilteredTarget SafetyFilter::Hold(MotionState* state) const {
  // Without acceleration limits, velocity 0 is this tick's: the target stops dead.
  FilteredTarget out = Step(std::vector<double>(lower_.size(), 0.0), state);
  state->proposed = state->position;  // Stay where the braking ends.
  return out;
}

}  // namespace diffclone::robot
