// The fleet harness (`diffclone_sim fleet`, docs/simulation.md "The fleet harness"): N simulated
// Pandas in one process, each a robot as diffclone_robot drives one, against one policy
// server. Each robot has its own thread, PourEnv, OffscreenRenderer (a GL context belongs to
// the thread that made it), PolicyClient and Control stream, and runs the loop of
// client/robot/robot_loop.cc: ChunkExecutor with the adaptive ask-ahead, SafetyFilter between
// the chunks and the arm, a hold when there is no target.
//
// Real time (the default): each robot's tick k is due at k control periods (10 ms) after its
// episode began on the wall clock, and nobody waits for the server: a late chunk means the
// arm follows its current chunk past execute_steps (overrun), then holds. When the harness
// itself falls behind (tick k starts a period or more late), the arm still lives through the
// ticks it missed: the environment steps them with the last commanded target, as a real
// controller keeps its last target, and they are counted (harness_missed_ticks), apart from the
// policy's own lateness.
// Lockstep (`lockstep`): the same robots with simulated time standing still during calls
// (diffclone_sim eval's semantics: ask when the chunk is used up, wait for the answer), for
// reproducible tests and as the zero-latency reference. Bit for bit only when the server does
// not batch the robots' requests together (docs/api.md, "seed": a shared batch changes the
// chunks by up to 1e-5 rad, which an episode can amplify).
//
// What it measures, per robot and for the fleet (FleetFigures): eval's table (mean reward,
// success and all-poured rates), where each tick's target came from (on time, overrun,
// held), how often the safety filter changed a target, the commanded motion after the filter
// against the Franka Panda's limits (MotionStats), the step of the executor's target at chunk
// switches against the one within chunks, Act latency, and the harness's CPU time per tick.
#ifndef DIFFCLONE_SIM_CLIENT_FLEET_H_
#define DIFFCLONE_SIM_CLIENT_FLEET_H_

#include <atomic>
#include <cstdint>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "client/chunk_executor.h"
#include "client/policy_client.h"
#include "client/robot/safety_filter.h"
#include "sim_client/episode.h"
#include "sim_client/eval_report.h"
#include "sim_client/motion_stats.h"
#include "sim_client/pour_env.h"
#include "sim_client/renderer.h"

namespace diffclone::sim {

// Robot r's PolicyClient is seeded policy_seed + r * kRobotSeedStride: the robots' sampling
// noise never overlaps (a robot makes far fewer calls than this), and a run is reproducible.
inline constexpr uint64_t kRobotSeedStride = 1000000;

struct FleetOptions {
  // The server connection (target, model, scheduler, steps, timeout, TLS, token). Its `seed`
  // is not used: each robot's is policy_seed + robot * kRobotSeedStride.
  client::PolicyClientOptions policy{};
  uint64_t policy_seed = 0;
  absl::Duration wait_for_server = absl::Seconds(120);

  int robots = 1;
  int episodes = 1;      // Per robot.
  uint64_t seed = 0;     // Robot r's episode e runs on tank seed seed + r * episodes + e.
  PourEnvOptions env{};  // Scene and horizon (an episode ends when done or at the horizon).
  int width = 320, height = 240;  // The camera image.
  RenderBackend backend = RenderBackend::kAuto;
  std::string camera = "newerview";

  bool lockstep = false;  // Simulated time stands still during calls (see above).
  int execute_steps = 0;  // Rows run per chunk; 0: the model's (ModelInfo).
  // How a new chunk takes over (client/chunk_executor.h). Unset: inpaint where the model
  // supports it (ModelInfo.supports_prefix_actions), else none (ResolveFleetOptions).
  std::optional<client::Continuation> continuation{};
  int blend_steps = 4;          // kBlend.
  int soft_overlap_steps = -1;  // kInpaint.
  // The safety filter (its rate_hz is set from env.control_hz). The Panda's joint limits are
  // the scene's (kJointLower, kJointUpper).
  robot::SafetyOptions safety{};
  // Every chunk reaches the executor this much later than the server's answer, and its
  // latency_ms says so: a slower server or network, on the client side.
  double extra_latency_ms = 0;
  // The slowest the robots may play a chunk when the latency is longer than it can hide
  // (ChunkExecutorOptions::min_rate); 1: never slower. Real time only.
  double min_rate = 1.0;

  bool keep_targets = false;  // Keep every commanded target (RobotReport::targets), for tests.
};

// Tank seed of robot `index`'s episode `episode`: seed + robot * episodes + episode.
uint64_t FleetEpisodeSeed(const FleetOptions& options, int index, int episode);
// policy_seed + index * kRobotSeedStride: robot `index`'s PolicyClient seed.
uint64_t FleetPolicySeed(const FleetOptions& options, int index);

// The options with what the served model decides filled in: execute_steps (the model's when
// 0) and continuation (when unset; client::ResolveContinuation's "auto"). FAILED_PRECONDITION
// when the model does not fit the Panda (7 joints in, 7 targets out, an image encoder);
// INVALID_ARGUMENT, naming the option, for options that do not make sense (inpaint on a model
// that cannot continue a motion among them).
absl::StatusOr<FleetOptions> ResolveFleetOptions(const FleetOptions& options,
                                                 const v1::ModelInfo& info);

// What one robot did over its episodes.
struct RobotReport {
  int robot = 0;
  uint64_t policy_seed = 0;
  std::vector<EpisodeResult> episodes{};  // In order; latencies_ms: its chunks' Act latency.
  // Ticks the harness ran (one target each), by where the target came from: a chunk's planned
  // rows or a blend (on time), a row past execute_steps (overrun: the next chunk was late), no
  // row at all (held).
  int64_t ticks = 0, on_time_ticks = 0, overrun_ticks = 0, held_ticks = 0;
  // Ticks the harness started too late for, which the arm lived through with the last
  // commanded target. Simulated ticks = ticks + missed_ticks.
  int64_t missed_ticks = 0;
  // Ticks whose target the safety filter changed (clamped or rate-limited), or refused.
  int64_t filter_changed_ticks = 0, filter_rejected_ticks = 0;
  int64_t chunks = 0, call_failures = 0;
  // The commanded targets after the filter, tick by tick (the harness's ticks: a missed tick
  // repeats the last target, which is the harness's fault, not the policy's or the filter's).
  MotionStats motion;
  // The largest-over-joints |change| of the executor's target (before the filter, rad) from
  // the previous tick's target, on ticks where the chunk changed and on the other ticks. Ticks
  // after a hold, or an episode's first, have no previous target and count in neither.
  std::vector<double> switch_steps{}, within_steps{};
  double cpu_seconds = 0;  // The robot thread's CPU time (CLOCK_THREAD_CPUTIME_ID).
  double rate_sum = 0;     // The executor's play rate summed over the ticks (min_rate).
  // keep_targets: the target the arm was given on every simulated tick, missed ones included,
  // episode after episode.
  std::vector<std::vector<double>> targets{};
};

// The report's figures over some robots (one, or the fleet).
struct FleetFigures {
  EvalSummary eval{};  // mean_reward, success_rate, full_rate, lengths.
  std::vector<double> rewards{};
  std::vector<uint64_t> seeds{};
  int64_t ticks = 0, on_time_ticks = 0, overrun_ticks = 0, held_ticks = 0, missed_ticks = 0;
  int64_t filter_changed_ticks = 0, filter_rejected_ticks = 0;
  double filter_changed_fraction = 0;  // filter_changed_ticks / ticks.
  MotionSummary motion{};
  int64_t switches = 0;
  double switch_step_p99 = 0, switch_step_max = 0, within_step_p99 = 0, within_step_max = 0;
  int64_t chunks = 0, call_failures = 0;
  double act_latency_p50_ms = 0, act_latency_p99_ms = 0;
  double cpu_ms_per_tick = 0;  // Harness CPU time per simulated tick.
  double mean_rate = 1;        // Rows played per tick, on average: below 1, slowed down.
};
FleetFigures ComputeFigures(std::span<const RobotReport> robots);

struct FleetReport {
  FleetOptions options;  // Resolved.
  std::string model{};
  std::vector<RobotReport> robots{};
  std::vector<FleetFigures> per_robot{};
  FleetFigures fleet{};
  double wall_seconds = 0;
};

// One robot of the fleet: its environment, renderer, policy client, Control stream, chunk
// executor and safety filter. Create, Run and destroy it on one thread (the renderer's GL
// context is current there).
class FleetRobot {
 public:
  // `options` resolved (ResolveFleetOptions); `index`: the robot's, from 0.
  static absl::StatusOr<std::unique_ptr<FleetRobot>> Create(const FleetOptions& options, int index);
  ~FleetRobot();

  // Runs the robot's episodes. CANCELLED when `stop` is set first (checked every tick); the
  // first error of the environment, the renderer or, in lockstep, a policy call otherwise (in
  // real time failed calls are counted and the robot holds and asks again, backing off).
  absl::StatusOr<RobotReport> Run(const std::atomic<bool>& stop);

 private:
  FleetRobot(const FleetOptions& options, int index, robot::SafetyFilter safety,
             client::ChunkExecutor executor);
  absl::Status RunEpisode(int episode, const std::atomic<bool>& stop, RobotReport* report);
  absl::Status Ask(int64_t tick);  // Renders, observes and sends; the executor gets the call.

  FleetOptions options_;
  int robot_;
  robot::SafetyFilter safety_;
  client::ChunkExecutor executor_;  // Destroyed last: its call is cancelled with the stream.
  std::unique_ptr<PourEnv> env_;
  std::unique_ptr<OffscreenRenderer> renderer_;
  std::unique_ptr<client::PolicyClient> client_;
  std::unique_ptr<client::ControlStream> stream_;
};

// Waits for the server, reads its model, resolves the options, runs the robots on their
// threads (made together, started together) and gathers the report. The first robot's error
// stops the others and is returned, naming the robot.
absl::StatusOr<FleetReport> RunFleet(const FleetOptions& options);

// Markdown: a row per robot and the fleet's (rewards, tick sources, filter, motion against the
// Franka limits, switch steps, latency, CPU), then the fleet's motion per joint, and a line on
// whether the harness kept the control rate.
std::string FormatFleetReport(const FleetReport& report);
// The report's JSON: the fleet's figures at the top (robots, episodes, mean_reward,
// success_rate, full_rate, harness_missed_ticks, filter_changed_fraction, switch_step_p99,
// within_step_p99, max_acceleration per joint, act_latency_ms {p50, p99}, rewards, seeds,
// ...), the settings (continuation, lockstep, ...), and per_robot with the same figures.
nlohmann::json FleetReportJson(const FleetReport& report);

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_FLEET_H_
