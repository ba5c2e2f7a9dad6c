// The fleet harness (sim_client/fleet.h, `diffclone_sim fleet`) against a real policy server on
// loopback with the tiny test model, on real MuJoCo, rendering with OSMesa (see sim_eval_test's
// note on EGL under LeakSanitizer). The episodes are short (kHorizon ticks, 1.5 s of real time).

#include <cmath>
#include <filesystem>

#include <cstdio>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "server/policy_server.h"
#include "sim_client/fleet.h"
#include "sim_client/motion_stats.h"
#include "tests/harness.h"

namespace diffclone::sim {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;

constexpr int kHorizon = 150;

class FleetTest : public ::testing::Test {
 protected:
  // `batch_alone`: the server runs every request in a batch of its own, so a seeded request
  // gives the same chunk bit for bit however the robots' calls interleave (docs/api.md, "seed").
  void StartServer(bool batch_alone) {
    server::ServerOptions options = diffclone::testing::TestServerOptions();
    if (batch_alone) options.batcher.max_batch_size = 1;
    server_ = diffclone::testing::StartTestServer(options);
    ASSERT_NE(server_, nullptr);
  }

  FleetOptions Options() const {
    FleetOptions options;
    options.policy.target = diffclone::testing::LoopbackTarget(server_->port());
    options.policy_seed = 3;
    options.wait_for_server = absl::Seconds(60);
    options.robots = 2;
    options.episodes = 1;
    options.seed = 11;
    options.env.horizon = kHorizon;
    options.backend = RenderBackend::kOsmesa;
    options.continuation = client::Continuation::kNone;
    // DDIM-2: the tiny model answers in a few ticks even on a loaded machine.
    options.policy.scheduler = "ddim";
    options.policy.num_inference_steps = 2;
    return options;
  }

  std::unique_ptr<server::PolicyServer> server_;
};

TEST(MotionStats, DifferentiatesTheTargetsAgainstTheLimits) {
  MotionStats stats({.velocity = {2}, .acceleration = {150}, .jerk = {20000}}, 100);
  stats.Start(std::vector<double>{0.0});
  // 1 rad/s from rest: velocity 1, acceleration 100 on the first tick (jerk 10000), then 0
  // (jerk -10000), then constant.
  for (int t = 1; t <= 10; ++t) stats.Add(std::vector<double>{0.01 * t});
  MotionSummary s = stats.Summarize();
  EXPECT_EQ(s.ticks, 10);
  EXPECT_NEAR(s.velocity_max[0], 1, 1e-9);
  EXPECT_NEAR(s.acceleration_max[0], 100, 1e-6);
  EXPECT_NEAR(s.jerk_max[0], 10000, 1e-3);
  EXPECT_EQ(s.exceeded_ticks, 0);
  // A jump of 0.1 rad: 10 rad/s, beyond the velocity limit, and its acceleration and jerk too.
  stats.Add(std::vector<double>{0.2});
  s = stats.Summarize();
  EXPECT_EQ(s.velocity_exceeded_ticks, 1);
  EXPECT_EQ(s.acceleration_exceeded_ticks, 1);
  EXPECT_EQ(s.jerk_exceeded_ticks, 1);
  EXPECT_EQ(s.exceeded_ticks, 1);
  MotionStats other({.velocity = {2}, .acceleration = {150}, .jerk = {20000}}, 100);
  other.Merge(stats);
  EXPECT_EQ(other.Summarize().ticks, 11);
  EXPECT_EQ(other.Summarize().exceeded_ticks, 1);
}

// Lockstep: simulated time stands still during the calls, so two runs with the same seeds give
// the same targets, rewards and figures, and no tick is late.
TEST_F(FleetTest, LockstepIsReproducible) {
  StartServer(/*batch_alone=*/true);
  FleetOptions options = Options();
  options.lockstep = true;
  options.keep_targets = true;
  absl::StatusOr<FleetReport> first = RunFleet(options);
  ASSERT_TRUE(first.ok()) << first.status();
  absl::StatusOr<FleetReport> second = RunFleet(options);
  ASSERT_TRUE(second.ok()) << second.status();
  ASSERT_EQ(first->robots.size(), 2u);
  ASSERT_EQ(second->robots.size(), 2u);
  for (int r = 0; r < 2; ++r) {
    const RobotReport& a = first->robots[r];
    const RobotReport& b = second->robots[r];
    ASSERT_EQ(a.episodes.size(), 1u);
    EXPECT_EQ(a.episodes[0].seed, 11u + r);
    EXPECT_EQ(a.episodes[0].length, kHorizon);
    EXPECT_EQ(a.episodes[0].final_reward, b.episodes[0].final_reward);
    ASSERT_EQ(a.targets.size(), size_t(kHorizon)) << "robot " << r;
    EXPECT_EQ(a.targets, b.targets) << "robot " << r;
    EXPECT_EQ(a.ticks, kHorizon);
    EXPECT_EQ(a.on_time_ticks, kHorizon);
    EXPECT_EQ(a.overrun_ticks + a.held_ticks + a.missed_ticks, 0);
    EXPECT_EQ(a.switch_steps, b.switch_steps);
    EXPECT_EQ(a.within_steps, b.within_steps);
    EXPECT_EQ(a.filter_changed_ticks, b.filter_changed_ticks);
    EXPECT_GT(a.chunks, 0);
  }
  // The robots' tanks and noise differ, so their motions do.
  EXPECT_NE(first->robots[0].targets, first->robots[1].targets);
  const FleetFigures& f = first->fleet;
  const FleetFigures& g = second->fleet;
  EXPECT_EQ(f.eval.mean_reward, g.eval.mean_reward);
  EXPECT_EQ(f.switch_step_p99, g.switch_step_p99);
  EXPECT_EQ(f.within_step_p99, g.within_step_p99);
  EXPECT_EQ(f.motion.acceleration_max, g.motion.acceleration_max);
  EXPECT_EQ(f.motion.jerk_p99, g.motion.jerk_p99);
  EXPECT_EQ(f.motion.exceeded_ticks, g.motion.exceeded_ticks);
  EXPECT_EQ(f.filter_changed_fraction, g.filter_changed_fraction);
  EXPECT_GT(f.switches, 0);
  EXPECT_EQ(f.motion.acceleration_max.size(), size_t(kArmJoints));
}

// Real time: nobody waits for the server, and the report says how late chunks were.
//   - 300 ms late (more than a chunk's 16 rows last at 10 ms): every chunk's horizon has gone
//     by when it arrives, so the executor drops it and the arm holds throughout.
//   - A little late with execute_steps 2: the next chunk arrives after the current one's two
//     planned rows, so the arm runs on past them (overrun).
//   - Without the delay the tiny model's chunks are mostly on time.
TEST_F(FleetTest, RealTimeCountsLateTicks) {
  StartServer(/*batch_alone=*/false);
  FleetOptions options = Options();
  options.extra_latency_ms = 300;
  absl::StatusOr<FleetReport> stale = RunFleet(options);
  ASSERT_TRUE(stale.ok()) << stale.status();
  options.extra_latency_ms = 20;
  options.execute_steps = 2;
  absl::StatusOr<FleetReport> overrun = RunFleet(options);
  ASSERT_TRUE(overrun.ok()) << overrun.status();
  options.extra_latency_ms = 0;
  options.execute_steps = 0;
  absl::StatusOr<FleetReport> prompt = RunFleet(options);
  ASSERT_TRUE(prompt.ok()) << prompt.status();

  for (const FleetReport* report : {&*stale, &*overrun, &*prompt}) {
    for (const RobotReport& r : report->robots) {
      ASSERT_EQ(r.episodes.size(), 1u);
      EXPECT_EQ(r.episodes[0].length, kHorizon);
      // Every simulated tick is the harness's or a missed one, and has one source.
      EXPECT_EQ(r.ticks + r.missed_ticks, kHorizon);
      EXPECT_EQ(r.on_time_ticks + r.overrun_ticks + r.held_ticks, r.ticks);
    }
  }
  const FleetFigures& s = stale->fleet;
  EXPECT_EQ(s.held_ticks, s.ticks);
  EXPECT_GT(s.chunks, 0);
  EXPECT_GE(s.act_latency_p50_ms, 300);  // The executor saw the delay.
  // What the other two runs must show depends on the latency this machine gave them: a
  // starved machine (other tests, a compile) makes even the tiny model late, and the report
  // must then say so rather than the test expect the unloaded figures.
  const FleetFigures& o = overrun->fleet;
  std::printf("+20 ms, execute 2: Act p99 %.0f ms, %lld overrun, %lld held of %lld\n",
              o.act_latency_p99_ms, static_cast<long long>(o.overrun_ticks),
              static_cast<long long>(o.held_ticks), static_cast<long long>(o.ticks));
  if (o.act_latency_p99_ms < 150) {
    EXPECT_GT(o.overrun_ticks, 0);  // Late, not stale.
  }
  const FleetFigures& p = prompt->fleet;
  std::printf("no delay: Act p99 %.0f ms, %lld overrun, %lld held of %lld\n", p.act_latency_p99_ms,
              static_cast<long long>(p.overrun_ticks), static_cast<long long>(p.held_ticks),
              static_cast<long long>(p.ticks));
  if (p.act_latency_p99_ms < 60) {  // Hidden by asking ahead (at most 7 ticks).
    EXPECT_LT(p.overrun_ticks + p.held_ticks, p.ticks / 2);
    EXPECT_GT(p.on_time_ticks, 0);
  }
  EXPECT_GT(p.cpu_ms_per_tick, 0);
  EXPECT_THAT(FormatFleetReport(*prompt), HasSubstr("| fleet |"));
}

// The same 300 ms with min_rate: the robots play their chunks slower, so that each arrives
// before the last one's rows run out, and they move instead of holding throughout.
TEST_F(FleetTest, SlowerPlayHidesALatencyLongerThanTheHorizon) {
  StartServer(/*batch_alone=*/false);
  FleetOptions options = Options();
  options.extra_latency_ms = 300;
  options.min_rate = 0.25;
  options.env.horizon = 400;  // Past the start, where nothing can be hidden yet.
  absl::StatusOr<FleetReport> slowed = RunFleet(options);
  ASSERT_TRUE(slowed.ok()) << slowed.status();
  const FleetFigures& f = slowed->fleet;
  EXPECT_LT(f.mean_rate, 0.6);
  EXPECT_GE(f.mean_rate, 0.25);
  // The first chunk comes 300 ms in, and at 1 row a tick until the rate falls some chunks are
  // still stale (about 60 ticks); after that the arm follows the chunks. At a quarter of the
  // rate a chunk still has rows when it comes up to 640 ms late: on a machine so loaded that
  // even that is not enough, the report says so and nothing more can be expected.
  std::printf("slowed to %.2f rows a tick: Act p99 %.0f ms, %lld of %lld ticks held\n", f.mean_rate,
              f.act_latency_p99_ms, static_cast<long long>(f.held_ticks),
              static_cast<long long>(f.ticks));
  if (f.act_latency_p99_ms < 550) {
    EXPECT_LT(f.held_ticks, f.ticks * 4 / 5);  // Without min_rate: every tick (above).
    EXPECT_GT(f.on_time_ticks + f.overrun_ticks, 0);
  }
}

// The program: diffclone_sim fleet writes the table and the JSON, with a figure set per robot
// and robot r's episode e on seed S + r * K + e.
TEST_F(FleetTest, TheProgramWritesTheJson) {
  StartServer(/*batch_alone=*/false);
  const diffclone::testing::TempDir dir;
  const fs::path json_path = dir / "fleet.json";
  const diffclone::testing::ProgramResult run = diffclone::testing::RunProgram(absl::StrCat(
      diffclone::testing::BinaryPath("sim_client/diffclone_sim"), " fleet --server ",
      diffclone::testing::LoopbackTarget(server_->port()),
      " --robots 2 --episodes 2 --seed 7 --policy_seed 5 --horizon 60 --backend osmesa "
      "--scheduler ddim --steps 2 "
      "--lockstep --continuation none --motion_limits franka --json ",
      json_path.string(), " 2>&1"));
  ASSERT_EQ(run.exit_code, 0) << run.output;
  EXPECT_THAT(run.output, HasSubstr("| fleet |"));
  EXPECT_THAT(run.output, HasSubstr("robot 1 seed 10"));
  const nlohmann::json json = nlohmann::json::parse(diffclone::testing::ReadFile(json_path));
  fs::remove(json_path);
  for (const char* key :
       {"robots", "episodes", "mean_reward", "success_rate", "full_rate", "harness_missed_ticks",
        "filter_changed_fraction", "switch_step_p99", "within_step_p99", "max_acceleration",
        "act_latency_ms", "continuation", "lockstep", "per_robot", "rewards", "seeds"}) {
    EXPECT_TRUE(json.contains(key)) << key;
  }
  EXPECT_EQ(json["robots"], 2);
  EXPECT_EQ(json["episodes"], 2);
  EXPECT_EQ(json["continuation"], "none");
  EXPECT_EQ(json["lockstep"], true);
  EXPECT_EQ(json["motion_limits"], "franka");
  EXPECT_EQ(json["seeds"], nlohmann::json({7, 8, 9, 10}));
  EXPECT_EQ(json["rewards"].size(), 4u);
  EXPECT_EQ(json["max_acceleration"].size(), size_t(kArmJoints));
  EXPECT_TRUE(json["act_latency_ms"].contains("p50"));
  EXPECT_TRUE(json["act_latency_ms"].contains("p99"));
  ASSERT_EQ(json["per_robot"].size(), 2u);
  for (int r = 0; r < 2; ++r) {
    const nlohmann::json& robot = json["per_robot"][r];
    EXPECT_EQ(robot["robot"], r);
    EXPECT_EQ(robot["seeds"], nlohmann::json({7 + 2 * r, 8 + 2 * r}));
    EXPECT_EQ(robot["policy_seed"], 5 + r * kRobotSeedStride);
    EXPECT_EQ(robot["lengths"], nlohmann::json({60, 60}));
    for (const char* key : {"mean_reward", "success_rate", "full_rate", "harness_missed_ticks",
                            "filter_changed_fraction", "switch_step_p99", "within_step_p99",
                            "max_acceleration", "act_latency_ms"}) {
      EXPECT_TRUE(robot.contains(key)) << "per_robot " << r << ": " << key;
    }
    // The Franka profile keeps the commanded motion within the Panda's limits.
    EXPECT_EQ(robot["limit_exceeded_ticks"], 0) << "per_robot " << r;
  }
}

TEST_F(FleetTest, BadOptionsAreRefused) {
  StartServer(/*batch_alone=*/false);
  FleetOptions options = Options();
  options.robots = 0;
  EXPECT_EQ(RunFleet(options).status().code(), absl::StatusCode::kInvalidArgument);
  options = Options();
  options.execute_steps = 17;  // The tiny model's horizon is 16.
  absl::Status status = RunFleet(options).status();
  EXPECT_EQ(status.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(status.message(), HasSubstr("execute_steps"));
  options = Options();
  options.extra_latency_ms = -1;
  EXPECT_EQ(RunFleet(options).status().code(), absl::StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace diffclone::sim
