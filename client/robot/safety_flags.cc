#include "client/robot/safety_flags.h"

#include "absl/flags/flag.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"

ABSL_FLAG(std::string, motion_limits, "franka",
          "What the safety filter limits. franka: velocity, acceleration and jerk, as a Franka "
          "Panda's controller checks them, braking to hold; velocity: each joint's speed per "
          "tick only, holding a target dead (docs/hardware.md, \"Safety\").");
ABSL_FLAG(double, max_joint_speed, 2.0,
          "rad/s no joint's target may exceed, on top of --max_joint_velocity and the robot's "
          "velocity limits; 0: no such cap.");
ABSL_FLAG(std::vector<std::string>, max_joint_velocity, {},
          "rad/s per joint, comma-separated (default: the robot's limits; with --motion_limits "
          "franka, the Franka Panda's, 2.175 for joints 1-4 and 2.61 for 5-7).");
ABSL_FLAG(std::vector<std::string>, max_joint_acceleration, {},
          "With --motion_limits franka, rad/s^2 per joint, comma-separated (default: the Franka "
          "Panda's, 15,7.5,10,12.5,15,20,20).");
ABSL_FLAG(std::vector<std::string>, max_joint_jerk, {},
          "With --motion_limits franka, rad/s^3 per joint, comma-separated (default: the Franka "
          "Panda's, 7500,3750,5000,6250,7500,10000,10000).");
ABSL_FLAG(double, position_margin, 0.01, "rad the safety filter keeps clear of every joint limit.");

namespace diffclone::robot {

absl::StatusOr<bool> ParseMotionLimits(absl::string_view name) {
  if (name == "franka") return true;
  if (name == "velocity") return false;
  return absl::InvalidArgumentError(
      absl::StrCat("--motion_limits: '", name, "' is not velocity or franka"));
}

const char* MotionLimitsName(bool limit_acceleration) {
  return limit_acceleration ? "franka" : "velocity";
}

absl::StatusOr<SafetyOptions> SafetyOptionsFromFlags() {
  SafetyOptions options;
  absl::StatusOr<bool> limits = ParseMotionLimits(absl::GetFlag(FLAGS_motion_limits));
  if (!limits.ok()) return limits.status();
  options.limit_acceleration = *limits;
  options.max_joint_speed = absl::GetFlag(FLAGS_max_joint_speed);
  options.position_margin = absl::GetFlag(FLAGS_position_margin);
  struct PerJointFlag {
    const char* name;
    std::vector<std::string> values;
    std::vector<double>* out;
  };
  for (const PerJointFlag& flag :
       {PerJointFlag{"max_joint_velocity", absl::GetFlag(FLAGS_max_joint_velocity),
                     &options.max_velocity},
        PerJointFlag{"max_joint_acceleration", absl::GetFlag(FLAGS_max_joint_acceleration),
                     &options.max_acceleration},
        PerJointFlag{"max_joint_jerk", absl::GetFlag(FLAGS_max_joint_jerk), &options.max_jerk}}) {
    for (const std::string& text : flag.values) {
      double value;
      if (!absl::SimpleAtod(text, &value)) {
        return absl::InvalidArgumentError(
            absl::StrCat("--", flag.name, ": '", text, "' is not a number"));
      }
      flag.out->push_back(value);
    }
  }
  return options;
}

}  // namespace diffclone::robot
