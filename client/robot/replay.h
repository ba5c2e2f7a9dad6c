// diffclone_robot replay: a recorded dataset (the simulation's recordings, or TOTO's pickle
// converted to their layout by model/python/train/toto_to_sim.py) fed through the policy
// server, frame by frame, with each chunk compared against the actions that were recorded after
// that frame. It answers "does the served model reproduce the
// demonstrations" without a robot, e.g. after exporting a new model or changing preprocessing.
#ifndef DIFFCLONE_CLIENT_ROBOT_REPLAY_H_
#define DIFFCLONE_CLIENT_ROBOT_REPLAY_H_

#include <atomic>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "client/policy_client.h"

namespace diffclone::robot {

struct ReplayOptions {
  int every = 4;       // Use every n-th frame of each trajectory.
  int max_frames = 0;  // Stop after this many (0: all).
};

struct ReplayReport {
  std::string dataset, format, model;
  int trajectories = 0;
  int frames = 0;  // Observations sent.
  int horizon = 0, action_dim = 0, execute_steps = 0;
  // Absolute error (rad) between chunk row r and the action recorded r steps after the frame
  // (the trajectory's last action past its end, as training pads).
  double mae = 0, rmse = 0;
  double mae_executed = 0;            // Rows below execute_steps: what a robot would run.
  std::vector<double> mae_per_joint;  // Over all rows.
  std::vector<double> mae_per_row;    // Over all joints.
  std::vector<double> latencies_ms;
};

// Loads the dataset, checks it fits the served model, and replays it. `stop` (may be null)
// ends it early with the frames done so far.
absl::StatusOr<ReplayReport> ReplayDataset(client::PolicyClient* policy, const std::string& path,
                                           const ReplayOptions& options,
                                           const std::atomic<bool>* stop = nullptr);

std::string FormatReplayReport(const ReplayReport& report);
absl::Status WriteReplayJson(const ReplayReport& report, const std::string& path);

}  // namespace diffclone::robot

#endif  // DIFFCLONE_CLIENT_ROBOT_REPLAY_H_
