// The scripted expert that makes the demonstrations: it knows where the tank is (privileged
// information a learned policy must get from the camera), plans the whole motion at reset with
// inverse kinematics, and then plays it back as joint targets at 100 Hz.
//
// The motion: carry the mug upright until its rim sits above the tank, pause, then tip it
// about the rim's edge (the lip stays put while the mug turns) and hold it tipped.
#ifndef DIFFCLONE_SIM_CLIENT_POUR_EXPERT_H_
#define DIFFCLONE_SIM_CLIENT_POUR_EXPERT_H_

#include <memory>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "sim_client/arm_ik.h"
#include "sim_client/episode.h"
#include "sim_client/pour_env.h"

namespace diffclone::sim {

struct PourExpertOptions {
  double lip_height = 0.10;    // The lip above the tank's rim while pouring (m).
  double lip_offset = 0.02;    // The lip stops this short of the tank's centre (m): the
                               // particles leave it moving forward.
  double tilt = 2.2;           // The final tip of the mug from upright (rad).
  double carry_height = 0.78;  // The mug's centre while carried, at least (m).
  // Peak joint speeds (rad/s); each motion takes as long as its slowest joint needs, and at
  // least its minimum.
  std::array<double, kArmJoints> joint_speed = {0.7, 0.7, 0.7, 0.7, 1.4, 1.4, 1.4};
  double carry_min_seconds = 1.5;
  double tilt_min_seconds = 3.0;
  double pause_seconds = 0.3;         // Above the tank before tipping: the servos catch up.
  double max_position_error = 0.005;  // Largest IK miss accepted on the path (m).
  double max_axis_error = 0.03;       // ... and of the mug's axis (rad).
};

class PourExpert {
 public:
  static absl::StatusOr<std::unique_ptr<PourExpert>> Create(const PourEnv& env,
                                                            const PourExpertOptions& options = {});

  // Plans the episode `env` was just reset to. Tries pouring headings around the direction
  // from the robot to the tank until the whole path is reachable; FAILED_PRECONDITION when
  // none is (the best plan is kept and still played).
  absl::Status Plan(const PourEnv& env);

  // The joint targets for control step `step`; after the plan ends, its last pose.
  const ArmPose& Act(int step) const;
  int plan_steps() const { return static_cast<int>(plan_.size()); }
  // Where the plan tips the mug over (world, horizontal unit vector) and its worst IK miss.
  Vec3 heading() const { return heading_; }
  double worst_position_error() const { return worst_position_error_; }
  double worst_axis_error() const { return worst_axis_error_; }

 private:
  PourExpert() = default;
  // One candidate plan for a heading; returns the worst position and axis errors.
  std::pair<double, double> PlanHeading(const ArmPose& start, const Vec3& tank, const Vec3& d,
                                        std::vector<ArmPose>* plan);

  void AppendRetimed(const std::vector<ArmPose>& path, double min_seconds,
                     std::vector<ArmPose>* plan) const;
  void LeadTargets(const mjModel* model);

  PourExpertOptions options_;
  double control_hz_ = 100;
  std::unique_ptr<ArmIk> ik_;
  std::vector<ArmPose> plan_;     // The postures the mug should pass through, per step.
  std::vector<ArmPose> targets_;  // What is sent: the plan, led to cancel the servos' lag.
  std::array<int, kArmJoints> lead_dof_{};
  Vec3 heading_{};
  double worst_position_error_ = 0, worst_axis_error_ = 0;
};

// The expert as a driver: plans at Begin, plays the plan back. A plan that misses its accuracy
// bounds is still played (the failure shows in the reward); `unreachable()` counts them.
class ExpertDriver : public Driver {
 public:
  explicit ExpertDriver(std::unique_ptr<PourExpert> expert) : expert_(std::move(expert)) {}
  absl::Status Begin(PourEnv& env) override;
  absl::StatusOr<ArmPose> Act(PourEnv& env) override;
  int unreachable() const { return unreachable_; }
  const PourExpert& expert() const { return *expert_; }

 private:
  std::unique_ptr<PourExpert> expert_;
  int unreachable_ = 0;
};

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_POUR_EXPERT_H_
