#include "sim_client/motion_stats.h"

#include <algorithm>
#include <cmath>

#include "client/robot/safety_filter.h"
#include "sim_client/eval_report.h"

namespace diffclone::sim {

namespace {
constexpr double kLimitTolerance = 1e-6;  // Relative: beyond it a limit counts as exceeded.
}  // namespace

MotionLimits FrankaLimits() {
  return {{robot::kFrankaMaxVelocity.begin(), robot::kFrankaMaxVelocity.end()},
          {robot::kFrankaMaxAcceleration.begin(), robot::kFrankaMaxAcceleration.end()},
          {robot::kFrankaMaxJerk.begin(), robot::kFrankaMaxJerk.end()}};
}

MotionStats::MotionStats(MotionLimits limits, double rate_hz)
    : limits_(std::move(limits)), dt_(1 / rate_hz) {
  const size_t joints = limits_.velocity.size();
  for (auto& per_joint : samples_) per_joint.resize(joints);
}

void MotionStats::Start(std::span<const double> position) {
  position_.assign(position.begin(), position.end());
  velocity_.assign(position.size(), 0);
  acceleration_.assign(position.size(), 0);
  started_ = true;
}

void MotionStats::Add(std::span<const double> target) {
  if (!started_ || target.size() != position_.size()) {
    Start(target);
    return;
  }
  const size_t joints = std::min(target.size(), limits_.velocity.size());
  std::array<bool, 3> beyond{};
  for (size_t j = 0; j < joints; ++j) {
    const double v = (target[j] - position_[j]) / dt_;
    const double a = (v - velocity_[j]) / dt_;
    const double jerk = (a - acceleration_[j]) / dt_;
    const std::array<double, 3> value = {std::abs(v), std::abs(a), std::abs(jerk)};
    const std::array<double, 3> limit = {limits_.velocity[j], limits_.acceleration[j],
                                         limits_.jerk[j]};
    for (int q = 0; q < 3; ++q) {
      samples_[q][j].push_back(value[q]);
      if (value[q] > limit[q] * (1 + kLimitTolerance)) beyond[q] = true;
    }
    position_[j] = target[j];
    velocity_[j] = v;
    acceleration_[j] = a;
  }
  ++ticks_;
  for (int q = 0; q < 3; ++q) exceeded_[q] += beyond[q];
  exceeded_ticks_ += beyond[0] || beyond[1] || beyond[2];
}

void MotionStats::Merge(const MotionStats& other) {
  for (int q = 0; q < 3; ++q) {
    for (size_t j = 0; j < samples_[q].size() && j < other.samples_[q].size(); ++j) {
      samples_[q][j].insert(samples_[q][j].end(), other.samples_[q][j].begin(),
                            other.samples_[q][j].end());
    }
    exceeded_[q] += other.exceeded_[q];
  }
  ticks_ += other.ticks_;
  exceeded_ticks_ += other.exceeded_ticks_;
}

MotionSummary MotionStats::Summarize() const {
  MotionSummary s;
  s.ticks = ticks_;
  std::array<std::vector<double>*, 3> p99 = {&s.velocity_p99, &s.acceleration_p99, &s.jerk_p99};
  std::array<std::vector<double>*, 3> max = {&s.velocity_max, &s.acceleration_max, &s.jerk_max};
  for (int q = 0; q < 3; ++q) {
    for (const std::vector<double>& values : samples_[q]) {
      p99[q]->push_back(Percentile(values, 99));
      max[q]->push_back(values.empty() ? 0 : *std::max_element(values.begin(), values.end()));
    }
  }
  s.velocity_exceeded_ticks = exceeded_[kVelocity];
  s.acceleration_exceeded_ticks = exceeded_[kAcceleration];
  s.jerk_exceeded_ticks = exceeded_[kJerk];
  s.exceeded_ticks = exceeded_ticks_;
  return s;
}

nlohmann::json ToJson(const MotionSummary& m) {
  return {{"p99_velocity", m.velocity_p99},
          {"max_velocity", m.velocity_max},
          {"p99_acceleration", m.acceleration_p99},
          {"max_acceleration", m.acceleration_max},
          {"p99_jerk", m.jerk_p99},
          {"max_jerk", m.jerk_max},
          {"limit_exceeded_ticks", m.exceeded_ticks},
          {"velocity_exceeded_ticks", m.velocity_exceeded_ticks},
          {"acceleration_exceeded_ticks", m.acceleration_exceeded_ticks},
          {"jerk_exceeded_ticks", m.jerk_exceeded_ticks}};
}

}  // namespace diffclone::sim
