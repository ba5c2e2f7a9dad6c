// diffclone_sim: the pouring simulation as a program.
//   diffclone_sim record --episodes N --seed S --out DIR      the expert's demonstrations
//   diffclone_sim eval --expert --episodes 25 --seed 0         the expert's table, no server
//   diffclone_sim eval --server HOST:PORT --episodes 25 ...   closed loop through the server
//   diffclone_sim bridge --listen 0.0.0.0:50061 --episodes 3   the Panda as a RobotBridge
//   diffclone_sim fleet --server HOST:PORT --robots N ...     N Pandas in real time, one server
#include <signal.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/time/time.h"
#include "client/policy_client.h"
#include "client/robot/safety_flags.h"
#include "common/status_macros.h"
#include "sim_client/demo_recorder.h"
#include "sim_client/eval_report.h"
#include "sim_client/fleet.h"
#include "sim_client/pour_expert.h"
#include "sim_client/renderer.h"
#include "sim_client/rollout_video.h"
#include "sim_client/server_driver.h"
#include "sim_client/sim_robot_bridge.h"

ABSL_FLAG(int, episodes, 25,
          "Rollouts to run (record: trajectories to write; fleet: episodes per robot).");
ABSL_FLAG(uint64_t, seed, 0,
          "Seed of the first rollout; rollout i uses seed + i (fleet: robot r's episode e uses "
          "seed + r * episodes + e).");
ABSL_FLAG(std::string, scene, "", "MJCF scene (default: sim_client/assets/pour.xml).");
ABSL_FLAG(int, horizon, 2000, "Control steps per episode at most (the task's is 2000, 20 s).");
ABSL_FLAG(int, width, 320, "Camera image width (pixels).");
ABSL_FLAG(int, height, 240, "Camera image height (pixels).");
ABSL_FLAG(std::string, backend, "auto",
          "Offscreen rendering: auto (EGL, else OSMesa), egl, osmesa.");
// record
ABSL_FLAG(std::string, out, "", "record: the dataset directory.");
ABSL_FLAG(int, frame_every, 1, "record: control steps between camera frames.");
ABSL_FLAG(int, jpeg_quality, 90, "record: JPEG quality of the frames (1-100).");
// eval
ABSL_FLAG(bool, expert, false, "eval: drive with the scripted expert instead of a server.");
ABSL_FLAG(std::string, server, "", "eval, fleet: the policy server, HOST:PORT.");
ABSL_FLAG(std::string, token_file, "",
          "eval, fleet: a file holding the bearer token for a server run with --auth_tokens (the "
          "token alone, or a NAME TOKEN line of the server's file).");
ABSL_FLAG(std::string, model, "", "eval, fleet: the server's model (default: its default model).");
ABSL_FLAG(std::string, scheduler, "", "eval, fleet: ddpm or ddim (default: the model's).");
ABSL_FLAG(int, steps, 0, "eval, fleet: denoising steps (default: the model's).");
ABSL_FLAG(double, eta, -1,
          "eval, fleet: DDIM's eta in [0, 1] (0: deterministic, 1: DDPM-like noise); -1: the "
          "model's default.");
ABSL_FLAG(int, min_steps, 0,
          "fleet: the fewest denoising steps a robot accepts; with it, each call carries a "
          "latency budget (the time the robot's planned rows last), and a server with "
          "--batching step shortens schedules to meet it (docs/api.md, \"Deadlines and "
          "priorities\"). 0: never shortened, no budget.");
ABSL_FLAG(int, execute_steps, 0,
          "eval, fleet: rows of each chunk executed before asking again (default: the "
          "model's).");
ABSL_FLAG(int, ask_early_steps, 0,
          "eval: ask for the next chunk this many steps before the current one runs out; the "
          "arm keeps moving meanwhile (0: ask when it has run out, time stands still).");
ABSL_FLAG(uint64_t, policy_seed, 0,
          "eval, fleet: seed of the server's sampling noise; call i of the run uses "
          "policy_seed + i (fleet: robot r's call i, policy_seed + r * 1000000 + i).");
ABSL_FLAG(absl::Duration, timeout, absl::Seconds(30), "eval, fleet: deadline of each Act call.");
ABSL_FLAG(absl::Duration, wait_for_server, absl::Seconds(120),
          "eval, fleet: how long to wait for the server to report SERVING.");
ABSL_FLAG(std::string, json, "", "eval, fleet: write the results as JSON to this file.");
ABSL_FLAG(std::string, video, "", "eval: write rollout 0 as an MP4 video to this file.");
ABSL_FLAG(std::string, continuation, "auto",
          "eval, fleet: how a new chunk takes over: inpaint (the request carries the rows executed "
          "while it is computed, with --ask_early_steps), blend (over --blend_steps), none, or "
          "auto: inpaint where the model supports it, else none.");
ABSL_FLAG(int, blend_steps, 4, "eval, fleet: --continuation blend: steps of the blend.");
ABSL_FLAG(
    int, soft_overlap_steps, -1,
    "eval, fleet: --continuation inpaint: rows of the current chunk past those executed during "
    "the call sent as a soft guide; -1: all it has left, which measured smoothest "
    "(docs/results.md).");
// fleet, with eval's policy flags above and the safety filter's (client/robot/safety_flags.h:
// --motion_limits, --max_joint_speed, --max_joint_velocity, --max_joint_acceleration,
// --max_joint_jerk, --position_margin)
ABSL_FLAG(int, robots, 2, "fleet: simulated Pandas, each on its own thread and Control stream.");
ABSL_FLAG(bool, lockstep, false,
          "fleet: simulated time stands still during calls (eval's semantics: reproducible, the "
          "zero-latency reference); default: real time, 100 Hz on the wall clock.");
ABSL_FLAG(double, min_rate, 0.25,
          "fleet: the slowest a robot may play a chunk (rows per tick) when the latency is "
          "longer than a chunk can hide, as diffclone_robot; 1: never slower (a late chunk "
          "overruns, then the arm holds).");
ABSL_FLAG(double, extra_latency_ms, 0,
          "fleet: every chunk reaches the robot this many ms after the server's answer (a "
          "slower server or network).");
// bridge
ABSL_FLAG(std::string, listen, "0.0.0.0:50061", "bridge: the RobotBridge's address, HOST:PORT.");
ABSL_FLAG(bool, realtime, false,
          "bridge: step at 100 Hz on the wall clock with the latest target, as a real "
          "controller does (default: lockstep, one step per target received).");
ABSL_FLAG(int, camera_jpeg_quality, 90, "bridge: JPEG quality of the camera frames; 0: raw RGB.");
ABSL_FLAG(int, corrupt_every_nth_frame, 0,
          "bridge: fault injection: send every n-th camera frame as bytes that do not decode.");

namespace {

namespace sim = diffclone::sim;
namespace client = diffclone::client;
using Clock = std::chrono::steady_clock;

int Fail(const std::string& message) {
  std::cerr << "diffclone_sim: " << message << "\n";
  return 1;
}

// --eta: unset below 0 (PolicyClient::Create refuses values above 1).
std::optional<float> EtaFlag() {
  const double eta = absl::GetFlag(FLAGS_eta);
  return eta < 0 ? std::nullopt : std::optional<float>(static_cast<float>(eta));
}

absl::StatusOr<sim::RenderBackend> ParseBackend(const std::string& name) {
  if (name == "auto") return sim::RenderBackend::kAuto;
  if (name == "egl") return sim::RenderBackend::kEgl;
  if (name == "osmesa") return sim::RenderBackend::kOsmesa;
  return absl::InvalidArgumentError(
      absl::StrCat("--backend: '", name, "' is not auto, egl or osmesa"));
}

absl::StatusOr<std::unique_ptr<sim::OffscreenRenderer>> MakeRenderer(const sim::PourEnv& env) {
  DC_ASSIGN_OR_RETURN(sim::RenderBackend backend, ParseBackend(absl::GetFlag(FLAGS_backend)));
  return sim::OffscreenRenderer::Create(env.model(), absl::GetFlag(FLAGS_width),
                                        absl::GetFlag(FLAGS_height), backend);
}

absl::StatusOr<std::unique_ptr<sim::ExpertDriver>> MakeExpert(const sim::PourEnv& env) {
  DC_ASSIGN_OR_RETURN(std::unique_ptr<sim::PourExpert> expert, sim::PourExpert::Create(env));
  return std::make_unique<sim::ExpertDriver>(std::move(expert));
}

int Record(sim::PourEnv& env) {
  const std::string out = absl::GetFlag(FLAGS_out);
  if (out.empty()) return Fail("record: --out DIR is required");
  auto renderer = MakeRenderer(env);
  if (!renderer.ok()) return Fail(std::string(renderer.status().message()));
  auto recorder = sim::DemoRecorder::Create(renderer->get(),
                                            {.dir = out,
                                             .frame_every = absl::GetFlag(FLAGS_frame_every),
                                             .jpeg_quality = absl::GetFlag(FLAGS_jpeg_quality)});
  if (!recorder.ok()) return Fail(std::string(recorder.status().message()));
  auto driver = MakeExpert(env);
  if (!driver.ok()) return Fail(std::string(driver.status().message()));
  const uint64_t first = absl::GetFlag(FLAGS_seed);
  const auto t0 = Clock::now();
  for (int i = 0; i < absl::GetFlag(FLAGS_episodes); ++i) {
    (*recorder)->BeginTrajectory(i, first + i);
    absl::StatusOr<sim::EpisodeResult> result =
        sim::RunEpisode(env, **driver, first + i, recorder->get());
    if (!result.ok()) return Fail(absl::StrCat("trajectory ", i, ": ", result.status().message()));
    if (absl::Status s = (*recorder)->EndTrajectory(*result); !s.ok()) {
      return Fail(std::string(s.message()));
    }
    std::printf("trajectory %d seed %llu: reward %.1f, %d steps\n", i,
                static_cast<unsigned long long>(first + i), result->final_reward, result->length);
    std::fflush(stdout);
  }
  if (absl::Status s = (*recorder)->Finish(first, "expert"); !s.ok()) {
    return Fail(std::string(s.message()));
  }
  std::printf("wrote %d trajectories to %s in %.1f s (%s rendering)\n",
              absl::GetFlag(FLAGS_episodes), out.c_str(),
              std::chrono::duration<double>(Clock::now() - t0).count(),
              (*renderer)->backend_name());
  return 0;
}

int Eval(sim::PourEnv& env) {
  const bool expert = absl::GetFlag(FLAGS_expert);
  const std::string server = absl::GetFlag(FLAGS_server);
  if (expert == !server.empty()) return Fail("eval: give exactly one of --expert and --server");
  const std::string video_path = absl::GetFlag(FLAGS_video);

  // Rendering is needed for the server's images and the video only.
  std::unique_ptr<sim::OffscreenRenderer> renderer;
  if (!expert || !video_path.empty()) {
    auto made = MakeRenderer(env);
    if (!made.ok()) return Fail(std::string(made.status().message()));
    renderer = *std::move(made);
  }

  std::unique_ptr<client::PolicyClient> policy;
  std::unique_ptr<sim::Driver> driver;
  std::string label = "expert";
  nlohmann::json extra = {{"policy", "expert"}};
  if (expert) {
    auto made = MakeExpert(env);
    if (!made.ok()) return Fail(std::string(made.status().message()));
    driver = *std::move(made);
  } else {
    client::PolicyClientOptions options{.target = server,
                                        .model = absl::GetFlag(FLAGS_model),
                                        .scheduler = absl::GetFlag(FLAGS_scheduler),
                                        .num_inference_steps = absl::GetFlag(FLAGS_steps),
                                        .eta = EtaFlag(),
                                        .seed = absl::GetFlag(FLAGS_policy_seed),
                                        .timeout = absl::GetFlag(FLAGS_timeout)};
    options.token_file = absl::GetFlag(FLAGS_token_file);
    auto made = client::PolicyClient::Create(options);
    if (!made.ok()) return Fail(std::string(made.status().message()));
    policy = *std::move(made);
    if (absl::Status s = policy->WaitForServing(absl::GetFlag(FLAGS_wait_for_server)); !s.ok()) {
      return Fail(std::string(s.message()));
    }
    auto info = policy->GetModelInfo();
    if (!info.ok()) return Fail(std::string(info.status().message()));
    absl::StatusOr<client::Continuation> continuation = client::ResolveContinuation(
        absl::GetFlag(FLAGS_continuation), info->supports_prefix_actions(), "--continuation");
    if (!continuation.ok()) return Fail(std::string(continuation.status().message()));
    auto server_driver =
        sim::ServerDriver::Create(policy.get(), renderer.get(),
                                  {.execute_steps = absl::GetFlag(FLAGS_execute_steps),
                                   .ask_early_steps = absl::GetFlag(FLAGS_ask_early_steps),
                                   .continuation = *continuation,
                                   .blend_steps = absl::GetFlag(FLAGS_blend_steps),
                                   .soft_overlap_steps = absl::GetFlag(FLAGS_soft_overlap_steps),
                                   .camera = "newerview"});
    if (!server_driver.ok()) return Fail(std::string(server_driver.status().message()));
    label = absl::StrCat(info->name(), " via ", server);
    extra = {{"policy", "server"},
             {"server", server},
             {"model", info->name()},
             {"model_version", info->version()},
             {"scheduler", absl::GetFlag(FLAGS_scheduler)},
             {"num_inference_steps", absl::GetFlag(FLAGS_steps)},
             {"eta", absl::GetFlag(FLAGS_eta)},
             {"execute_steps", (*server_driver)->execute_steps()},
             {"ask_early_steps", absl::GetFlag(FLAGS_ask_early_steps)},
             {"continuation", client::ContinuationName(*continuation)},
             {"blend_steps", absl::GetFlag(FLAGS_blend_steps)},
             {"soft_overlap_steps", absl::GetFlag(FLAGS_soft_overlap_steps)},
             {"policy_seed", absl::GetFlag(FLAGS_policy_seed)}};
    driver = *std::move(server_driver);
  }

  std::unique_ptr<sim::RolloutVideo> video;
  if (!video_path.empty()) {
    auto made = sim::RolloutVideo::Create(renderer.get(), video_path, env.options().control_hz);
    if (!made.ok()) return Fail(std::string(made.status().message()));
    video = *std::move(made);
  }

  const uint64_t first = absl::GetFlag(FLAGS_seed);
  std::vector<sim::EpisodeResult> results;
  const auto t0 = Clock::now();
  long long steps = 0;
  for (int i = 0; i < absl::GetFlag(FLAGS_episodes); ++i) {
    absl::StatusOr<sim::EpisodeResult> result =
        sim::RunEpisode(env, *driver, first + i, i == 0 ? video.get() : nullptr);
    if (!result.ok()) return Fail(absl::StrCat("rollout ", i, ": ", result.status().message()));
    if (i == 0 && video) video->Close();
    steps += result->length;
    std::printf("rollout %d seed %llu: reward %.1f, %d steps", i,
                static_cast<unsigned long long>(result->seed), result->final_reward,
                result->length);
    if (!result->latencies_ms.empty()) {
      std::printf(", %zu Act calls", result->latencies_ms.size());
    }
    std::printf("\n");
    std::fflush(stdout);
    results.push_back(*std::move(result));
  }
  const double wall = std::chrono::duration<double>(Clock::now() - t0).count();
  const sim::EvalSummary summary = sim::Summarize(results);
  std::printf("\n%s\n", sim::FormatTable(label, summary).c_str());
  std::printf("wall time %.1f s for %lld control steps (%.0f steps/s)\n", wall, steps,
              steps / wall);
  if (video)
    std::printf("video of rollout 0: %s (%d frames)\n", video_path.c_str(), video->frames());
  if (const std::string path = absl::GetFlag(FLAGS_json); !path.empty()) {
    extra["episodes"] = absl::GetFlag(FLAGS_episodes);
    extra["seed"] = first;
    extra["wall_seconds"] = wall;
    std::ofstream out(path);
    out << sim::ToJson(results, summary, extra).dump(2) << "\n";
    if (!out) return Fail(absl::StrCat(path, ": cannot write the JSON results"));
  }
  return 0;
}

std::atomic<bool> g_stop{false};
void OnSignal(int) { g_stop.store(true); }

int Bridge() {
  const int episodes = absl::GetFlag(FLAGS_episodes);
  absl::StatusOr<sim::RenderBackend> backend = ParseBackend(absl::GetFlag(FLAGS_backend));
  if (!backend.ok()) return Fail(std::string(backend.status().message()));
  auto bridge = sim::SimRobotBridge::Create(
      {.env = {.scene = absl::GetFlag(FLAGS_scene), .horizon = absl::GetFlag(FLAGS_horizon)},
       .first_seed = absl::GetFlag(FLAGS_seed),
       .episodes = episodes,
       .realtime = absl::GetFlag(FLAGS_realtime),
       .width = absl::GetFlag(FLAGS_width),
       .height = absl::GetFlag(FLAGS_height),
       .backend = *backend,
       .jpeg_quality = absl::GetFlag(FLAGS_camera_jpeg_quality),
       .corrupt_every_nth_frame = absl::GetFlag(FLAGS_corrupt_every_nth_frame)});
  if (!bridge.ok()) return Fail(std::string(bridge.status().message()));
  const std::string address = absl::GetFlag(FLAGS_listen);
  int port = 0;
  grpc::ServerBuilder builder;
  builder.AddListeningPort(address, grpc::InsecureServerCredentials(), &port);
  builder.RegisterService(bridge->get());
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (server == nullptr || port == 0)
    return Fail(absl::StrCat("--listen ", address, ": cannot listen"));
  std::printf(
      "RobotBridge (simulated Panda, %s) listening on port %d; %d episodes from seed %llu\n",
      absl::GetFlag(FLAGS_realtime) ? "real time" : "lockstep", port, episodes,
      static_cast<unsigned long long>(absl::GetFlag(FLAGS_seed)));
  std::fflush(stdout);
  signal(SIGINT, OnSignal);
  signal(SIGTERM, OnSignal);
  size_t reported = 0;
  while (!g_stop.load()) {
    (*bridge)->WaitForEpisodes(static_cast<int>(reported) + 1, absl::Milliseconds(200));
    const std::vector<sim::SimEpisode> done = (*bridge)->finished_episodes();
    for (; reported < done.size(); ++reported) {
      const sim::SimEpisode& e = done[reported];
      std::printf(
          "episode %zu seed %llu: reward %.1f, %d steps, %llu targets, %d sessions, "
          "%llu watchdog holds\n",
          reported, static_cast<unsigned long long>(e.seed), e.reward, e.length,
          static_cast<unsigned long long>(e.targets), e.sessions,
          static_cast<unsigned long long>(e.watchdog_holds));
      std::fflush(stdout);
    }
    if (static_cast<int>(reported) >= episodes) break;
  }
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(1));
  std::vector<sim::EpisodeResult> results;
  for (const sim::SimEpisode& e : (*bridge)->finished_episodes()) {
    sim::EpisodeResult r;
    r.seed = e.seed;
    r.final_reward = e.reward;
    r.length = e.length;
    results.push_back(std::move(r));
  }
  if (!results.empty()) {
    std::printf(
        "\n%s\n",
        sim::FormatTable("diffclone_robot via RobotBridge", sim::Summarize(results)).c_str());
  }
  return 0;
}

int Fleet() {
  const std::string server = absl::GetFlag(FLAGS_server);
  if (server.empty()) return Fail("fleet: --server HOST:PORT is required");
  absl::StatusOr<sim::RenderBackend> backend = ParseBackend(absl::GetFlag(FLAGS_backend));
  if (!backend.ok()) return Fail(std::string(backend.status().message()));
  absl::StatusOr<diffclone::robot::SafetyOptions> safety =
      diffclone::robot::SafetyOptionsFromFlags();
  if (!safety.ok()) return Fail(std::string(safety.status().message()));
  sim::FleetOptions options;
  options.policy = {.target = server,
                    .model = absl::GetFlag(FLAGS_model),
                    .scheduler = absl::GetFlag(FLAGS_scheduler),
                    .num_inference_steps = absl::GetFlag(FLAGS_steps),
                    .eta = EtaFlag(),
                    .min_inference_steps = absl::GetFlag(FLAGS_min_steps),
                    .timeout = absl::GetFlag(FLAGS_timeout)};
  options.policy.token_file = absl::GetFlag(FLAGS_token_file);
  options.policy_seed = absl::GetFlag(FLAGS_policy_seed);
  options.wait_for_server = absl::GetFlag(FLAGS_wait_for_server);
  options.robots = absl::GetFlag(FLAGS_robots);
  options.episodes = absl::GetFlag(FLAGS_episodes);
  options.seed = absl::GetFlag(FLAGS_seed);
  options.env = {.scene = absl::GetFlag(FLAGS_scene), .horizon = absl::GetFlag(FLAGS_horizon)};
  options.width = absl::GetFlag(FLAGS_width);
  options.height = absl::GetFlag(FLAGS_height);
  options.backend = *backend;
  options.lockstep = absl::GetFlag(FLAGS_lockstep);
  options.execute_steps = absl::GetFlag(FLAGS_execute_steps);
  // "auto" leaves it to the model (RunFleet resolves it against ModelInfo).
  if (const std::string name = absl::GetFlag(FLAGS_continuation); name != "auto") {
    absl::StatusOr<client::Continuation> continuation =
        client::ParseContinuation(name, "--continuation");
    if (!continuation.ok()) return Fail(std::string(continuation.status().message()));
    options.continuation = *continuation;
  }
  options.blend_steps = absl::GetFlag(FLAGS_blend_steps);
  options.soft_overlap_steps = absl::GetFlag(FLAGS_soft_overlap_steps);
  options.safety = *std::move(safety);
  options.extra_latency_ms = absl::GetFlag(FLAGS_extra_latency_ms);
  options.min_rate = absl::GetFlag(FLAGS_min_rate);

  absl::StatusOr<sim::FleetReport> report = sim::RunFleet(options);
  if (!report.ok()) return Fail(absl::StrCat("fleet: ", report.status().message()));
  for (const sim::RobotReport& r : report->robots) {
    for (const sim::EpisodeResult& e : r.episodes) {
      std::printf("robot %d seed %llu: reward %.1f, %d steps, %zu chunks\n", r.robot,
                  static_cast<unsigned long long>(e.seed), e.final_reward, e.length,
                  e.latencies_ms.size());
    }
  }
  std::printf("\n%s", sim::FormatFleetReport(*report).c_str());
  if (const std::string path = absl::GetFlag(FLAGS_json); !path.empty()) {
    std::ofstream out(path);
    out << sim::FleetReportJson(*report).dump(2) << "\n";
    if (!out) return Fail(absl::StrCat(path, ": cannot write the JSON results"));
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "The MuJoCo pouring simulation.\n"
      "  diffclone_sim record --episodes N --seed S --out DIR\n"
      "  diffclone_sim eval (--expert | --server HOST:PORT) [--episodes 25] [--seed 0]\n"
      "      [--execute_steps 8] [--ask_early_steps 0] [--json OUT] [--video OUT.mp4]\n"
      "  diffclone_sim bridge [--listen 0.0.0.0:50061] [--episodes 3] [--seed 0] [--realtime]\n"
      "      the simulated Panda as a RobotBridge for diffclone_robot; exits after --episodes\n"
      "  diffclone_sim fleet --server HOST:PORT [--robots 2] [--episodes 25] [--seed 0]\n"
      "      [--lockstep] [--continuation auto|none|blend|inpaint] [--motion_limits "
      "franka|velocity]\n"
      "      [--extra_latency_ms 0] [--min_rate 0.25] [--min_steps 0] [--json OUT]\n"
      "      N Pandas in one process, each driven as diffclone_robot drives one, 100 Hz on the\n"
      "      wall clock: rewards, late and held ticks, the safety filter, the commanded motion\n"
      "      against the Franka limits (docs/simulation.md, \"The fleet harness\")");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  if (args.size() != 2) {
    return Fail("give one command, record, eval, bridge or fleet (see --help)");
  }
  const std::string command = args[1];
  if (command != "record" && command != "eval" && command != "bridge" && command != "fleet") {
    return Fail(absl::StrCat("unknown command '", command, "': record, eval, bridge or fleet"));
  }
  if (absl::GetFlag(FLAGS_episodes) < 1) return Fail("--episodes must be >= 1");
  if (command == "bridge") return Bridge();
  if (command == "fleet") return Fleet();
  auto env = sim::PourEnv::Create(
      {.scene = absl::GetFlag(FLAGS_scene), .horizon = absl::GetFlag(FLAGS_horizon)});
  if (!env.ok()) return Fail(std::string(env.status().message()));
  return command == "record" ? Record(**env) : Eval(**env);
}
