#include "sim_client/pour_expert.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone::sim {
namespace {

// Minimum-jerk timing: starts and stops at rest, so the particles are not thrown about.
double MinJerk(double s) { return s * s * s * (10 - 15 * s + 6 * s * s); }

Vec3 Lerp(const Vec3& a, const Vec3& b, double s) {
  return {a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), a[2] + s * (b[2] - a[2])};
}

Vec3 Normalized(const Vec3& v) {
  const double n = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
  return {v[0] / n, v[1] / n, v[2] / n};
}

// Link 0's position in the scene: the pouring heading starts as the direction from it.
constexpr double kBaseX = -0.15, kBaseY = 0.0;
// Headings tried, as turns from the robot-to-tank direction (rad), nearest first.
constexpr double kHeadingTurns[] = {0.0, 0.35, -0.35, 0.7, -0.7, 1.05, -1.05};
// Geometric points per motion, before retiming, and the most a joint may move between two.
constexpr int kPathPoints = 400;
constexpr double kMaxPathJump = 0.1;
constexpr int kSmoothHalfWidth = 7;  // Control steps each side of the targets' moving average.

}  // namespace

absl::StatusOr<std::unique_ptr<PourExpert>> PourExpert::Create(const PourEnv& env,
                                                               const PourExpertOptions& options) {
  bool speeds_ok = true;
  for (double v : options.joint_speed) speeds_ok = speeds_ok && v > 0;
  if (!(options.tilt > 0 && options.tilt < M_PI) || !speeds_ok ||
      !(options.carry_min_seconds >= 0) || !(options.tilt_min_seconds >= 0) ||
      !(options.pause_seconds >= 0)) {
    return absl::InvalidArgumentError(
        "expert options: tilt must be in (0, pi), speeds and durations positive");
  }
  auto expert = std::unique_ptr<PourExpert>(new PourExpert());
  expert->options_ = options;
  expert->control_hz_ = env.options().control_hz;
  DC_ASSIGN_OR_RETURN(expert->ik_, ArmIk::Create(env.model()));
  for (int j = 0; j < kArmJoints; ++j) {
    const std::string name = absl::StrCat("joint", j + 1);
    expert->lead_dof_[j] =
        env.model()->jnt_dofadr[mj_name2id(env.model(), mjOBJ_JOINT, name.c_str())];
  }
  return expert;
}

std::pair<double, double> PourExpert::PlanHeading(const ArmPose& start, const Vec3& tank,
                                                  const Vec3& d, std::vector<ArmPose>* plan) {
  const PourExpertOptions& o = options_;
  plan->clear();
  double worst_pos = 0, worst_axis = 0, worst_jump = 0;
  ArmPose q = start;
  std::vector<ArmPose> path;
  auto reach = [&](const MugGoal& goal) {
    const IkResult r = ik_->Solve(goal, q);
    worst_pos = std::max(worst_pos, r.position_error);
    worst_axis = std::max(worst_axis, r.axis_error);
    for (int j = 0; j < kArmJoints; ++j) {
      worst_jump = std::max(worst_jump, std::abs(r.joints[j] - q[j]));
    }
    q = r.joints;
    path.push_back(q);
  };

  // Carry the mug upright, in a straight line, to where its lip is above the tank at the
  // carrying height: lower would put the wrist (0.36 m under an upright mug) out of reach.
  const MugGoal from = ik_->MugAt(start);
  const double carry_z = std::max(from.centre[2], o.carry_height);
  const Vec3 lip = {tank[0] - o.lip_offset * d[0], tank[1] - o.lip_offset * d[1],
                    tank[2] + kTankHalfHeight + o.lip_height};
  const Vec3 up = {0, 0, 1};
  const Vec3 poised = {lip[0] - kMugInner * d[0], lip[1] - kMugInner * d[1], carry_z};
  path.push_back(start);
  for (int i = 1; i <= kPathPoints; ++i) {
    const double s = double(i) / kPathPoints;
    reach({Lerp(from.centre, poised, s), Normalized(Lerp(from.axis, up, s))});
  }
  AppendRetimed(path, o.carry_min_seconds, plan);
  const int pause_steps = static_cast<int>(std::lround(o.pause_seconds * control_hz_));
  for (int i = 0; i < pause_steps; ++i) plan->push_back(q);

  // Tip it about the lip: the axis turns from up towards the heading while the lip comes
  // down to the pouring height, which it reaches before the mug is level (particles start
  // to roll out past level) and then keeps.
  path.assign(1, q);
  const double lip_start = carry_z + kMugRim;
  for (int i = 1; i <= kPathPoints; ++i) {
    const double theta = o.tilt * i / kPathPoints;
    const double c = std::cos(theta), s = std::sin(theta);
    const double lower = MinJerk(std::min(1.0, theta / (0.45 * M_PI)));
    const Vec3 at = {lip[0], lip[1], lip_start + lower * (lip[2] - lip_start)};
    const Vec3 axis = {s * d[0], s * d[1], c};
    const Vec3 outward = {c * d[0], c * d[1], -s};  // The heading, across the tipped mug.
    Vec3 centre;
    for (int k = 0; k < 3; ++k) centre[k] = at[k] - kMugRim * axis[k] - kMugInner * outward[k];
    reach({centre, axis});
  }
  AppendRetimed(path, o.tilt_min_seconds, plan);
  // Neighbouring path points a jump apart are two IK branches: the arm would whip between them.
  if (worst_jump > kMaxPathJump) worst_pos = std::max(worst_pos, 1.0);
  return {worst_pos, worst_axis};
}

// Plays a dense geometric path in the least time that keeps every joint under its speed
// limit at the peak of a minimum-jerk profile, and no faster than `min_seconds`. The
// damping on the Panda's joints (100 and 10 N m s) against the servos' force limits (86 and
// 18 N m) caps them near 0.9 and 1.8 rad/s; the plan stays well under.
void PourExpert::AppendRetimed(const std::vector<ArmPose>& path, double min_seconds,
                               std::vector<ArmPose>* plan) const {
  std::vector<double> length(path.size(), 0.0);  // Cumulative, in seconds at full speed.
  for (size_t i = 1; i < path.size(); ++i) {
    double step = 0;
    for (int j = 0; j < kArmJoints; ++j) {
      step = std::max(step, std::abs(path[i][j] - path[i - 1][j]) / options_.joint_speed[j]);
    }
    length[i] = length[i - 1] + step;
  }
  const double seconds = std::max(min_seconds, 1.875 * length.back());
  const int steps = static_cast<int>(std::ceil(seconds * control_hz_));
  size_t k = 0;
  for (int t = 1; t <= steps; ++t) {
    const double at = MinJerk(double(t) / steps) * length.back();
    while (k + 2 < path.size() && length[k + 1] < at) ++k;
    const double span = length[k + 1] - length[k];
    const double f = span > 0 ? std::clamp((at - length[k]) / span, 0.0, 1.0) : 1.0;
    ArmPose q;
    for (int j = 0; j < kArmJoints; ++j) q[j] = path[k][j] + f * (path[k + 1][j] - path[k][j]);
    plan->push_back(q);
  }
}

absl::Status PourExpert::Plan(const PourEnv& env) {
  const ArmPose start = env.Observe().joint_positions;
  const Vec3 tank = env.tank_position();
  const double radial = std::atan2(tank[1] - kBaseY, tank[0] - kBaseX);
  double best = INFINITY;
  std::vector<ArmPose> candidate;
  for (double turn : kHeadingTurns) {
    const Vec3 d = {std::cos(radial + turn), std::sin(radial + turn), 0};
    const auto [pos, axis] = PlanHeading(start, tank, d, &candidate);
    // Axis misses count as their lever on the mug's rim.
    const double score = pos + kMugRim * axis;
    if (score < best) {
      best = score;
      plan_.swap(candidate);
      heading_ = d;
      worst_position_error_ = pos;
      worst_axis_error_ = axis;
    }
    if (pos <= options_.max_position_error && axis <= options_.max_axis_error) break;
  }
  LeadTargets(env.model());
  if (worst_position_error_ <= options_.max_position_error &&
      worst_axis_error_ <= options_.max_axis_error) {
    return absl::OkStatus();
  }
  return absl::FailedPreconditionError(
      absl::StrCat("no reachable pour: the best heading misses by ", worst_position_error_ * 1000,
                   " mm and ", worst_axis_error_, " rad"));
}

const ArmPose& PourExpert::Act(int step) const {
  return targets_[std::clamp<int>(step, 0, targets_.size() - 1)];
}

// Two things turn the planned postures into targets:
// - Smoothing. Where a joint meets its limit the IK path turns a corner, and a corner is a
//   jump in velocity; a centred moving average of 0.15 s rounds it off (the plan is known in
//   advance, so the average costs no delay).
// - Lead. A position servo against joint damping lags a moving target by damping / kp times
//   the velocity (0.11 s on joints 1-4, 0.08 s on 5-7); leading the target by as much keeps the
//   mug on the planned path instead of cutting corners into the tank.
void PourExpert::LeadTargets(const mjModel* model) {
  const int n = static_cast<int>(plan_.size());
  std::vector<ArmPose> smooth(n);
  for (int t = 0; t < n; ++t) {
    for (int j = 0; j < kArmJoints; ++j) {
      double sum = 0;
      for (int k = -kSmoothHalfWidth; k <= kSmoothHalfWidth; ++k) {
        sum += plan_[std::clamp(t + k, 0, n - 1)][j];
      }
      smooth[t][j] = sum / (2 * kSmoothHalfWidth + 1);
    }
  }
  targets_.resize(n);
  for (int j = 0; j < kArmJoints; ++j) {
    const double lag = model->dof_damping[lead_dof_[j]] / model->actuator_gainprm[j * mjNGAIN];
    for (int t = 0; t < n; ++t) {
      const double velocity =
          (smooth[std::min(t + 1, n - 1)][j] - smooth[std::max(t - 1, 0)][j]) * control_hz_ / 2;
      targets_[t][j] = std::clamp(smooth[t][j] + lag * velocity, kJointLower[j], kJointUpper[j]);
    }
  }
}

absl::Status ExpertDriver::Begin(PourEnv& env) {
  if (!expert_->Plan(env).ok()) ++unreachable_;
  return absl::OkStatus();
}

absl::StatusOr<ArmPose> ExpertDriver::Act(PourEnv& env) { return expert_->Act(env.steps()); }

}  // namespace diffclone::sim
