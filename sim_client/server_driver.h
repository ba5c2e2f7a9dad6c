// The robot's loop through the policy server: render the camera, send the image and the joint
// positions, execute the first execute_steps targets of the chunk, ask again (receding
// horizon), with client::ChunkExecutor as diffclone_robot does. Simulated time stands still
// while a call is in flight, unless the driver asks early: then the next call goes out
// `ask_early_steps` before the current chunk runs out, the arm keeps moving meanwhile, and the
// new chunk is entered at the row that matches the steps gone by since its observation, as a
// real robot must.
#ifndef DIFFCLONE_SIM_CLIENT_SERVER_DRIVER_H_
#define DIFFCLONE_SIM_CLIENT_SERVER_DRIVER_H_

#include <string>
#include <vector>

#include "client/chunk_executor.h"
#include "client/policy_client.h"
#include "sim_client/episode.h"
#include "sim_client/renderer.h"

namespace diffclone::sim {

struct ServerDriverOptions {
  int execute_steps = 0;    // Rows executed per chunk; 0: the model's own (ModelInfo).
  int ask_early_steps = 0;  // 0: ask when the chunk is used up.
  // How a new chunk takes over (ChunkExecutor): kInpaint sends the rows executed while the
  // call is out (with ask_early_steps > 0) and the soft_overlap_steps after them.
  client::Continuation continuation = client::Continuation::kNone;
  int blend_steps = 4;  // kBlend.
  int soft_overlap_steps = -1;
  std::string camera = "newerview";
};

// FAILED_PRECONDITION unless the served model fits the simulated Panda: 7 joints in, 7
// targets out, and an image encoder (the simulation sends camera frames).
absl::Status CheckModelFitsPanda(const v1::ModelInfo& info);

class ServerDriver : public Driver {
 public:
  // Checks that the served model fits the Panda (7 joints in, 7 targets out, an image
  // encoder) and the options fit its horizon. `client` and `renderer` must outlive the driver.
  static absl::StatusOr<std::unique_ptr<ServerDriver>> Create(client::PolicyClient* client,
                                                              OffscreenRenderer* renderer,
                                                              const ServerDriverOptions& options);

  absl::Status Begin(PourEnv& env) override;
  absl::StatusOr<ArmPose> Act(PourEnv& env) override;
  std::vector<double> TakeLatenciesMs() override;
  std::vector<double> TakeChunkRowSteps() override;

  int execute_steps() const { return execute_steps_; }
  int horizon() const { return horizon_; }

 private:
  explicit ServerDriver(client::ChunkExecutor executor) : executor_(std::move(executor)) {}
  absl::Status Ask(PourEnv& env);  // Sends the current observation to the executor.

  client::PolicyClient* client_ = nullptr;
  OffscreenRenderer* renderer_ = nullptr;
  ServerDriverOptions options_;
  int execute_steps_ = 0, horizon_ = 0;
  client::ChunkExecutor executor_;
  std::vector<double> latencies_ms_;
  std::vector<double> row_steps_;  // TakeChunkRowSteps.
  int64_t last_chunk_ = -1;        // The chunk whose rows row_steps_ has.
};

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_SERVER_DRIVER_H_
