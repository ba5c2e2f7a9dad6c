#include "client/robot/safety_filter.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"

namespace diffclone::robot {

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
  if (!(options.max_joint_speed > 0) || !std::isfinite(options.max_joint_speed)) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_joint_speed: ", options.max_joint_speed, " is not positive"));
  }
  if (!(options.rate_hz > 0) || !std::isfinite(options.rate_hz)) {
    return absl::InvalidArgumentError(
        absl::StrCat("rate_hz: ", options.rate_hz, " is not positive"));
  }
  SafetyFilter filter;
  for (size_t j = 0; j < n; ++j) {
    const double lo = limits.lower[j] + options.position_margin;
    const double hi = limits.upper[j] - options.position_margin;
    if (!std::isfinite(lo) || !std::isfinite(hi) || !(lo < hi)) {
      return absl::InvalidArgumentError(
          absl::StrCat("joint ", j, ": limits [", limits.lower[j], ", ", limits.upper[j],
                       "] leave nothing inside a margin of ", options.position_margin));
    }
    double speed = options.max_joint_speed;
    if (!limits.max_velocity.empty()) {
      const double v = limits.max_velocity[j];
      if (!(v > 0) || !std::isfinite(v)) {
        return absl::InvalidArgumentError(
            absl::StrCat("max_joint_velocity[", j, "]: ", v, " is not positive"));
      }
      speed = std::min(speed, v);
    }
    filter.lower_.push_back(lo);
    filter.upper_.push_back(hi);
    filter.max_step_.push_back(speed / options.rate_hz);
  }
  return filter;
}

std::vector<double> SafetyFilter::Clamp(std::span<const double> q) const {
  std::vector<double> out(q.begin(), q.end());
  for (size_t j = 0; j < out.size() && j < lower_.size(); ++j) {
    out[j] = std::clamp(out[j], lower_[j], upper_[j]);
  }
  return out;
}

FilteredTarget SafetyFilter::Apply(std::span<const double> proposed,
                                   std::span<const double> previous) const {
  FilteredTarget out;
  out.target.assign(previous.begin(), previous.end());
  const size_t n = lower_.size();
  if (proposed.size() != n || previous.size() != n) {
    out.rejected = true;
    return out;
  }
  for (double v : proposed) {
    if (!std::isfinite(v)) {
      out.rejected = true;
      return out;
    }
  }
  for (size_t j = 0; j < n; ++j) {
    double q = proposed[j];
    if (q < lower_[j] || q > upper_[j]) {
      q = std::clamp(q, lower_[j], upper_[j]);
      out.clamped = true;
    }
    const double step = q - previous[j];
    if (std::abs(step) > max_step_[j]) {
      q = previous[j] + std::copysign(max_step_[j], step);
      out.rate_limited = true;
    }
    out.target[j] = q;
  }
  return out;
}

}  // namespace diffclone::robot
