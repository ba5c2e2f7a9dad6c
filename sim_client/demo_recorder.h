// Writes demonstrations in the layout the training code reads (docs/simulation.md,
// "Demonstrations"):
//
//   DIR/dataset.json               what was recorded: sizes, rates, one entry per trajectory
//   DIR/traj_NNNNN/joint_positions.npy   float32 [H, 7]  the observation before step t
//   DIR/traj_NNNNN/joint_targets.npy     float32 [H, 7]  the action sent at step t
//   DIR/traj_NNNNN/rewards.npy           float32 [H]     the reward after step t
//   DIR/traj_NNNNN/terminated.npy        uint8   [H]     1 where the task was completed
//   DIR/traj_NNNNN/frames/NNNNNN.jpg     the camera before step t, every frame_every steps
//
// NumPy's .npy format keeps the reader to numpy.load; JPEG keeps 100 episodes of frames in a
// few hundred megabytes.
#ifndef DIFFCLONE_SIM_CLIENT_DEMO_RECORDER_H_
#define DIFFCLONE_SIM_CLIENT_DEMO_RECORDER_H_

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "sim_client/episode.h"
#include "sim_client/renderer.h"

namespace diffclone::sim {

struct DemoRecorderOptions {
  std::string dir;      // Created if missing; existing trajectories are overwritten.
  int frame_every = 1;  // Steps between frames (1: every step).
  int jpeg_quality = 90;
  std::string camera = "newerview";
};

class DemoRecorder : public EpisodeObserver {
 public:
  // `renderer` must outlive the recorder. Fails when the directory cannot be made.
  static absl::StatusOr<std::unique_ptr<DemoRecorder>> Create(OffscreenRenderer* renderer,
                                                              const DemoRecorderOptions& options);

  // Names the next episode trajectory `index`; call before RunEpisode.
  void BeginTrajectory(int index, uint64_t seed);
  absl::Status BeforeStep(PourEnv& env, const ArmPose& targets) override;
  absl::Status AfterStep(const PourStep& step) override;
  // Writes the trajectory's arrays; `result` is RunEpisode's.
  absl::Status EndTrajectory(const EpisodeResult& result);
  // Writes dataset.json for every trajectory ended so far.
  absl::Status Finish(uint64_t first_seed, const std::string& driver_name);

 private:
  struct Entry {
    std::string dir;
    uint64_t seed = 0;
    int length = 0;
    double final_reward = 0;
    std::array<double, 3> tank_position{};
    int frames = 0;
  };
  DemoRecorder() = default;

  OffscreenRenderer* renderer_ = nullptr;
  DemoRecorderOptions options_;
  std::vector<Entry> entries_;
  // The trajectory being recorded.
  Entry current_;
  std::string current_dir_;
  std::vector<float> positions_, targets_, rewards_;
  std::vector<uint8_t> terminated_;
  int step_ = 0;
  double control_hz_ = 100;
};

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_DEMO_RECORDER_H_
