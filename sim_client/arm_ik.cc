#include "sim_client/arm_ik.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include <Eigen/Dense>

#include "absl/strings/str_cat.h"

namespace diffclone::sim {
namespace {

using Matrix67 = Eigen::Matrix<double, 6, kArmJoints>;
using Vector7 = Eigen::Matrix<double, kArmJoints, 1>;

// A radian of axis error weighs like 0.3 m of position error: both matter at the scale of the
// mug (a few centimetres, a few degrees).
constexpr double kAxisWeight = 0.3;
constexpr double kDamping = 0.02;
constexpr double kMaxStep = 0.2;  // Radians per iteration: keeps the linearisation honest.
constexpr double kLimitMargin = 0.02;
constexpr double kNullGain = 0.05;

Eigen::Vector3d ToEigen(const mjtNum* v) { return {v[0], v[1], v[2]}; }

}  // namespace

absl::StatusOr<std::unique_ptr<ArmIk>> ArmIk::Create(const mjModel* model) {
  auto ik = std::unique_ptr<ArmIk>(new ArmIk());
  ik->model_ = model;
  for (int j = 0; j < kArmJoints; ++j) {
    const std::string name = absl::StrCat("joint", j + 1);
    const int id = mj_name2id(model, mjOBJ_JOINT, name.c_str());
    if (id < 0) return absl::InvalidArgumentError(absl::StrCat("the scene has no ", name));
    ik->qpos_[j] = model->jnt_qposadr[id];
    ik->dof_[j] = model->jnt_dofadr[id];
  }
  ik->mug_body_ = mj_name2id(model, mjOBJ_BODY, "mug");
  if (ik->mug_body_ < 0) return absl::InvalidArgumentError("the scene has no body 'mug'");
  ik->data_ = mj_makeData(model);
  return ik;
}

ArmIk::~ArmIk() {
  if (data_ != nullptr) mj_deleteData(data_);
}

void ArmIk::SetJoints(const ArmPose& joints) {
  for (int j = 0; j < kArmJoints; ++j) data_->qpos[qpos_[j]] = joints[j];
  mj_kinematics(model_, data_);
  mj_comPos(model_, data_);  // mj_jac reads the com-based frames this fills in.
}

MugGoal ArmIk::MugAt(const ArmPose& joints) {
  SetJoints(joints);
  const mjtNum* p = data_->xpos + 3 * mug_body_;
  const mjtNum* r = data_->xmat + 9 * mug_body_;
  return {{p[0], p[1], p[2]}, {r[2], r[5], r[8]}};
}

IkResult ArmIk::Solve(const MugGoal& goal, const ArmPose& start, int max_iterations) {
  const int nv = model_->nv;
  std::vector<mjtNum> jacp(3 * nv), jacr(3 * nv);
  const Eigen::Vector3d target = ToEigen(goal.centre.data());
  const Eigen::Vector3d target_axis = ToEigen(goal.axis.data()).normalized();
  Vector7 q0, q;
  for (int j = 0; j < kArmJoints; ++j) q0[j] = q[j] = start[j];
  IkResult result;
  for (int it = 0;; ++it) {
    ArmPose pose;
    for (int j = 0; j < kArmJoints; ++j) pose[j] = q[j];
    SetJoints(pose);
    const Eigen::Vector3d p = ToEigen(data_->xpos + 3 * mug_body_);
    const mjtNum* r = data_->xmat + 9 * mug_body_;
    const Eigen::Vector3d axis(r[2], r[5], r[8]);
    const Eigen::Vector3d e_pos = target - p;
    const Eigen::Vector3d e_rot = axis.cross(target_axis);  // Turns axis towards the goal.
    result.joints = pose;
    result.position_error = e_pos.norm();
    result.axis_error = std::atan2(e_rot.norm(), axis.dot(target_axis));
    if (it >= max_iterations || (result.position_error < 1e-4 && result.axis_error < 1e-3)) break;

    mj_jac(model_, data_, jacp.data(), jacr.data(), data_->xpos + 3 * mug_body_, mug_body_);
    Matrix67 jac;
    // A turn about the mug's own axis does not move the axis: project it out of the rows.
    const Eigen::Matrix3d project = Eigen::Matrix3d::Identity() - axis * axis.transpose();
    for (int j = 0; j < kArmJoints; ++j) {
      const int c = dof_[j];
      const Eigen::Vector3d w(jacr[c], jacr[nv + c], jacr[2 * nv + c]);
      jac.block<3, 1>(0, j) = Eigen::Vector3d(jacp[c], jacp[nv + c], jacp[2 * nv + c]);
      jac.block<3, 1>(3, j) = kAxisWeight * (project * w);
    }
    Eigen::Matrix<double, 6, 1> error;
    for (int k = 0; k < 3; ++k) {
      error[k] = e_pos[k];
      error[3 + k] = kAxisWeight * e_rot[k];
    }
    const Eigen::Matrix<double, 6, 6> jjt =
        jac * jac.transpose() + kDamping * kDamping * Eigen::Matrix<double, 6, 6>::Identity();
    const Eigen::Matrix<double, kArmJoints, 6> pinv =
        jac.transpose() * jjt.ldlt().solve(Eigen::Matrix<double, 6, 6>::Identity());
    Vector7 dq = pinv * error;
    const Eigen::Matrix<double, kArmJoints, kArmJoints> null =
        Eigen::Matrix<double, kArmJoints, kArmJoints>::Identity() - pinv * jac;
    dq += null * (kNullGain * (q0 - q));
    const double norm = dq.cwiseAbs().maxCoeff();
    if (norm > kMaxStep) dq *= kMaxStep / norm;
    q += dq;
    for (int j = 0; j < kArmJoints; ++j) {
      q[j] = std::clamp(q[j], kJointLower[j] + kLimitMargin, kJointUpper[j] - kLimitMargin);
    }
  }
  return result;
}

}  // namespace diffclone::sim
