// The safety filter's command-line flags, defined once for diffclone_robot and diffclone_sim's
// fleet harness, which drive the same SafetyFilter (client/robot/safety_filter.h):
// --motion_limits velocity|franka, --max_joint_speed, --max_joint_velocity,
// --max_joint_acceleration, --max_joint_jerk (one value per joint, comma-separated) and
// --position_margin.
#ifndef DIFFCLONE_CLIENT_ROBOT_SAFETY_FLAGS_H_
#define DIFFCLONE_CLIENT_ROBOT_SAFETY_FLAGS_H_

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "client/robot/safety_filter.h"

namespace diffclone::robot {

// "velocity" (false: the velocity limit alone) or "franka" (true: velocity, acceleration and
// jerk); INVALID_ARGUMENT naming --motion_limits otherwise.
absl::StatusOr<bool> ParseMotionLimits(absl::string_view name);
// The name ParseMotionLimits takes for `limit_acceleration`.
const char* MotionLimitsName(bool limit_acceleration);

// SafetyOptions from the flags (rate_hz left at its default: the control loop sets it).
// INVALID_ARGUMENT naming the flag for a value that is not a number or not a known name; the
// values themselves are checked by SafetyFilter::Create.
absl::StatusOr<SafetyOptions> SafetyOptionsFromFlags();

}  // namespace diffclone::robot

#endif  // DIFFCLONE_CLIENT_ROBOT_SAFETY_FLAGS_H_
