#include "sim_client/fleet.h"

#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <future>
#include <latch>
#include <mutex>
#include <thread>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/robot/safety_flags.h"
#include "common/status_macros.h"
#include "sim_client/server_driver.h"

namespace diffclone::sim {

namespace {

using Clock = std::chrono::steady_clock;

// After a failed policy call in real time the robot holds and asks again, backing off as
// diffclone_robot does (RobotLoopOptions::retry_min, retry_max).
constexpr absl::Duration kRetryMin = absl::Milliseconds(50);
constexpr absl::Duration kRetryMax = absl::Seconds(1);

double ThreadCpuSeconds() {
  timespec t{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return static_cast<double>(t.tv_sec) + 1e-9 * static_cast<double>(t.tv_nsec);
}

// The call, reaching its taker `extra_ms` after the server's answer arrived (--extra_latency_ms),
// with its latency_ms counting the delay.
std::future<absl::StatusOr<client::ActionChunk>> Delayed(
    std::future<absl::StatusOr<client::ActionChunk>> call, double extra_ms) {
  if (extra_ms <= 0) return call;
  return std::async(
      std::launch::async,
      [call = std::move(call), extra_ms]() mutable -> absl::StatusOr<client::ActionChunk> {
        absl::StatusOr<client::ActionChunk> result = call.get();
        std::this_thread::sleep_for(std::chrono::duration<double, std::milli>(extra_ms));
        if (result.ok()) result->latency_ms += extra_ms;
        return result;
      });
}

double Max(const std::vector<double>& values) {
  return values.empty() ? 0 : *std::max_element(values.begin(), values.end());
}

// The largest ratio over joints of `values` to `limits`.
double WorstRatio(const std::vector<double>& values, const std::vector<double>& limits) {
  double worst = 0;
  for (size_t j = 0; j < values.size() && j < limits.size(); ++j) {
    worst = std::max(worst, values[j] / limits[j]);
  }
  return worst;
}

}  // namespace

uint64_t FleetEpisodeSeed(const FleetOptions& options, int index, int episode) {
  return options.seed + static_cast<uint64_t>(index) * static_cast<uint64_t>(options.episodes) +
         static_cast<uint64_t>(episode);
}

uint64_t FleetPolicySeed(const FleetOptions& options, int index) {
  return options.policy_seed + static_cast<uint64_t>(index) * kRobotSeedStride;
}

absl::StatusOr<FleetOptions> ResolveFleetOptions(const FleetOptions& options,
                                                 const v1::ModelInfo& info) {
  if (options.robots < 1) {
    return absl::InvalidArgumentError(absl::StrCat("robots: ", options.robots, " is below 1"));
  }
  if (options.episodes < 1) {
    return absl::InvalidArgumentError(absl::StrCat("episodes: ", options.episodes, " is below 1"));
  }
  if (!(options.extra_latency_ms >= 0) || !std::isfinite(options.extra_latency_ms)) {
    return absl::InvalidArgumentError(absl::StrCat("extra_latency_ms: ", options.extra_latency_ms,
                                                   " is not a finite number >= 0"));
  }
  if (!(options.env.control_hz > 0) || !std::isfinite(options.env.control_hz)) {
    return absl::InvalidArgumentError(
        absl::StrCat("control_hz: ", options.env.control_hz, " is not positive"));
  }
  DC_RETURN_IF_ERROR(CheckModelFitsPanda(info));
  FleetOptions resolved = options;
  const int horizon = static_cast<int>(info.horizon());
  if (resolved.execute_steps == 0) resolved.execute_steps = static_cast<int>(info.execute_steps());
  if (resolved.execute_steps < 1 || resolved.execute_steps > horizon) {
    return absl::InvalidArgumentError(absl::StrCat("execute_steps: ", resolved.execute_steps,
                                                   " must be in [1, ", horizon,
                                                   "], the model's horizon"));
  }
  // Unset: "auto", inpaint where the model supports it, else none. Inpaint on a model that
  // does not is refused here, before any robot starts.
  DC_ASSIGN_OR_RETURN(
      resolved.continuation,
      client::ResolveContinuation(options.continuation.has_value()
                                      ? client::ContinuationName(*options.continuation)
                                      : "auto",
                                  info.supports_prefix_actions(), "continuation"));
  return resolved;
}

FleetRobot::FleetRobot(const FleetOptions& options, int index, robot::SafetyFilter safety,
                       client::ChunkExecutor executor)
    : options_(options),
      robot_(index),
      safety_(std::move(safety)),
      executor_(std::move(executor)) {}

FleetRobot::~FleetRobot() = default;

absl::StatusOr<std::unique_ptr<FleetRobot>> FleetRobot::Create(const FleetOptions& options,
                                                               int index) {
  if (!options.continuation.has_value()) {
    return absl::InvalidArgumentError("continuation: unset; resolve the options first");
  }
  robot::SafetyOptions safety_options = options.safety;
  safety_options.rate_hz = options.env.control_hz;
  DC_ASSIGN_OR_RETURN(
      robot::SafetyFilter safety,
      robot::SafetyFilter::Create({.lower = {kJointLower.begin(), kJointLower.end()},
                                   .upper = {kJointUpper.begin(), kJointUpper.end()},
                                   .max_velocity = {}},
                                  safety_options));
  const absl::Duration period = absl::Seconds(1) / options.env.control_hz;
  client::ChunkExecutorOptions executor_options{
      .execute_steps = options.execute_steps,
      // Lockstep: ask when the chunk is used up (time stands still during the call); real
      // time: ask ahead by the measured latency, as diffclone_robot does.
      .ask_ahead_steps = options.lockstep ? 0 : -1,
      .continuation = *options.continuation,
      .blend_steps = options.blend_steps,
      .soft_overlap_steps = options.soft_overlap_steps,
      .tick_period = period,
      .min_rate = options.lockstep ? 1.0 : options.min_rate};
  DC_ASSIGN_OR_RETURN(client::ChunkExecutor executor,
                      client::ChunkExecutor::Create(executor_options));
  auto made = std::unique_ptr<FleetRobot>(
      new FleetRobot(options, index, std::move(safety), std::move(executor)));
  DC_ASSIGN_OR_RETURN(made->env_, PourEnv::Create(options.env));
  DC_ASSIGN_OR_RETURN(made->renderer_, OffscreenRenderer::Create(made->env_->model(), options.width,
                                                                 options.height, options.backend));
  client::PolicyClientOptions policy = options.policy;
  policy.seed = FleetPolicySeed(options, index);
  DC_ASSIGN_OR_RETURN(made->client_, client::PolicyClient::Create(policy));
  made->stream_ = made->client_->OpenControl();
  return made;
}

absl::Status FleetRobot::Ask(int64_t tick) {
  DC_ASSIGN_OR_RETURN(Frame frame, renderer_->Render(env_->data(), options_.camera));
  const PourObservation observation = env_->Observe();
  client::Observation request;
  request.joint_positions = observation.joint_positions;
  request.image = client::RgbImageView{frame.width, frame.height, frame.rgb};
  // kInpaint: the rows the arm runs while this call is out, for the server to continue from.
  const client::ChunkExecutor::Prefix prefix = executor_.PrefixFor(tick);
  request.prefix_actions = prefix.actions;
  request.soft_overlap_steps = prefix.soft_rows;
  // Deadlines and priorities (docs/api.md): the robots about to run out are served first,
  // and with --min_steps the server may shorten a call to make it in time.
  request.priority = executor_.PriorityFor(tick);
  if (options_.policy.min_inference_steps > 0) {
    request.latency_budget_ms = executor_.BudgetMsFor(tick);
  }
  // Send copies the observation before it returns.
  executor_.Submit(tick, Delayed(stream_->Send(request), options_.extra_latency_ms));
  return absl::OkStatus();
}

absl::Status FleetRobot::RunEpisode(int episode, const std::atomic<bool>& stop,
                                    RobotReport* report) {
  EpisodeResult result;
  result.seed = FleetEpisodeSeed(options_, robot_, episode);
  env_->Reset(result.seed);
  executor_.Reset();
  robot::MotionState motion = safety_.Start(env_->Observe().joint_positions);
  report->motion.Start(motion.position);
  std::vector<double> commanded = motion.position;   // What the arm follows now.
  std::optional<std::vector<double>> last_proposed;  // The executor's target last tick.
  int64_t last_chunk = -1;                           // Its chunk (-1: none, a hold).

  auto step = [&](const std::vector<double>& target) -> absl::Status {
    DC_ASSIGN_OR_RETURN(const PourStep s, env_->Step(target));
    result.final_reward = s.reward;
    if (options_.keep_targets) report->targets.push_back(target);
    return absl::OkStatus();
  };

  const auto period = std::chrono::duration_cast<Clock::duration>(
      std::chrono::duration<double>(1 / options_.env.control_hz));
  const Clock::time_point start = Clock::now();
  Clock::time_point retry_after = start;
  absl::Duration backoff = kRetryMin;
  while (!env_->done()) {
    if (stop.load()) return absl::CancelledError("stopped");
    if (!options_.lockstep) {
      // Tick k is due k periods after the start. When the harness is a period or more late,
      // the arm lives through the ticks it missed with the last commanded target.
      const Clock::time_point due = start + env_->steps() * period;
      const Clock::time_point now = Clock::now();
      if (now < due) {
        std::this_thread::sleep_until(due);
      } else if (now - due >= period) {
        const int64_t now_tick = (now - start) / period;
        while (env_->steps() < now_tick && !env_->done()) {
          DC_RETURN_IF_ERROR(step(commanded));
          ++report->missed_ticks;
        }
        if (env_->done()) break;
      }
    }
    const int64_t tick = env_->steps();
    ++report->ticks;
    const Clock::time_point tick_start = Clock::now();

    if (executor_.WantsObservation(tick) && (options_.lockstep || tick_start >= retry_after)) {
      DC_RETURN_IF_ERROR(Ask(tick));
    }
    // Lockstep: simulated time waits for the call (a failed call is an error of Tick); real
    // time: what is there now.
    DC_ASSIGN_OR_RETURN(
        const client::TickTarget next,
        executor_.Tick(tick, options_.lockstep ? absl::InfiniteDuration() : absl::ZeroDuration()));
    if (next.call_latency_ms.has_value()) {
      if (next.call_status.ok()) {
        ++report->chunks;
        result.latencies_ms.push_back(*next.call_latency_ms);
        backoff = kRetryMin;
      } else {
        ++report->call_failures;
        retry_after = Clock::now() + absl::ToChronoNanoseconds(backoff);
        backoff = std::min(backoff * 2, kRetryMax);
      }
    }
    switch (next.source) {
      case client::TargetSource::kChunk:
      case client::TargetSource::kBlend:
        ++report->on_time_ticks;
        break;
      case client::TargetSource::kOverrun:
        ++report->overrun_ticks;
        break;
      case client::TargetSource::kNone:
        ++report->held_ticks;
        break;
    }

    // The step the executor's own target takes (before the filter), at a switch from one
    // chunk to the next or within a chunk. The first target of an episode, and the first after
    // a hold, follow no chunk: the step from where the arm stands is the filter's to shape
    // (it shows in the commanded motion), not a switch.
    if (next.target.has_value() && last_proposed.has_value()) {
      const double change = LargestJointChange(*next.target, *last_proposed);
      (next.chunk != last_chunk ? report->switch_steps : report->within_steps).push_back(change);
    }
    const robot::FilteredTarget safe =
        next.target.has_value() ? safety_.Apply(*next.target, &motion) : safety_.Hold(&motion);
    report->filter_changed_ticks += safe.rate_limited || safe.clamped;
    report->filter_rejected_ticks += safe.rejected;
    commanded = safe.target;
    report->motion.Add(commanded);
    report->rate_sum += executor_.rate();
    DC_RETURN_IF_ERROR(step(commanded));
    last_proposed = next.target;
    last_chunk = next.chunk;
  }
  result.length = env_->steps();
  executor_.Reset();  // Waits for the call in flight and drops it.
  report->episodes.push_back(std::move(result));
  return absl::OkStatus();
}

absl::StatusOr<RobotReport> FleetRobot::Run(const std::atomic<bool>& stop) {
  RobotReport report;
  report.robot = robot_;
  report.policy_seed = FleetPolicySeed(options_, robot_);
  const double cpu0 = ThreadCpuSeconds();
  for (int e = 0; e < options_.episodes; ++e) {
    if (absl::Status s = RunEpisode(e, stop, &report); !s.ok()) {
      return absl::Status(
          s.code(), absl::StrCat("episode ", e, " (seed ", FleetEpisodeSeed(options_, robot_, e),
                                 "): ", s.message()));
    }
  }
  report.cpu_seconds = ThreadCpuSeconds() - cpu0;
  return report;
}

FleetFigures ComputeFigures(std::span<const RobotReport> robots) {
  FleetFigures f;
  std::vector<EpisodeResult> episodes;
  std::vector<double> switches, within, latencies;
  MotionStats motion;
  double cpu = 0;
  for (const RobotReport& r : robots) {
    for (const EpisodeResult& e : r.episodes) {
      episodes.push_back(e);
      f.rewards.push_back(e.final_reward);
      f.seeds.push_back(e.seed);
      latencies.insert(latencies.end(), e.latencies_ms.begin(), e.latencies_ms.end());
    }
    f.ticks += r.ticks;
    f.on_time_ticks += r.on_time_ticks;
    f.overrun_ticks += r.overrun_ticks;
    f.held_ticks += r.held_ticks;
    f.missed_ticks += r.missed_ticks;
    f.filter_changed_ticks += r.filter_changed_ticks;
    f.filter_rejected_ticks += r.filter_rejected_ticks;
    f.chunks += r.chunks;
    f.call_failures += r.call_failures;
    switches.insert(switches.end(), r.switch_steps.begin(), r.switch_steps.end());
    within.insert(within.end(), r.within_steps.begin(), r.within_steps.end());
    motion.Merge(r.motion);
    cpu += r.cpu_seconds;
  }
  f.eval = Summarize(episodes);
  f.filter_changed_fraction =
      f.ticks > 0 ? static_cast<double>(f.filter_changed_ticks) / static_cast<double>(f.ticks) : 0;
  f.motion = motion.Summarize();
  f.switches = static_cast<int64_t>(switches.size());
  f.switch_step_p99 = Percentile(switches, 99);
  f.switch_step_max = Max(switches);
  f.within_step_p99 = Percentile(within, 99);
  f.within_step_max = Max(within);
  f.act_latency_p50_ms = Percentile(latencies, 50);
  f.act_latency_p99_ms = Percentile(latencies, 99);
  const int64_t simulated = f.ticks + f.missed_ticks;
  f.cpu_ms_per_tick = simulated > 0 ? 1000 * cpu / static_cast<double>(simulated) : 0;
  double rate_sum = 0;
  for (const RobotReport& r : robots) rate_sum += r.rate_sum;
  f.mean_rate = f.ticks > 0 ? rate_sum / static_cast<double>(f.ticks) : 1;
  return f;
}

absl::StatusOr<FleetReport> RunFleet(const FleetOptions& options) {
  DC_ASSIGN_OR_RETURN(std::unique_ptr<client::PolicyClient> probe,
                      client::PolicyClient::Create(options.policy));
  DC_RETURN_IF_ERROR(probe->WaitForServing(options.wait_for_server));
  DC_ASSIGN_OR_RETURN(const v1::ModelInfo info, probe->GetModelInfo());
  DC_ASSIGN_OR_RETURN(const FleetOptions resolved, ResolveFleetOptions(options, info));
  const int n = resolved.robots;
  std::vector<absl::StatusOr<RobotReport>> results(n, absl::UnknownError("not run"));
  std::atomic<bool> stop{false};
  std::latch made(n);    // Every robot made (or failed) before any starts.
  std::mutex create_mu;  // MuJoCo's XML loader and GL set-up, one robot at a time.
  const Clock::time_point t0 = Clock::now();
  std::vector<std::thread> threads;
  for (int r = 0; r < n; ++r) {
    threads.emplace_back([&, r] {
      absl::StatusOr<std::unique_ptr<FleetRobot>> machine;
      {
        std::lock_guard<std::mutex> lock(create_mu);
        machine = FleetRobot::Create(resolved, r);
      }
      if (!machine.ok()) {
        results[r] = machine.status();
        stop = true;
        made.count_down();
        return;
      }
      made.arrive_and_wait();
      results[r] = (*machine)->Run(stop);
      if (!results[r].ok()) stop = true;
      machine->reset();  // Here: the renderer's GL context belongs to this thread.
    });
  }
  for (std::thread& t : threads) t.join();
  const double wall_seconds = std::chrono::duration<double>(Clock::now() - t0).count();

  // The first real error; a robot stopped because another failed says only CANCELLED.
  const absl::StatusOr<RobotReport>* failed = nullptr;
  for (const absl::StatusOr<RobotReport>& result : results) {
    if (!result.ok() &&
        (failed == nullptr || (*failed).status().code() == absl::StatusCode::kCancelled)) {
      failed = &result;
    }
  }
  if (failed != nullptr) {
    const int r = static_cast<int>(failed - results.data());
    return absl::Status(failed->status().code(),
                        absl::StrCat("robot ", r, ": ", failed->status().message()));
  }
  FleetReport report;
  report.options = resolved;
  report.model = info.name();
  report.wall_seconds = wall_seconds;
  for (absl::StatusOr<RobotReport>& result : results) report.robots.push_back(*std::move(result));
  for (const RobotReport& r : report.robots) {
    report.per_robot.push_back(ComputeFigures(std::span<const RobotReport>(&r, 1)));
  }
  report.fleet = ComputeFigures(report.robots);
  return report;
}

std::string FormatFleetReport(const FleetReport& report) {
  const FleetOptions& o = report.options;
  const MotionLimits limits = FrankaLimits();
  std::string out = absl::StrFormat(
      "%d robots x %d episodes, %s, model %s, continuation %s, motion limits %s, extra latency "
      "%.0f ms, execute_steps %d\n\n",
      o.robots, o.episodes, o.lockstep ? "lockstep" : "real time (100 Hz wall clock)", report.model,
      client::ContinuationName(o.continuation.value_or(client::Continuation::kNone)),
      robot::MotionLimitsName(o.safety.limit_acceleration), o.extra_latency_ms, o.execute_steps);
  absl::StrAppend(
      &out,
      "| robot | episodes | mean reward | success | all poured | ticks | on time | overrun | held "
      "| missed | filter changed | v max/limit | a max/limit | jerk max/limit | ticks over limits "
      "| switch step p99 (rad) | within step p99 (rad) | Act p50 ms | Act p99 ms | CPU ms/tick |\n"
      "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
  auto row = [&](const std::string& label, const FleetFigures& f) {
    const double ticks = std::max<double>(1, static_cast<double>(f.ticks));
    absl::StrAppendFormat(
        &out,
        "| %s | %d | %.2f | %.0f%% | %.0f%% | %d | %.1f%% | %.1f%% | %.1f%% | %d | %.1f%% | %.2f | "
        "%.2f | %.2f | %d | %.4f | %.4f | %.1f | %.1f | %.2f |\n",
        label, f.eval.rollouts, f.eval.mean_reward, 100 * f.eval.success_rate,
        100 * f.eval.full_rate, f.ticks, 100 * f.on_time_ticks / ticks,
        100 * f.overrun_ticks / ticks, 100 * f.held_ticks / ticks, f.missed_ticks,
        100 * f.filter_changed_fraction, WorstRatio(f.motion.velocity_max, limits.velocity),
        WorstRatio(f.motion.acceleration_max, limits.acceleration),
        WorstRatio(f.motion.jerk_max, limits.jerk), f.motion.exceeded_ticks, f.switch_step_p99,
        f.within_step_p99, f.act_latency_p50_ms, f.act_latency_p99_ms, f.cpu_ms_per_tick);
  };
  for (size_t r = 0; r < report.per_robot.size(); ++r) {
    row(absl::StrCat(r), report.per_robot[r]);
  }
  row("fleet", report.fleet);
  absl::StrAppend(&out,
                  "\nCommanded motion after the filter, the fleet's (|finite differences| at "
                  "100 Hz) against the Franka Panda's limits:\n\n"
                  "| joint | v p99 | v max | v limit | a p99 | a max | a limit | jerk p99 | "
                  "jerk max | jerk limit |\n|---|---|---|---|---|---|---|---|---|---|\n");
  const MotionSummary& m = report.fleet.motion;
  for (size_t j = 0; j < m.velocity_max.size(); ++j) {
    absl::StrAppendFormat(&out,
                          "| %d | %.3f | %.3f | %.3f | %.2f | %.2f | %.1f | %.0f | %.0f | %.0f |\n",
                          j + 1, m.velocity_p99[j], m.velocity_max[j], limits.velocity[j],
                          m.acceleration_p99[j], m.acceleration_max[j], limits.acceleration[j],
                          m.jerk_p99[j], m.jerk_max[j], limits.jerk[j]);
  }
  const FleetFigures& f = report.fleet;
  const int64_t simulated = f.ticks + f.missed_ticks;
  if (o.lockstep) {
    absl::StrAppend(&out, "\nLockstep: simulated time stood still during calls.\n");
  } else if (f.missed_ticks == 0) {
    absl::StrAppendFormat(&out, "\nThe harness kept %.0f Hz on every robot (no missed ticks).\n",
                          o.env.control_hz);
  } else {
    absl::StrAppendFormat(
        &out,
        "\nThe harness could NOT keep %.0f Hz: %d of %d simulated ticks (%.1f%%) started a "
        "period or more late; the arms lived through them with their last targets.\n",
        o.env.control_hz, f.missed_ticks, simulated,
        100.0 * static_cast<double>(f.missed_ticks) /
            static_cast<double>(std::max<int64_t>(1, simulated)));
  }
  if (f.call_failures > 0) {
    absl::StrAppendFormat(&out, "%d policy calls failed.\n", f.call_failures);
  }
  absl::StrAppendFormat(&out, "Wall time %.1f s.\n", report.wall_seconds);
  return out;
}

namespace {

nlohmann::json FiguresJson(const FleetFigures& f) {
  nlohmann::json json = {
      {"mean_reward", f.eval.mean_reward},
      {"success_rate", f.eval.success_rate},
      {"full_rate", f.eval.full_rate},
      {"rewards", f.rewards},
      {"seeds", f.seeds},
      {"mean_length", f.eval.mean_length},
      {"ticks", f.ticks},
      {"on_time_ticks", f.on_time_ticks},
      {"overrun_ticks", f.overrun_ticks},
      {"held_ticks", f.held_ticks},
      {"harness_missed_ticks", f.missed_ticks},
      {"filter_changed_ticks", f.filter_changed_ticks},
      {"filter_rejected_ticks", f.filter_rejected_ticks},
      {"filter_changed_fraction", f.filter_changed_fraction},
      {"switches", f.switches},
      {"switch_step_p99", f.switch_step_p99},
      {"switch_step_max", f.switch_step_max},
      {"within_step_p99", f.within_step_p99},
      {"within_step_max", f.within_step_max},
      {"chunks", f.chunks},
      {"call_failures", f.call_failures},
      {"act_latency_ms", {{"p50", f.act_latency_p50_ms}, {"p99", f.act_latency_p99_ms}}},
      {"cpu_ms_per_tick", f.cpu_ms_per_tick},
      {"mean_rate", f.mean_rate},
  };
  json.update(ToJson(f.motion));
  return json;
}

}  // namespace

nlohmann::json FleetReportJson(const FleetReport& report) {
  const FleetOptions& o = report.options;
  nlohmann::json json = FiguresJson(report.fleet);
  json["robots"] = o.robots;
  json["episodes"] = o.episodes;
  json["seed"] = o.seed;
  json["policy_seed"] = o.policy_seed;
  json["server"] = o.policy.target;
  json["model"] = report.model;
  json["scheduler"] = o.policy.scheduler;
  json["num_inference_steps"] = o.policy.num_inference_steps;
  json["execute_steps"] = o.execute_steps;
  json["horizon"] = o.env.horizon;
  json["continuation"] =
      client::ContinuationName(o.continuation.value_or(client::Continuation::kNone));
  json["blend_steps"] = o.blend_steps;
  json["soft_overlap_steps"] = o.soft_overlap_steps;
  json["min_rate"] = o.min_rate;
  json["lockstep"] = o.lockstep;
  json["motion_limits"] = robot::MotionLimitsName(o.safety.limit_acceleration);
  json["max_joint_speed"] = o.safety.max_joint_speed;
  json["extra_latency_ms"] = o.extra_latency_ms;
  json["limits"] = {{"velocity", FrankaLimits().velocity},
                    {"acceleration", FrankaLimits().acceleration},
                    {"jerk", FrankaLimits().jerk}};
  json["kept_rate"] = o.lockstep || report.fleet.missed_ticks == 0;
  json["wall_seconds"] = report.wall_seconds;
  nlohmann::json per_robot = nlohmann::json::array();
  for (size_t r = 0; r < report.per_robot.size(); ++r) {
    nlohmann::json entry = FiguresJson(report.per_robot[r]);
    entry["robot"] = r;
    entry["policy_seed"] = report.robots[r].policy_seed;
    std::vector<int> lengths;
    for (const EpisodeResult& e : report.robots[r].episodes) lengths.push_back(e.length);
    entry["lengths"] = lengths;
    per_robot.push_back(std::move(entry));
  }
  json["per_robot"] = std::move(per_robot);
  std::vector<int> lengths;
  for (const RobotReport& r : report.robots) {
    for (const EpisodeResult& e : r.episodes) lengths.push_back(e.length);
  }
  json["lengths"] = lengths;
  return json;
}

}  // namespace diffclone::sim
