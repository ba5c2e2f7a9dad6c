// diffclone_robot: the thin client that runs beside a robot (docs/hardware.md).
//   diffclone_robot run --server HOST:PORT --bridge HOST:PORT [--camera bridge|0|URL|FILE|DIR]
//   diffclone_robot replay --server HOST:PORT --dataset DIR
#include <signal.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <ctime>
#include <iostream>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/time/time.h"
#include "client/camera/camera_source.h"
#include "client/connection_flags.h"
#include "client/policy_client.h"
#include "client/robot/bridge_client.h"
#include "client/robot/replay.h"
#include "client/robot/robot_loop.h"
#include "client/robot/safety_flags.h"
#include "client/robot/session_log.h"
#include "common/status_macros.h"

// The policy server.
ABSL_FLAG(std::string, server, "localhost:50051",
          "The policy server, HOST:PORT, or any gRPC target (dns:///policy-headless:50051 with "
          "--load_balancing round_robin).");
ABSL_FLAG(std::string, model, "", "The server's model (default: its default model).");
ABSL_FLAG(std::string, scheduler, "", "ddpm or ddim (default: the model's).");
ABSL_FLAG(int, steps, 0, "Denoising steps (default: the model's).");
ABSL_FLAG(std::optional<uint64_t>, policy_seed, std::nullopt,
          "Seed of the server's sampling noise; call i uses policy_seed + i (default: the "
          "server draws one per call).");
ABSL_FLAG(absl::Duration, timeout, absl::Seconds(2),
          "Deadline of each policy call: a chunk later than this is of no use to the arm.");
ABSL_FLAG(std::string, transport, "control",
          "run: control (one Control stream per session, answers in order) or act (one Act "
          "call per chunk).");
ABSL_FLAG(absl::Duration, wait_for_server, absl::Seconds(60),
          "How long to wait at start for the server to report SERVING.");
// The robot.
ABSL_FLAG(std::string, bridge, "localhost:50061", "run: the RobotBridge, HOST:PORT.");
ABSL_FLAG(std::string, camera, "bridge",
          "run: where frames come from: bridge (the bridge's GetState), a V4L2 device index "
          "(0), an RTSP/HTTP URL, a video file, or a folder of images.");
ABSL_FLAG(int, camera_width, 0, "run: capture width asked of a device (0: its default).");
ABSL_FLAG(int, camera_height, 0, "run: capture height asked of a device (0: its default).");
ABSL_FLAG(double, camera_fps, 0,
          "run: frame rate of a device, or of a folder's images (0: the source's own or 10).");
ABSL_FLAG(bool, camera_loop, true, "run: start a video file or image folder again at its end.");
ABSL_FLAG(absl::Duration, max_frame_age, absl::Milliseconds(500),
          "run: a camera frame older than this is not sent (a stalled camera), as a bad frame.");
ABSL_FLAG(int, jpeg_quality, 90, "run: JPEG quality of frames sent to the server; 0: raw RGB.");
ABSL_FLAG(int, image_short_side, 0,
          "run: resize frames so their short side is this before sending (0: as captured).");
// The control loop.
ABSL_FLAG(double, rate_hz, 100, "run: control ticks per second: one target per tick.");
ABSL_FLAG(int, execute_steps, 0, "run: rows of each chunk run before switching (0: the model's).");
ABSL_FLAG(int, ask_ahead, -1,
          "run: ticks before a chunk's execute_steps run out at which the next call goes out; "
          "-1: from the measured latency.");
ABSL_FLAG(std::string, continuation, "auto",
          "run: how a new chunk takes over from the one under way. inpaint: the request carries "
          "the rows executed while it is computed and the chunk continues them; blend: a "
          "linear blend over --blend_steps ticks; none: at once; auto: inpaint where the model "
          "supports it, else none (docs/api.md, \"Continuing the motion\").");
ABSL_FLAG(double, min_rate, 0.25,
          "run: the slowest the robot may play a chunk (rows per tick) when the latency is "
          "longer than a chunk can hide (with --ask_ahead -1, else 1), so that the arm slows down "
          "instead of stopping and starting; 1: never slower (a late chunk overruns, then the "
          "arm holds).");
ABSL_FLAG(int, blend_steps, 4, "run: --continuation blend: ticks of the blend.");
ABSL_FLAG(int, soft_overlap_steps, -1,
          "run: --continuation inpaint: rows of the current chunk past those executed during "
          "the call sent as a soft guide; -1: all it has left, which measured smoothest "
          "(docs/results.md).");
// The safety filter's flags (--motion_limits, --max_joint_speed, --max_joint_velocity,
// --max_joint_acceleration, --max_joint_jerk, --position_margin): client/robot/safety_flags.h.
ABSL_FLAG(bool, dry_run, false, "run: compute and record targets but send none to the bridge.");
ABSL_FLAG(absl::Duration, duration, absl::InfiniteDuration(),
          "run: end each session after this long (default: when the bridge ends it).");
ABSL_FLAG(int, sessions, 1, "run: sessions to run one after another (0: until stopped).");
ABSL_FLAG(absl::Duration, hold_after, absl::Milliseconds(200),
          "run: the bridge holds the arm when no target comes for this long.");
ABSL_FLAG(absl::Duration, watchdog, absl::Milliseconds(500),
          "run: cancel the target stream (the bridge holds) when a tick stalls this long.");
ABSL_FLAG(absl::Duration, bridge_timeout, absl::Seconds(1),
          "run: end the session when the bridge gives no state for this long.");
ABSL_FLAG(absl::Duration, state_stall, absl::Milliseconds(250),
          "run: a state whose step and timestamp_ns stay the same this long counts as no state "
          "(a hung driver serving its last reading); not checked when the bridge leaves both "
          "at 0.");
ABSL_FLAG(std::string, record_dir, "diffclone_sessions",
          "run: every session is recorded under this folder (empty: not recorded).");
ABSL_FLAG(bool, record_frames, false, "run: also save the JPEG frames sent to the server.");
// replay
ABSL_FLAG(std::string, dataset, "",
          "replay: a dataset folder in the simulation's layout: a diffclone_sim record folder, or "
          "a TOTO pickle converted by model/python/train/toto_to_sim.py.");
ABSL_FLAG(int, every, 4, "replay: use every n-th frame of each trajectory.");
ABSL_FLAG(int, max_frames, 0, "replay: stop after this many frames (0: all).");
ABSL_FLAG(std::string, json, "", "replay: also write the report as JSON to this file.");

namespace {

namespace robot = diffclone::robot;
namespace client = diffclone::client;
namespace camera = diffclone::camera;

std::atomic<bool> g_stop{false};
void OnSignal(int) { g_stop.store(true); }

int Fail(const std::string& message) {
  std::cerr << "diffclone_robot: " << message << "\n";
  return 1;
}

absl::StatusOr<std::unique_ptr<client::PolicyClient>> ConnectPolicy() {
  client::PolicyClientOptions options{.target = absl::GetFlag(FLAGS_server),
                                      .model = absl::GetFlag(FLAGS_model),
                                      .scheduler = absl::GetFlag(FLAGS_scheduler),
                                      .num_inference_steps = absl::GetFlag(FLAGS_steps),
                                      .seed = absl::GetFlag(FLAGS_policy_seed),
                                      .timeout = absl::GetFlag(FLAGS_timeout)};
  client::ApplyConnectionFlags(&options);  // TLS, --token_file, --load_balancing.
  DC_ASSIGN_OR_RETURN(std::unique_ptr<client::PolicyClient> policy,
                      client::PolicyClient::Create(options));
  DC_RETURN_IF_ERROR(policy->WaitForServing(absl::GetFlag(FLAGS_wait_for_server)));
  return policy;
}

std::string SessionDir(int session) {
  const std::time_t now = std::time(nullptr);
  char stamp[32];
  std::strftime(stamp, sizeof stamp, "%Y%m%d-%H%M%S", std::localtime(&now));
  return absl::StrFormat("%s/%s-session%d", absl::GetFlag(FLAGS_record_dir), stamp, session);
}

std::string Describe(const robot::RobotSessionSummary& s) {
  std::vector<double> l = s.latencies_ms;
  std::sort(l.begin(), l.end());
  auto q = [&](double p) { return l.empty() ? 0.0 : l[size_t(p * (l.size() - 1))]; };
  return absl::StrFormat(
      "%d ticks, %d chunks (latency p50 %.1f ms, p95 %.1f ms), %d overrun and %d held ticks, "
      "%d clamped, %d rate-limited, %d failed calls (server lost %d times), %d bad frames, "
      "%d late ticks",
      s.ticks, s.chunks, q(0.5), q(0.95), s.overrun_ticks, s.hold_ticks, s.clamped_ticks,
      s.rate_limited_ticks, s.call_failures, s.server_lost, s.bad_frames, s.late_ticks);
}

int Run() {
  auto policy = ConnectPolicy();
  if (!policy.ok()) return Fail(std::string(policy.status().message()));
  auto info = (*policy)->GetModelInfo();
  if (!info.ok()) return Fail(std::string(info.status().message()));
  auto bridge = robot::BridgeClient::Create(absl::GetFlag(FLAGS_bridge));
  if (!bridge.ok()) return Fail(std::string(bridge.status().message()));
  auto robot_info = (*bridge)->GetRobotInfo(absl::Seconds(10));
  if (!robot_info.ok()) return Fail(std::string(robot_info.status().message()));
  if (static_cast<int>(info->joint_dim()) != robot_info->joint_lower_size() ||
      static_cast<int>(info->action_dim()) != robot_info->joint_lower_size()) {
    return Fail(absl::StrCat("model ", info->name(), " takes ", info->joint_dim(),
                             " joints and gives ", info->action_dim(), " targets; the robot (",
                             robot_info->name(), ") has ", robot_info->joint_lower_size()));
  }
  if (!info->has_encoder()) {
    return Fail(absl::StrCat("model ", info->name(),
                             " has no image encoder; diffclone_robot sends images"));
  }

  std::unique_ptr<camera::CameraSource> cam;
  robot::FrameGrabber grabber;
  if (const std::string spec = absl::GetFlag(FLAGS_camera); spec != "bridge") {
    auto opened = camera::CameraSource::Open({.spec = spec,
                                              .width = absl::GetFlag(FLAGS_camera_width),
                                              .height = absl::GetFlag(FLAGS_camera_height),
                                              .fps = absl::GetFlag(FLAGS_camera_fps),
                                              .loop = absl::GetFlag(FLAGS_camera_loop)});
    if (!opened.ok()) return Fail(std::string(opened.status().message()));
    cam = *std::move(opened);
    std::printf("camera: %s\n", cam->description().c_str());
    if (auto first = cam->WaitForFrame(0, std::chrono::seconds(10)); !first.ok()) {
      return Fail(std::string(first.status().message()));
    }
    const auto max_age = absl::ToChronoNanoseconds(absl::GetFlag(FLAGS_max_frame_age));
    grabber = [&cam, max_age]() -> absl::StatusOr<camera::RgbFrame> {
      DC_ASSIGN_OR_RETURN(camera::CapturedFrame frame, cam->Latest());
      const auto age = std::chrono::steady_clock::now() - frame.capture_time;
      if (age > max_age) {
        return absl::UnavailableError(
            absl::StrCat(cam->description(), ": the newest frame is ",
                         std::chrono::duration_cast<std::chrono::milliseconds>(age).count(),
                         " ms old; the camera has stalled"));
      }
      return std::move(frame.image);
    };
  }

  std::unique_ptr<client::ControlStream> stream;
  robot::ChunkRequester request;
  if (const std::string transport = absl::GetFlag(FLAGS_transport); transport == "control") {
    stream = (*policy)->OpenControl();
    request = [&stream](const client::Observation& o) { return stream->Send(o); };
  } else if (transport == "act") {
    request = [p = policy->get()](const client::Observation& o) { return p->ActAsync(o); };
  } else {
    return Fail(absl::StrCat("--transport: '", transport, "' is not control or act"));
  }

  robot::RobotLoopOptions options;
  options.rate_hz = absl::GetFlag(FLAGS_rate_hz);
  options.executor.execute_steps = absl::GetFlag(FLAGS_execute_steps);
  options.executor.ask_ahead_steps = absl::GetFlag(FLAGS_ask_ahead);
  absl::StatusOr<client::Continuation> continuation = client::ResolveContinuation(
      absl::GetFlag(FLAGS_continuation), info->supports_prefix_actions(), "--continuation");
  if (!continuation.ok()) return Fail(std::string(continuation.status().message()));
  options.executor.continuation = *continuation;
  options.executor.blend_steps = absl::GetFlag(FLAGS_blend_steps);
  options.executor.soft_overlap_steps = absl::GetFlag(FLAGS_soft_overlap_steps);
  // Slowing down for the latency needs the latency measured: a fixed --ask_ahead plays at 1.
  options.executor.min_rate =
      options.executor.ask_ahead_steps == -1 ? absl::GetFlag(FLAGS_min_rate) : 1.0;
  absl::StatusOr<robot::SafetyOptions> safety = robot::SafetyOptionsFromFlags();
  if (!safety.ok()) return Fail(std::string(safety.status().message()));
  options.safety = *std::move(safety);
  options.dry_run = absl::GetFlag(FLAGS_dry_run);
  options.duration = absl::GetFlag(FLAGS_duration);
  options.hold_after = absl::GetFlag(FLAGS_hold_after);
  options.watchdog = absl::GetFlag(FLAGS_watchdog);
  options.bridge_timeout = absl::GetFlag(FLAGS_bridge_timeout);
  options.state_stall = absl::GetFlag(FLAGS_state_stall);
  options.jpeg_quality = absl::GetFlag(FLAGS_jpeg_quality);
  options.image_short_side = absl::GetFlag(FLAGS_image_short_side);

  signal(SIGINT, OnSignal);
  signal(SIGTERM, OnSignal);
  const int sessions = absl::GetFlag(FLAGS_sessions);
  for (int i = 0; sessions == 0 || i < sessions; ++i) {
    if (g_stop.load()) break;
    std::unique_ptr<robot::SessionLog> log;
    if (!absl::GetFlag(FLAGS_record_dir).empty()) {
      auto made = robot::SessionLog::Create(SessionDir(i), absl::GetFlag(FLAGS_record_frames));
      if (!made.ok()) return Fail(std::string(made.status().message()));
      log = *std::move(made);
    }
    auto loop =
        robot::RobotLoop::Create(bridge->get(), *robot_info, request, grabber, log.get(), options);
    if (!loop.ok()) return Fail(std::string(loop.status().message()));
    if (log != nullptr) {
      log->Write("header", {{"server", absl::GetFlag(FLAGS_server)},
                            {"model", info->name()},
                            {"model_version", info->version()},
                            {"bridge", absl::GetFlag(FLAGS_bridge)},
                            {"robot", robot_info->name()},
                            {"camera", absl::GetFlag(FLAGS_camera)},
                            {"rate_hz", options.rate_hz},
                            {"dry_run", options.dry_run},
                            {"transport", absl::GetFlag(FLAGS_transport)}});
    }
    absl::StatusOr<robot::RobotSessionSummary> summary = (*loop)->RunSession(g_stop);
    if (log != nullptr) {
      nlohmann::json end = {{"ok", summary.ok()}};
      if (summary.ok()) {
        end["reason"] = summary->end_reason;
        end["ticks"] = summary->ticks;
        end["chunks"] = summary->chunks;
        end["hold_ticks"] = summary->hold_ticks;
        end["overrun_ticks"] = summary->overrun_ticks;
        end["call_failures"] = summary->call_failures;
        end["bad_frames"] = summary->bad_frames;
      } else {
        end["status"] = summary.status().ToString();
      }
      log->Write("summary", end);
      if (!log->status().ok()) std::cerr << "diffclone_robot: " << log->status().message() << "\n";
    }
    if (!summary.ok()) return Fail(absl::StrCat("session ", i, ": ", summary.status().message()));
    std::printf("session %d: %s\n  %s%s\n", i, summary->end_reason.c_str(),
                Describe(*summary).c_str(),
                log != nullptr ? absl::StrCat("\n  recorded in ", log->path()).c_str() : "");
    std::fflush(stdout);
  }
  return 0;
}

int Replay() {
  const std::string dataset = absl::GetFlag(FLAGS_dataset);
  if (dataset.empty()) return Fail("replay: --dataset DIR is required");
  auto policy = ConnectPolicy();
  if (!policy.ok()) return Fail(std::string(policy.status().message()));
  absl::StatusOr<robot::ReplayReport> report = robot::ReplayDataset(
      policy->get(), dataset,
      {.every = absl::GetFlag(FLAGS_every), .max_frames = absl::GetFlag(FLAGS_max_frames)},
      &g_stop);
  if (!report.ok()) return Fail(std::string(report.status().message()));
  std::printf("%s", robot::FormatReplayReport(*report).c_str());
  if (const std::string path = absl::GetFlag(FLAGS_json); !path.empty()) {
    if (absl::Status s = robot::WriteReplayJson(*report, path); !s.ok()) {
      return Fail(std::string(s.message()));
    }
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "The thin robot client: camera in, joint targets out, the policy on a server.\n"
      "  diffclone_robot run --server HOST:PORT --bridge HOST:PORT [--camera "
      "bridge|0|URL|FILE|DIR]\n"
      "      [--rate_hz 100] [--dry_run] [--sessions 1] [--record_dir diffclone_sessions]\n"
      "  diffclone_robot replay --server HOST:PORT --dataset DIR [--every 4] [--json OUT]\n"
      "The server connection takes --tls_ca (and --tls_cert, --tls_key for mutual TLS), "
      "--token_file for a server with --auth_tokens, and --load_balancing round_robin.");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  if (args.size() != 2) return Fail("give one command, run or replay (see --help)");
  const std::string command = args[1];
  if (command == "run") return Run();
  if (command == "replay") {
    signal(SIGINT, OnSignal);
    return Replay();
  }
  return Fail(absl::StrCat("unknown command '", command, "': run or replay"));
}
