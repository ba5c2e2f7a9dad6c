// The expert, the recorder, the evaluation report and the closed loop through a real policy
// server on loopback (the exported tiny parity model), all on real MuJoCo and real files.

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "absl/strings/str_cat.h"
#include "client/policy_client.h"
#include "server/policy_server.h"
#include "sim_client/arm_ik.h"
#include "sim_client/demo_recorder.h"
#include "sim_client/episode.h"
#include "sim_client/eval_report.h"
#include "sim_client/pour_expert.h"
#include "sim_client/renderer.h"
#include "sim_client/server_driver.h"
#include "tests/harness.h"

namespace diffclone::sim {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;

// The closed-loop regression of models/pour.bin (PourModel below): the first four evaluation
// seeds, DDIM-10 with inpainting. Measured: all four pour everything (100 each); chunk row
// steps p99 0.082, max 0.245 rad (50 rollouts, docs/results.md: 100% / 100% all poured, p99
// 0.072-0.074, max 0.34). The row-step bounds hold today's smoothness against regressions;
// they are not yet the Franka-smooth 0.03 / 0.1 the policy-quality issue asks for.
constexpr uint64_t kRegressionSeeds[] = {0, 1, 2, 3};
constexpr int kRegressionMinSuccesses = 3;
constexpr int kRegressionMinAllPoured = 3;
constexpr double kRegressionMinMeanReward = 80;
constexpr double kRegressionMaxRowStepP99 = 0.12;  // rad
constexpr double kRegressionMaxRowStep = 0.5;

std::unique_ptr<PourEnv> MakeEnv(int horizon = 2000) {
  absl::StatusOr<std::unique_ptr<PourEnv>> env = PourEnv::Create({.horizon = horizon});
  EXPECT_TRUE(env.ok()) << env.status();
  return env.ok() ? *std::move(env) : nullptr;
}

std::unique_ptr<ExpertDriver> MakeExpert(const PourEnv& env) {
  absl::StatusOr<std::unique_ptr<PourExpert>> expert = PourExpert::Create(env);
  EXPECT_TRUE(expert.ok()) << expert.status();
  return expert.ok() ? std::make_unique<ExpertDriver>(*std::move(expert)) : nullptr;
}

// The environment that renders, and its renderer: one of each per process (MuJoCo's GL loader
// binds one backend; the renderer keeps its model), made on first use on the test thread and
// kept to the end. OSMesa rather than EGL (pour_env_test covers both): EGL's device probing
// unloads a Mesa library whose small leak LeakSanitizer then cannot name, so tests/lsan.supp
// cannot suppress it, while OSMesa's leaks are named. The task's horizon; the plumbing tests
// stop their episodes after kShortEpisode steps.
constexpr int kShortEpisode = 120;
struct Rendered {
  std::unique_ptr<PourEnv> env;
  std::unique_ptr<OffscreenRenderer> renderer;
};
Rendered& RenderedState() {
  static Rendered rendered;
  return rendered;
}
struct RenderedView {
  PourEnv* env = nullptr;
  OffscreenRenderer* renderer = nullptr;
};
RenderedView RenderedEnv() {
  Rendered& r = RenderedState();
  if (r.env == nullptr) {
    r.env = MakeEnv();
    if (r.env == nullptr) return {};
    absl::StatusOr<std::unique_ptr<OffscreenRenderer>> made =
        OffscreenRenderer::Create(r.env->model(), 320, 240, RenderBackend::kOsmesa);
    EXPECT_TRUE(made.ok()) << made.status();
    if (made.ok()) r.renderer = *std::move(made);
  }
  return {r.env.get(), r.renderer.get()};
}

TEST(ArmIk, ReachesWhatForwardKinematicsGives) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  auto ik = ArmIk::Create(env->model());
  ASSERT_TRUE(ik.ok()) << ik.status();
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> noise(-0.3, 0.3);
  for (int trial = 0; trial < 10; ++trial) {
    ArmPose goal_joints = kPrePourPose;
    for (double& q : goal_joints) q += noise(rng);
    const MugGoal goal = (*ik)->MugAt(goal_joints);
    const IkResult r = (*ik)->Solve(goal, kPrePourPose);
    EXPECT_LT(r.position_error, 1e-3) << "trial " << trial;
    EXPECT_LT(r.axis_error, 1e-2) << "trial " << trial;
    const MugGoal reached = (*ik)->MugAt(r.joints);
    for (int k = 0; k < 3; ++k) EXPECT_NEAR(reached.centre[k], goal.centre[k], 1e-3);
    for (int j = 0; j < kArmJoints; ++j) {
      EXPECT_GE(r.joints[j], kJointLower[j]);
      EXPECT_LE(r.joints[j], kJointUpper[j]);
    }
  }
}

TEST(ArmIk, AnUnreachableGoalReportsItsMiss) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  auto ik = ArmIk::Create(env->model());
  ASSERT_TRUE(ik.ok());
  const IkResult r = (*ik)->Solve({{2.0, 0, 0.8}, {0, 0, 1}}, kPrePourPose);  // 2 m away.
  EXPECT_GT(r.position_error, 0.5);
}

TEST(PourExpert, PoursEveryParticleOnFixedSeeds) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  auto driver = MakeExpert(*env);
  ASSERT_NE(driver, nullptr);
  for (uint64_t seed : {1, 2, 3, 17}) {
    absl::StatusOr<EpisodeResult> result = RunEpisode(*env, *driver, seed);
    ASSERT_TRUE(result.ok()) << result.status();
    EXPECT_EQ(result->final_reward, 100) << "seed " << seed;
    EXPECT_LT(result->length, 2000) << "seed " << seed;
    EXPECT_EQ(env->ParticlesInMug(), 0) << "seed " << seed;
  }
  EXPECT_EQ(driver->unreachable(), 0);
}

TEST(PourExpert, PlanIsSmoothAndWithinTheJointLimits) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  auto expert = PourExpert::Create(*env);
  ASSERT_TRUE(expert.ok());
  const PourExpertOptions options;
  for (uint64_t seed : {4, 5}) {
    env->Reset(seed);
    ASSERT_TRUE((*expert)->Plan(*env).ok()) << "seed " << seed;
    EXPECT_LT((*expert)->worst_position_error(), options.max_position_error);
    ArmPose previous = env->Observe().joint_positions;
    for (int t = 0; t < (*expert)->plan_steps(); ++t) {
      const ArmPose& q = (*expert)->Act(t);
      for (int j = 0; j < kArmJoints; ++j) {
        EXPECT_GE(q[j], kJointLower[j]);
        EXPECT_LE(q[j], kJointUpper[j]);
        // The lead on the targets adds to the planned speed; twice the limit bounds both.
        EXPECT_LT(std::abs(q[j] - previous[j]), 2 * options.joint_speed[j] / 100)
            << "seed " << seed << " step " << t << " joint " << j;
      }
      previous = q;
    }
    // Past the plan the last pose holds.
    EXPECT_EQ((*expert)->Act((*expert)->plan_steps() + 50), (*expert)->Act(1 << 20));
  }
}

TEST(PourExpert, BadOptionsAreRefused) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  PourExpertOptions options;
  options.tilt = 4;
  EXPECT_EQ(PourExpert::Create(*env, options).status().code(), absl::StatusCode::kInvalidArgument);
  options = {};
  options.joint_speed[2] = 0;
  EXPECT_EQ(PourExpert::Create(*env, options).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(EvalReport, SummarizesAsThePaperCounts) {
  std::vector<EpisodeResult> results(4);
  const double rewards[] = {100, 0, 50, 25};
  const int lengths[] = {700, 2000, 2000, 900};
  for (int i = 0; i < 4; ++i) {
    results[i].seed = i;
    results[i].final_reward = rewards[i];
    results[i].length = lengths[i];
  }
  results[0].latencies_ms = {10, 20, 30};
  results[1].latencies_ms = {40};
  results[0].chunk_row_steps = {0.01, 0.5, 0.02};
  results[1].chunk_row_steps = {0.03};
  results[2].target_steps = {0.002, 0.001};
  const EvalSummary s = Summarize(results);
  EXPECT_EQ(s.chunk_row_step.count, 4);
  EXPECT_EQ(s.chunk_row_step.p50, 0.02);  // Nearest rank: the 2nd of 4.
  EXPECT_EQ(s.chunk_row_step.p99, 0.5);
  EXPECT_EQ(s.chunk_row_step.max, 0.5);
  EXPECT_EQ(s.target_step.p50, 0.001);
  EXPECT_EQ(s.target_step.max, 0.002);
  EXPECT_EQ(s.rollouts, 4);
  EXPECT_DOUBLE_EQ(s.mean_reward, 43.75);
  EXPECT_DOUBLE_EQ(s.success_rate, 0.75);
  EXPECT_DOUBLE_EQ(s.full_rate, 0.25);
  EXPECT_EQ(s.max_reward, 100);
  EXPECT_DOUBLE_EQ(s.mean_length, 1400);
  EXPECT_EQ(s.min_length, 700);
  EXPECT_EQ(s.max_length, 2000);
  EXPECT_EQ(s.calls, 4);
  EXPECT_EQ(s.latency_p50_ms, 20);
  EXPECT_EQ(s.latency_p95_ms, 40);
  const nlohmann::json json = ToJson(results, s, {{"policy", "test"}});
  EXPECT_EQ(json["policy"], "test");
  EXPECT_EQ(json["rewards"], nlohmann::json({100.0, 0.0, 50.0, 25.0}));
  EXPECT_EQ(json["lengths"], nlohmann::json({700, 2000, 2000, 900}));
  EXPECT_DOUBLE_EQ(json["success_rate"].get<double>(), 0.75);
  EXPECT_EQ(json["chunk_row_step"]["max"], 0.5);
  EXPECT_EQ(json["target_step"]["count"], 2);
  EXPECT_THAT(FormatTable("test", s), HasSubstr("| test | 4 | 43.75 | 75% | 25% | 100.0 |"));
  EXPECT_EQ(json["commanded_motion"]["limit_exceeded_ticks"], 0);  // No targets: no motion.
}

// The commanded targets, unfiltered, judged against the Franka limits from the start pose on:
// a jump from the start counts, and the episodes' motions are not joined end to start.
TEST(EvalReport, JudgesTheCommandedMotionAgainstTheFrankaLimits) {
  std::vector<EpisodeResult> results(2);
  for (EpisodeResult& r : results) {
    r.start.fill(0.5);
    for (int t = 1; t <= 20; ++t) {  // 0.05 rad/s on every joint from rest: 5 rad/s^2, 500
      ArmPose target;                // rad/s^3 on the first tick, inside every limit.
      target.fill(0.5 + 0.0005 * t);
      r.targets.push_back(target);
    }
  }
  // The second episode's 11th target is 0.05 rad off on joint 2 (5 rad/s there and back):
  // velocity beyond the limit on 2 ticks, acceleration (500, -1000, 500 rad/s^2) on 3 and
  // jerk on 4. The first episode's end is not joined to the second's start.
  results[1].targets[10][1] += 0.05;
  // The first episode starts 0.05 rad away on joint 3: its first target is a jump from the
  // start pose (5.05 rad/s, then back to 0.05): velocity beyond on 1 tick, acceleration
  // (505, -500) on 2, jerk on 3.
  results[0].start[2] -= 0.05;
  const EvalSummary s = Summarize(results);
  EXPECT_EQ(s.commanded.ticks, 40);
  EXPECT_EQ(s.commanded.velocity_exceeded_ticks, 2 + 1);
  EXPECT_EQ(s.commanded.acceleration_exceeded_ticks, 3 + 2);
  EXPECT_EQ(s.commanded.jerk_exceeded_ticks, 4 + 3);
  EXPECT_EQ(s.commanded.exceeded_ticks, 4 + 3);
  EXPECT_NEAR(s.commanded.velocity_max[1], 5.05, 1e-9);
  EXPECT_NEAR(s.commanded.velocity_max[2], 5.05, 1e-9);
  EXPECT_NEAR(s.commanded.velocity_max[0], 0.05, 1e-9);
  const nlohmann::json json = ToJson(results, s, {});
  EXPECT_EQ(json["commanded_motion"]["ticks"], 40);
  EXPECT_EQ(json["commanded_motion"]["acceleration_exceeded_ticks"], 5);
  EXPECT_THAT(FormatTable("test", s), HasSubstr(" | 7 (17.50%) |\n"));
  // Where each episode's first target lies from its start pose: 0.0505 rad (joint 3), 0.0005.
  EXPECT_EQ(s.start_offset.count, 2);
  EXPECT_NEAR(s.start_offset.max, 0.0505, 1e-12);
  EXPECT_NEAR(s.start_offset.p50, 0.0005, 1e-12);
  EXPECT_NEAR(json["start_offset"]["max"].get<double>(), 0.0505, 1e-12);
  // Nothing recorded (a robot's summary): no figure, not a clean one.
  EXPECT_THAT(FormatTable("test", Summarize({EpisodeResult{}})), HasSubstr(" | - |\n"));
}

TEST(DemoRecorder, WritesTheTrajectoriesTheExpertDrove) {
  auto [env, renderer] = RenderedEnv();
  ASSERT_NE(renderer, nullptr);
  auto driver = MakeExpert(*env);
  ASSERT_NE(driver, nullptr);
  const diffclone::testing::TempDir temp_dir;
  const std::string dir = temp_dir / "record";  // Made by the program.
  auto recorder = DemoRecorder::Create(renderer, {.dir = dir, .frame_every = 10});
  ASSERT_TRUE(recorder.ok()) << recorder.status();
  for (int i = 0; i < 2; ++i) {
    (*recorder)->BeginTrajectory(i, 40 + i);
    absl::StatusOr<EpisodeResult> result =
        RunEpisode(*env, *driver, 40 + i, recorder->get(), kShortEpisode);
    ASSERT_TRUE(result.ok()) << result.status();
    ASSERT_TRUE((*recorder)->EndTrajectory(*result).ok());
  }
  ASSERT_TRUE((*recorder)->Finish(40, "expert").ok());

  const nlohmann::json dataset =
      nlohmann::json::parse(diffclone::testing::ReadFile(dir + "/dataset.json"));
  EXPECT_EQ(dataset["format"], "diffclone-sim-demonstrations");
  EXPECT_EQ(dataset["image_width"], 320);
  EXPECT_EQ(dataset["frame_every"], 10);
  ASSERT_EQ(dataset["trajectories"].size(), 2u);
  for (int i = 0; i < 2; ++i) {
    const nlohmann::json& t = dataset["trajectories"][i];
    EXPECT_EQ(t["seed"], 40 + i);
    EXPECT_EQ(t["length"], 120);
    EXPECT_EQ(t["frames"], 12);
    const std::string traj = dir + "/" + t["dir"].get<std::string>();
    // Replaying the recorded targets from the same seed gives the recorded positions.
    const NpyArray positions = diffclone::testing::LoadNpy(traj + "/joint_positions.npy");
    const NpyArray targets = diffclone::testing::LoadNpy(traj + "/joint_targets.npy");
    ASSERT_EQ(positions.shape, (std::vector<int64_t>{120, kArmJoints}));
    ASSERT_EQ(targets.shape, (std::vector<int64_t>{120, kArmJoints}));
    EXPECT_EQ(diffclone::testing::LoadNpy(traj + "/rewards.npy").shape,
              (std::vector<int64_t>{120}));
    const std::string terminated = diffclone::testing::ReadFile(traj + "/terminated.npy");
    EXPECT_THAT(terminated, HasSubstr("'descr': '|u1', 'fortran_order': False, 'shape': (120,)"));
    EXPECT_EQ(terminated.back(), 0);  // 120 steps are too few to pour.
    env->Reset(40 + i);
    ASSERT_TRUE(driver->Begin(*env).ok());
    for (int step = 0; step < 120; ++step) {
      std::array<double, kArmJoints> q;
      for (int j = 0; j < kArmJoints; ++j) {
        EXPECT_NEAR(env->Observe().joint_positions[j], positions.f32[step * kArmJoints + j], 1e-5)
            << "step " << step;
        q[j] = driver->expert().Act(step)[j];
        EXPECT_NEAR(q[j], targets.f32[step * kArmJoints + j], 1e-6);
      }
      ASSERT_TRUE(env->Step(q).ok());
    }
    const cv::Mat frame = cv::imread(traj + "/frames/000110.jpg");
    EXPECT_EQ(frame.cols, 320);
    EXPECT_EQ(frame.rows, 240);
    EXPECT_FALSE(fs::exists(traj + "/frames/000111.jpg"));
  }
  fs::remove_all(dir);
}

class ClosedLoopTest : public ::testing::Test {
 protected:
  void SetUp() override {
    server_ = diffclone::testing::StartTestServer(diffclone::testing::TestServerOptions());
    ASSERT_NE(server_, nullptr);
    absl::StatusOr<std::unique_ptr<client::PolicyClient>> made = client::PolicyClient::Create(
        {.target = absl::StrCat("127.0.0.1:", server_->port()), .seed = 5});
    ASSERT_TRUE(made.ok()) << made.status();
    client_ = *std::move(made);
    auto [env, renderer] = RenderedEnv();
    ASSERT_NE(renderer, nullptr);
    env_ = env;
    renderer_ = renderer;
  }

  std::unique_ptr<server::PolicyServer> server_;
  std::unique_ptr<client::PolicyClient> client_;
  // Replays `sent` from `seed` up to `step` and asks the server for the chunk call
  // `call_index` of a client seeded 5 got there: what the driver should have been given.
  client::ActionChunk ChunkAt(uint64_t seed, const std::vector<ArmPose>& sent, int step,
                              int call_index) {
    env_->Reset(seed);
    for (int t = 0; t < step; ++t) EXPECT_TRUE(env_->Step(sent[t]).ok());
    absl::StatusOr<Frame> frame = renderer_->Render(env_->data(), "newerview");
    EXPECT_TRUE(frame.ok());
    const PourObservation obs = env_->Observe();
    auto replay = client::PolicyClient::Create(
        {.target = absl::StrCat("127.0.0.1:", server_->port()), .seed = 5u + call_index});
    EXPECT_TRUE(replay.ok());
    absl::StatusOr<client::ActionChunk> chunk =
        (*replay)->Act({.joint_positions = obs.joint_positions,
                        .image = client::RgbImageView{frame->width, frame->height, frame->rgb}});
    EXPECT_TRUE(chunk.ok()) << chunk.status();
    return chunk.ok() ? *chunk : client::ActionChunk{};
  }

  PourEnv* env_ = nullptr;
  OffscreenRenderer* renderer_ = nullptr;
};

// Records what was sent, to check it against the chunks.
class TargetLog : public EpisodeObserver {
 public:
  absl::Status BeforeStep(PourEnv&, const ArmPose& targets) override {
    sent.push_back(targets);
    return absl::OkStatus();
  }
  absl::Status AfterStep(const PourStep&) override { return absl::OkStatus(); }
  std::vector<ArmPose> sent;
};

TEST_F(ClosedLoopTest, AnEpisodeRunsThroughTheServer) {
  auto driver = ServerDriver::Create(client_.get(), renderer_, {});
  ASSERT_TRUE(driver.ok()) << driver.status();
  EXPECT_EQ((*driver)->horizon(), 16);
  const int execute = (*driver)->execute_steps();
  ASSERT_GT(execute, 0);
  TargetLog log;
  absl::StatusOr<EpisodeResult> result = RunEpisode(*env_, **driver, 3, &log, kShortEpisode);
  ASSERT_TRUE(result.ok()) << result.status();
  EXPECT_EQ(result->length, kShortEpisode);
  EXPECT_EQ(result->latencies_ms.size(), size_t((kShortEpisode + execute - 1) / execute));
  for (double ms : result->latencies_ms) EXPECT_GT(ms, 0);
  ASSERT_EQ(log.sent.size(), size_t(kShortEpisode));
  // The targets are the server's: finite, and a new chunk each execute_steps.
  int changes = 0;
  for (size_t t = 1; t < log.sent.size(); ++t) {
    for (double q : log.sent[t]) EXPECT_TRUE(std::isfinite(q));
    changes += log.sent[t] != log.sent[t - 1];
  }
  EXPECT_GE(changes, kShortEpisode / execute - 1);
  // Time stands still while a call is in flight: the second chunk, asked at step
  // execute_steps, is executed from its first row.
  const client::ActionChunk second = ChunkAt(3, log.sent, execute, 1);
  ASSERT_EQ(second.horizon, 16);
  for (int row = 0; row < execute; ++row) {
    for (int j = 0; j < kArmJoints; ++j) {
      EXPECT_NEAR(log.sent[execute + row][j], second.at(row, j), 1e-5) << "row " << row;
    }
  }
  // Its smoothness as returned: the largest joint change between its consecutive rows, 15 per
  // chunk; and the commanded targets' from each step to the next.
  ASSERT_EQ(result->chunk_row_steps.size(), result->latencies_ms.size() * 15);
  for (int r = 1; r < 16; ++r) {
    double step = 0;
    for (int j = 0; j < kArmJoints; ++j) {
      step = std::max(step, double(std::abs(second.at(r, j) - second.at(r - 1, j))));
    }
    EXPECT_NEAR(result->chunk_row_steps[15 + r - 1], step, 2e-5) << "row " << r;
  }
  ASSERT_EQ(result->target_steps.size(), size_t(kShortEpisode - 1));
  for (size_t t = 1; t < log.sent.size(); ++t) {
    double step = 0;
    for (int j = 0; j < kArmJoints; ++j) {
      step = std::max(step, std::abs(log.sent[t][j] - log.sent[t - 1][j]));
    }
    EXPECT_NEAR(result->target_steps[t - 1], step, 1e-12) << "step " << t;
  }

  // The same seeds, the same episode: the loop is reproducible end to end.
  auto again = client::PolicyClient::Create(
      {.target = absl::StrCat("127.0.0.1:", server_->port()), .seed = 5});
  ASSERT_TRUE(again.ok());
  auto driver2 = ServerDriver::Create(again->get(), renderer_, {});
  ASSERT_TRUE(driver2.ok());
  TargetLog log2;
  ASSERT_TRUE(RunEpisode(*env_, **driver2, 3, &log2, kShortEpisode).ok());
  ASSERT_EQ(log2.sent.size(), log.sent.size());
  for (size_t t = 0; t < log.sent.size(); ++t) {
    for (int j = 0; j < kArmJoints; ++j) EXPECT_NEAR(log2.sent[t][j], log.sent[t][j], 1e-5);
  }
}

TEST_F(ClosedLoopTest, AskingEarlyKeepsTheArmMovingAndSkipsElapsedRows) {
  auto driver =
      ServerDriver::Create(client_.get(), renderer_, {.execute_steps = 8, .ask_early_steps = 3});
  ASSERT_TRUE(driver.ok()) << driver.status();
  TargetLog log;
  absl::StatusOr<EpisodeResult> result = RunEpisode(*env_, **driver, 3, &log, kShortEpisode);
  ASSERT_TRUE(result.ok()) << result.status();
  EXPECT_EQ(result->length, kShortEpisode);
  EXPECT_EQ(result->latencies_ms.size(), size_t(kShortEpisode / 8));
  // The second call went out at step 5 with that step's observation; by the time its chunk
  // is used (step 8) three of its rows are past, so rows 3-10 drive steps 8-15.
  const client::ActionChunk second = ChunkAt(3, log.sent, 5, 1);
  ASSERT_EQ(second.horizon, 16);
  for (int row = 3; row < 11; ++row) {
    for (int j = 0; j < kArmJoints; ++j) {
      EXPECT_NEAR(log.sent[8 + row - 3][j], second.at(row, j), 1e-5) << "row " << row;
    }
  }
}

TEST_F(ClosedLoopTest, OptionsThatDoNotFitTheModelAreRefused) {
  auto too_long = ServerDriver::Create(client_.get(), renderer_, {.execute_steps = 17});
  EXPECT_EQ(too_long.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(too_long.status().message()), HasSubstr("execute_steps"));
  auto early =
      ServerDriver::Create(client_.get(), renderer_, {.execute_steps = 8, .ask_early_steps = 8});
  EXPECT_EQ(early.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(early.status().message()), HasSubstr("ask_early_steps"));
}

// The shipped model pours, completely and smoothly: models/pour.bin through a real server on
// loopback, in closed loop, with its default sampler and eval's default continuation
// (inpaint), on fixed seeds. The bounds sit below what 50 rollouts measured
// (docs/results.md), so only a real regression fails them: success, all poured, and the
// largest joint change between consecutive rows of the chunks as the server returned them.
TEST(PourModel, PoursCompletelyAndSmoothlyThroughTheServerOnFixedSeeds) {
  const std::string model = diffclone::testing::PourModel();
  ASSERT_TRUE(fs::exists(model)) << model << " is missing: scripts/train_pour.sh makes it";
  std::unique_ptr<server::PolicyServer> server =
      diffclone::testing::StartTestServer(diffclone::testing::TestServerOptions({model}));
  ASSERT_NE(server, nullptr);
  auto client = client::PolicyClient::Create(
      {.target = diffclone::testing::LoopbackTarget(server->port()), .seed = 0});
  ASSERT_TRUE(client.ok());
  auto [env, renderer] = RenderedEnv();
  ASSERT_NE(renderer, nullptr);
  auto driver = ServerDriver::Create(client->get(), renderer,
                                     {.continuation = client::Continuation::kInpaint});
  ASSERT_TRUE(driver.ok()) << driver.status();
  std::vector<EpisodeResult> results;
  for (uint64_t seed : kRegressionSeeds) {
    absl::StatusOr<EpisodeResult> result = RunEpisode(*env, **driver, seed);
    ASSERT_TRUE(result.ok()) << result.status();
    std::printf("seed %llu: reward %.1f in %d steps\n", static_cast<unsigned long long>(seed),
                result->final_reward, result->length);
    results.push_back(*std::move(result));
  }
  const EvalSummary s = Summarize(results);
  std::printf(
      "success %.0f%%, all poured %.0f%%, mean reward %.1f; chunk row step p50 %.4f p99 "
      "%.4f max %.4f rad\n",
      100 * s.success_rate, 100 * s.full_rate, s.mean_reward, s.chunk_row_step.p50,
      s.chunk_row_step.p99, s.chunk_row_step.max);
  EXPECT_GE(s.success_rate * s.rollouts, kRegressionMinSuccesses - 1e-9);
  EXPECT_GE(s.full_rate * s.rollouts, kRegressionMinAllPoured - 1e-9);
  EXPECT_GE(s.mean_reward, kRegressionMinMeanReward);
  EXPECT_LE(s.chunk_row_step.p99, kRegressionMaxRowStepP99);
  EXPECT_LE(s.chunk_row_step.max, kRegressionMaxRowStep);
}

// The program itself, as the README runs it.
std::string SimBinary() { return diffclone::testing::BinaryPath("sim_client/diffclone_sim"); }

TEST(DiffcloneSim, ExpertEvalWritesTheTableAndJson) {
  const diffclone::testing::TempDir temp_dir;
  const std::string dir = temp_dir / "cli";  // Made by the program.
  fs::create_directories(dir);
  const std::string json = dir + "/eval.json";
  const auto [rc, out] = diffclone::testing::RunProgram(
      absl::StrCat(SimBinary(), " eval --expert --episodes 2 --seed 1 --json ", json));
  ASSERT_EQ(rc, 0) << out;
  EXPECT_THAT(out, HasSubstr("| expert | 2 | 100.00 | 100% |"));
  const nlohmann::json result = nlohmann::json::parse(diffclone::testing::ReadFile(json));
  EXPECT_EQ(result["mean_reward"], 100.0);
  EXPECT_EQ(result["success_rate"], 1.0);
  EXPECT_EQ(result["rewards"].size(), 2u);
  EXPECT_EQ(result["lengths"].size(), 2u);
  fs::remove_all(dir);
}

TEST(DiffcloneSim, BadCommandLinesSayWhatIsWrong) {
  auto run = [](const std::string& args) {
    diffclone::testing::ProgramResult result =
        diffclone::testing::RunProgram(absl::StrCat(SimBinary(), " ", args));
    return std::pair{result.exit_code, std::move(result.output)};
  };
  auto [rc, out] = run("eval");
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("exactly one of --expert and --server"));
  std::tie(rc, out) = run("fly");
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("unknown command 'fly'"));
  std::tie(rc, out) = run("record --episodes 1");
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("--out"));
  std::tie(rc, out) = run("eval --expert --scene /no/such/scene.xml");
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("/no/such/scene.xml"));
}

}  // namespace
}  // namespace diffclone::sim
