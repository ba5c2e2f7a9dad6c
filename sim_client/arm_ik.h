// Inverse kinematics of the Panda holding the mug, on a scratch copy of the state: the expert
// plans a whole motion before the episode runs, without touching the simulation.
#ifndef DIFFCLONE_SIM_CLIENT_ARM_IK_H_
#define DIFFCLONE_SIM_CLIENT_ARM_IK_H_

#include <mujoco/mujoco.h>

#include <array>
#include <memory>

#include "absl/status/statusor.h"
#include "sim_client/pour_env.h"

namespace diffclone::sim {

using Vec3 = std::array<double, 3>;
using ArmPose = std::array<double, kArmJoints>;

// Where the mug should be: its centre (the mug body's origin) and the direction its opening
// points. The turn about the opening's axis is left free, which leaves the 7-joint arm two
// redundant degrees of freedom for staying near its current posture.
struct MugGoal {
  Vec3 centre{};
  Vec3 axis{0, 0, 1};  // Unit length.
};

struct IkResult {
  ArmPose joints{};
  double position_error = 0;  // Metres, at the solution.
  double axis_error = 0;      // Radians between the mug's axis and the goal's.
};

class ArmIk {
 public:
  // `model` must outlive the solver; it is read only (the tank's position does not matter).
  static absl::StatusOr<std::unique_ptr<ArmIk>> Create(const mjModel* model);
  ~ArmIk();
  ArmIk(const ArmIk&) = delete;
  ArmIk& operator=(const ArmIk&) = delete;

  // Damped least squares from `start`, joint limits respected (kept 0.02 rad inside), the
  // null space pulled towards `start` so consecutive goals give consecutive postures.
  IkResult Solve(const MugGoal& goal, const ArmPose& start, int max_iterations = 200);

  // Forward kinematics: the mug's centre and opening axis at `joints`.
  MugGoal MugAt(const ArmPose& joints);

 private:
  ArmIk() = default;
  void SetJoints(const ArmPose& joints);

  const mjModel* model_ = nullptr;
  mjData* data_ = nullptr;
  int mug_body_ = -1;
  std::array<int, kArmJoints> qpos_{}, dof_{};
};

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_ARM_IK_H_
