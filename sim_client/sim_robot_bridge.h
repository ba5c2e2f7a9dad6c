// The simulated Panda as a RobotBridge (proto/diffclone/v1/robot_bridge.proto), so that
// diffclone_robot drives it through the network exactly as it drives a real arm: joint state
// and camera frames out, joint targets in.
//
// One thread owns the environment and the renderer (a GL context belongs to the thread that
// made it); gRPC handlers hand it work. Two clocks:
//   - lockstep (the default): each target received is one control step, so simulated time
//     follows the client's ticks and a slow or busy machine sees the same physics;
//   - real time: the simulation steps at control_hz on its own, with the latest target, as a
//     real controller does; the watchdog holds the arm when targets stop coming.
// Episodes: the first starts at `first_seed`; when one is over (every particle poured, or the
// horizon), the bridge ends the session with the reward in the reason, and the next episode
// (seed + 1) is ready for the next session. A session that breaks off (the client lost, the
// watchdog) leaves the episode running: the next session carries it on, as the real world
// would.
#ifndef DIFFCLONE_SIM_CLIENT_SIM_ROBOT_BRIDGE_H_
#define DIFFCLONE_SIM_CLIENT_SIM_ROBOT_BRIDGE_H_

#include <condition_variable>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "diffclone/v1/robot_bridge.grpc.pb.h"
#include "sim_client/pour_env.h"
#include "sim_client/renderer.h"

namespace diffclone::sim {

struct SimBridgeOptions {
  PourEnvOptions env{};
  uint64_t first_seed = 0;
  int episodes = 0;  // Episodes to run, after which sessions are refused; 0: no limit.
  bool realtime = false;
  std::string camera = "newerview";
  int width = 320;
  int height = 240;
  RenderBackend backend = RenderBackend::kAuto;
  int jpeg_quality = 90;  // 0: send raw RGB instead of JPEG.
  // The watchdog when a session does not set hold_after_ms (real time only).
  absl::Duration hold_after = absl::Milliseconds(200);
  // For fault tests: every n-th frame (n > 0) is sent as bytes that do not decode.
  int corrupt_every_nth_frame = 0;
  // For fault tests: from control step n on (n > 0), GetState serves step n's joint state,
  // step and timestamp again and again, as a driver that hung would.
  int freeze_state_at_step = 0;
};

// One finished (or, in episodes(), the current) episode.
struct SimEpisode {
  uint64_t seed = 0;
  double reward = 0;     // The final reward (0-100).
  int length = 0;        // Control steps.
  bool done = false;     // Over: all poured or the horizon.
  int sessions = 0;      // StreamTargets sessions that drove it.
  uint64_t targets = 0;  // Targets received.
  uint64_t watchdog_holds = 0;
  // The joint targets applied, one per step, for tests that check what reached the arm.
  std::vector<std::array<double, kArmJoints>> applied;
};

class SimRobotBridge final : public v1::RobotBridge::Service {
 public:
  // Loads the scene and makes the renderer on the simulation thread; errors name what failed.
  static absl::StatusOr<std::unique_ptr<SimRobotBridge>> Create(const SimBridgeOptions& options);
  ~SimRobotBridge() override;

  grpc::Status GetRobotInfo(grpc::ServerContext* context, const v1::GetRobotInfoRequest* request,
                            v1::RobotInfo* info) override;
  grpc::Status GetState(grpc::ServerContext* context, const v1::GetStateRequest* request,
                        v1::RobotState* state) override;
  grpc::Status StreamTargets(grpc::ServerContext* context,
                             grpc::ServerReader<v1::JointTargets>* reader,
                             v1::StreamTargetsSummary* summary) override;

  // The episodes that are over, in order, and the one running now.
  std::vector<SimEpisode> finished_episodes() const;
  SimEpisode current_episode() const;
  // Blocks until `n` episodes are over or `timeout` passes; false on timeout.
  bool WaitForEpisodes(int n, absl::Duration timeout) const;

 private:
  explicit SimRobotBridge(const SimBridgeOptions& options) : options_(options) {}
  void Loop();  // The simulation thread.
  // Runs `work` on the simulation thread and waits for it.
  void RunOnSimThread(const std::function<void()>& work);
  // Simulation thread: one control step with `targets`; ends the episode when it is over.
  void StepLocked(const std::array<double, kArmJoints>& targets);
  void FinishEpisodeLocked();  // Records the episode and resets to the next seed.

  SimBridgeOptions options_;
  const std::chrono::steady_clock::time_point start_ = std::chrono::steady_clock::now();
  std::thread thread_;

  mutable std::mutex mu_;
  mutable std::condition_variable changed_;
  std::deque<std::function<void()>> work_;
  bool stopping_ = false;
  absl::Status init_status_;
  bool initialized_ = false;

  // Owned by the simulation thread (made there), read there only.
  std::unique_ptr<PourEnv> env_;
  std::unique_ptr<OffscreenRenderer> renderer_;
  uint64_t frames_ = 0;
  std::optional<v1::RobotState> frozen_;  // With freeze_state_at_step: the reading served.

  // Guarded by mu_.
  SimEpisode current_;
  std::vector<SimEpisode> finished_;
  bool session_open_ = false;
  uint64_t session_id_ = 0;     // Counts sessions; a step tells its session the episode ended.
  uint64_t ended_session_ = 0;  // The last session whose episode the simulation ended.
  std::string end_reason_;
  std::array<double, kArmJoints> target_{};  // Real time: what the controller tracks.
  std::chrono::steady_clock::time_point last_target_;
  absl::Duration hold_after_;
  bool holding_ = false;
};

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_SIM_ROBOT_BRIDGE_H_
