// diffclone_robot end to end on loopback: a real policy server, the simulated Panda behind its
// real RobotBridge service, and RobotLoop (or the diffclone_robot program) between them. The
// faults are real too: the server drained and restarted mid-run, a proxy in front of the real
// server that answers late or with targets beyond the limits, a bridge whose frames do not
// decode, a camera that hangs.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <thread>

#include <gmock/gmock.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "absl/cleanup/cleanup.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "client/policy_client.h"
#include "client/robot/robot_loop.h"
#include "client/robot/safety_filter.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "server/policy_server.h"
#include "sim_client/sim_robot_bridge.h"
#include "tests/harness.h"

namespace diffclone::robot {
namespace {

namespace fs = std::filesystem;
using sim::kArmJoints;
using sim::kJointLower;
using sim::kJointUpper;
constexpr std::array<double, kArmJoints> kPrePose = sim::kPrePourPose;
using ::testing::HasSubstr;

using diffclone::testing::PourModel;
using diffclone::testing::TinyModel;
using diffclone::testing::WaitFor;

std::unique_ptr<server::PolicyServer> StartPolicy(const std::string& weights, int port = 0) {
  server::ServerOptions options = diffclone::testing::TestServerOptions({weights});
  options.port = port;
  return diffclone::testing::StartTestServer(options);
}

// A gRPC server on a free loopback port for `service`.
std::unique_ptr<grpc::Server> Serve(grpc::Service* service, int* port) {
  grpc::ServerBuilder builder;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), port);
  builder.RegisterService(service);
  return builder.BuildAndStart();
}

// The simulated Panda on loopback. OSMesa: EGL's device probing leaks where LeakSanitizer
// cannot name it (tests/lsan.supp).
struct Bridge {
  explicit Bridge(sim::SimBridgeOptions options = {}) {
    options.backend = sim::RenderBackend::kOsmesa;
    absl::StatusOr<std::unique_ptr<sim::SimRobotBridge>> made =
        sim::SimRobotBridge::Create(options);
    EXPECT_TRUE(made.ok()) << made.status();
    if (!made.ok()) return;
    sim = *std::move(made);
    server = Serve(sim.get(), &port);
    auto c = BridgeClient::Create(absl::StrCat("127.0.0.1:", port));
    client = *std::move(c);
    auto i = client->GetRobotInfo(absl::Seconds(10));
    EXPECT_TRUE(i.ok()) << i.status();
    info = *i;
  }
  ~Bridge() {
    if (server != nullptr) server->Shutdown(std::chrono::system_clock::now());
  }
  // Every target that reached the arm, episode after episode.
  std::vector<std::array<double, kArmJoints>> Applied() {
    std::vector<std::array<double, kArmJoints>> out;
    std::vector<sim::SimEpisode> episodes = sim->finished_episodes();
    episodes.push_back(sim->current_episode());
    for (const sim::SimEpisode& e : episodes) {
      out.insert(out.end(), e.applied.begin(), e.applied.end());
    }
    return out;
  }

  std::unique_ptr<sim::SimRobotBridge> sim;
  std::unique_ptr<grpc::Server> server;
  int port = 0;
  std::unique_ptr<BridgeClient> client;
  v1::RobotInfo info;
};

// A Policy service in front of the real server that answers Act late, or with every target
// moved by an offset: the faults a robot must survive.
class FaultyPolicy final : public v1::Policy::Service {
 public:
  FaultyPolicy(int upstream_port, absl::Duration delay, float offset)
      : stub_(v1::Policy::NewStub(grpc::CreateChannel(absl::StrCat("127.0.0.1:", upstream_port),
                                                      grpc::InsecureChannelCredentials()))),
        delay_ms_(absl::ToInt64Milliseconds(delay)),
        offset_(offset) {}

  grpc::Status Act(grpc::ServerContext*, const v1::ActRequest* request,
                   grpc::ServerWriter<v1::ActResponse>* writer) override {
    grpc::ClientContext context;
    auto reader = stub_->Act(&context, *request);
    std::vector<v1::ActResponse> responses;
    for (v1::ActResponse r; reader->Read(&r);) responses.push_back(r);
    grpc::Status status = reader->Finish();
    std::this_thread::sleep_for(std::chrono::milliseconds(delay_ms_.load()));
    for (v1::ActResponse& r : responses) {
      for (float& a : *r.mutable_actions()) a += offset_;
      writer->Write(r);
    }
    return status;
  }
  void set_delay(absl::Duration delay) { delay_ms_ = absl::ToInt64Milliseconds(delay); }

  grpc::Status GetModelInfo(grpc::ServerContext*, const v1::GetModelInfoRequest* request,
                            v1::ModelInfo* info) override {
    grpc::ClientContext context;
    return stub_->GetModelInfo(&context, *request, info);
  }

 private:
  std::unique_ptr<v1::Policy::Stub> stub_;
  std::atomic<int64_t> delay_ms_;
  float offset_;
};

std::unique_ptr<client::PolicyClient> Policy(int port, absl::Duration timeout = absl::Seconds(2));

// A FaultyPolicy on loopback and a client of it.
struct FaultyProxy {
  FaultyProxy(int upstream_port, absl::Duration delay, float offset)
      : service(upstream_port, delay, offset),
        server(Serve(&service, &port)),
        policy(Policy(port)) {}
  ~FaultyProxy() { server->Shutdown(std::chrono::system_clock::now()); }
  FaultyPolicy service;
  int port = 0;
  std::unique_ptr<grpc::Server> server;
  std::unique_ptr<client::PolicyClient> policy;
};

std::unique_ptr<client::PolicyClient> Policy(int port, absl::Duration timeout) {
  // DDIM with few steps: the tiny model answers in milliseconds, so the faults' timing is
  // what the tests set, not the sampler's.
  auto made = client::PolicyClient::Create({.target = absl::StrCat("127.0.0.1:", port),
                                            .scheduler = "ddim",
                                            .num_inference_steps = 4,
                                            .seed = 3,
                                            .timeout = timeout});
  EXPECT_TRUE(made.ok()) << made.status();
  return made.ok() ? *std::move(made) : nullptr;
}

ChunkRequester ViaAct(client::PolicyClient* policy) {
  return [policy](const client::Observation& o) { return policy->ActAsync(o); };
}

// `request`, and the session stops when it asks for chunk `chunks` + 1: by then `chunks` have
// come back (a loop has one call in flight at a time). Sessions that count chunks end on what
// they did, not after a fixed time, since how many chunks fit in a time is the machine's load;
// their duration only ends a hung session.
ChunkRequester StopAfterChunks(int chunks, ChunkRequester request, std::atomic<bool>* stop) {
  auto asked = std::make_shared<std::atomic<int>>(0);
  return [chunks, request = std::move(request), stop, asked](const client::Observation& o) {
    if (++*asked > chunks) *stop = true;
    return request(o);
  };
}

RobotLoopOptions Options(absl::Duration duration) {
  RobotLoopOptions options;
  options.duration = duration;
  return options;
}

absl::StatusOr<RobotSessionSummary> RunLoop(Bridge& bridge, ChunkRequester request,
                                            const RobotLoopOptions& options,
                                            SessionLog* log = nullptr,
                                            FrameGrabber grabber = nullptr,
                                            const std::atomic<bool>* stop = nullptr) {
  absl::StatusOr<std::unique_ptr<RobotLoop>> loop = RobotLoop::Create(
      bridge.client.get(), bridge.info, std::move(request), std::move(grabber), log, options);
  if (!loop.ok()) return loop.status();
  std::atomic<bool> never{false};
  return (*loop)->RunSession(stop != nullptr ? *stop : never);
}

// What the safety filter promises for every target that reached the arm: inside the position
// limits, and, differentiated over the targets, within the Franka Panda's velocity (or the
// lower --max_joint_speed). With `every_tick` (a lockstep bridge: each tick's target reached
// the arm once, in order) also within its acceleration limits; a real-time bridge inserts its
// own hold targets when targets pause (--hold_after), which no filter tick made.
void ExpectWithinLimitsAndSpeed(const std::vector<std::array<double, kArmJoints>>& applied,
                                const RobotLoopOptions& options, bool every_tick = false) {
  const double rate = options.rate_hz;
  std::array<double, kArmJoints> velocity{};  // From rest.
  for (size_t t = 0; t < applied.size(); ++t) {
    for (int j = 0; j < kArmJoints; ++j) {
      ASSERT_GE(applied[t][j], kJointLower[j] + options.safety.position_margin - 1e-9) << t;
      ASSERT_LE(applied[t][j], kJointUpper[j] - options.safety.position_margin + 1e-9) << t;
      if (t == 0) continue;
      double v_max = kFrankaMaxVelocity[j];
      if (options.safety.max_joint_speed > 0) {
        v_max = std::min(v_max, options.safety.max_joint_speed);
      }
      const double v = (applied[t][j] - applied[t - 1][j]) * rate;
      ASSERT_LE(std::abs(v), v_max + 1e-6) << "velocity, target " << t << ", joint " << j;
      if (every_tick && options.safety.limit_acceleration && t >= 2) {  // The first target's
                                                                        // own velocity is not
                                                                        // recorded.
        ASSERT_LE(std::abs(v - velocity[j]) * rate, kFrankaMaxAcceleration[j] + 1e-3)
            << "acceleration, target " << t << ", joint " << j;
      }
      velocity[j] = v;
    }
  }
}

std::vector<nlohmann::json> ReadLines(const std::string& path) {
  std::vector<nlohmann::json> lines;
  std::ifstream in(path);
  for (std::string line; std::getline(in, line);) lines.push_back(nlohmann::json::parse(line));
  return lines;
}

// The commanded motion of a run of targets, by finite differences over the ticks: the largest
// |velocity|, |acceleration| and |jerk| of each joint.
struct MotionPeaks {
  std::vector<double> velocity, acceleration, jerk;
};
MotionPeaks Peaks(const std::vector<std::vector<double>>& targets, double dt) {
  const size_t n = targets.front().size();
  MotionPeaks peaks{std::vector<double>(n), std::vector<double>(n), std::vector<double>(n)};
  for (size_t j = 0; j < n; ++j) {
    double v_prev = 0, a_prev = 0;
    for (size_t t = 1; t < targets.size(); ++t) {
      const double v = (targets[t][j] - targets[t - 1][j]) / dt;
      const double a = (v - v_prev) / dt;
      peaks.velocity[j] = std::max(peaks.velocity[j], std::abs(v));
      peaks.acceleration[j] = std::max(peaks.acceleration[j], std::abs(a));
      peaks.jerk[j] = std::max(peaks.jerk[j], std::abs(a - a_prev) / dt);
      v_prev = v;
      a_prev = a;
    }
  }
  return peaks;
}

void ExpectWithinFrankaLimits(const MotionPeaks& peaks) {
  for (size_t j = 0; j < 7; ++j) {
    EXPECT_LE(peaks.velocity[j], kFrankaMaxVelocity[j] + 1e-9) << "joint " << j;
    EXPECT_LE(peaks.acceleration[j], kFrankaMaxAcceleration[j] + 1e-6) << "joint " << j;
    EXPECT_LE(peaks.jerk[j], kFrankaMaxJerk[j] + 1e-3) << "joint " << j;
  }
}

SafetyFilter FrankaFilter(double rate_hz = 100) {
  SafetyOptions options;
  options.limit_acceleration = true;
  options.max_joint_speed = 0;
  options.rate_hz = rate_hz;
  absl::StatusOr<SafetyFilter> f = SafetyFilter::Create({.lower = std::vector<double>(7, -2.8),
                                                         .upper = std::vector<double>(7, 2.8),
                                                         .max_velocity = {}},
                                                        options);
  EXPECT_TRUE(f.ok()) << f.status();
  return *std::move(f);
}

// A target that moves within the arm's limits reaches it unchanged: the filter does not drive.
TEST(SafetyFilter, SmoothMotionPassesUnchanged) {
  const SafetyFilter f = FrankaFilter();
  MotionState state = f.Start(std::vector<double>(7, 0.0));
  for (int t = 1; t <= 300; ++t) {
    std::vector<double> target(7);
    // 0.3 rad at 0.5 Hz: 0.94 rad/s and 3 rad/s^2 at most.
    for (int j = 0; j < 7; ++j) target[j] = 0.3 * (1 - std::cos(M_PI * t * 0.01));
    const FilteredTarget out = f.Apply(target, &state);
    ASSERT_FALSE(out.rate_limited) << "tick " << t;
    EXPECT_FALSE(out.clamped);
    for (int j = 0; j < 7; ++j) EXPECT_NEAR(out.target[j], target[j], 1e-12);
  }
}

// A new chunk that starts 0.5 rad away: reached within the Franka limits, without overshoot,
// and followed exactly once reached. Every joint, with its own limits.
TEST(SafetyFilter, AJumpIsReachedWithinTheLimitsWithoutOvershoot) {
  for (double rate_hz : {100.0, 1000.0}) {
    const SafetyFilter f = FrankaFilter(rate_hz);
    MotionState state = f.Start(std::vector<double>(7, 0.0));
    const std::vector<double> goal(7, 0.5);
    std::vector<std::vector<double>> sent = {state.position};
    int reached = -1;
    for (int t = 1; t <= 2 * rate_hz; ++t) {
      const FilteredTarget out = f.Apply(goal, &state);
      sent.push_back(out.target);
      for (int j = 0; j < 7; ++j) {
        ASSERT_LE(out.target[j], 0.5 + 1e-9) << rate_hz << " Hz: overshoot, joint " << j;
      }
      if (reached < 0 && !out.rate_limited) reached = t;
    }
    ASSERT_GT(reached, 0) << rate_hz << " Hz: never reached";
    for (int j = 0; j < 7; ++j) EXPECT_NEAR(sent.back()[j], goal[j], 1e-12);
    // Joint 2's acceleration limit (7.5 rad/s^2) bounds the time: at least 2 sqrt(0.5 / 7.5) s.
    EXPECT_GE(reached / rate_hz, 2 * std::sqrt(0.5 / 7.5) - 0.02);
    EXPECT_LE(reached / rate_hz, 1.0) << rate_hz << " Hz";
    ExpectWithinFrankaLimits(Peaks(sent, 1 / rate_hz));
  }
}

// Chunks that each start somewhere else, every 8 ticks, for 20 s: the commands stay within
// every limit, whatever the policy asks.
TEST(SafetyFilter, RandomChunksStayWithinTheLimits) {
  const SafetyFilter f = FrankaFilter();
  MotionState state = f.Start(std::vector<double>(7, 0.0));
  std::vector<std::vector<double>> sent = {state.position};
  uint64_t rng = 17;
  auto uniform = [&rng](double lo, double hi) {
    rng = rng * 6364136223846793005ull + 1442695040888963407ull;
    return lo + (hi - lo) * static_cast<double>(rng >> 11) / 9007199254740992.0;
  };
  std::vector<double> start(7), slope(7);
  int changed = 0;
  for (int t = 0; t < 2000; ++t) {
    if (t % 8 == 0) {
      for (int j = 0; j < 7; ++j) {
        start[j] = uniform(-1.5, 1.5);
        slope[j] = uniform(-0.05, 0.05);  // Up to 5 rad/s: beyond the velocity limit too.
      }
    }
    std::vector<double> target(7);
    for (int j = 0; j < 7; ++j) target[j] = start[j] + slope[j] * (t % 8);
    const FilteredTarget out = (t % 400 < 350) ? f.Apply(target, &state) : f.Hold(&state);
    changed += out.rate_limited;
    sent.push_back(out.target);
  }
  EXPECT_GT(changed, 1000);
  ExpectWithinFrankaLimits(Peaks(sent, 0.01));
}

// With nothing to follow, the arm brakes within the limits and stays where it stops.
TEST(SafetyFilter, HoldBrakesAndStays) {
  const SafetyFilter f = FrankaFilter();
  MotionState state = f.Start(std::vector<double>(7, 0.0));
  std::vector<std::vector<double>> sent = {state.position};
  for (int t = 1; t <= 100; ++t) {  // Up to speed: 1.5 rad/s.
    std::vector<double> target(7, 0.015 * t);
    sent.push_back(f.Apply(target, &state).target);
  }
  for (int t = 0; t < 100; ++t) sent.push_back(f.Hold(&state).target);
  for (int j = 0; j < 7; ++j) {
    EXPECT_EQ(state.velocity[j], 0) << "joint " << j;
    EXPECT_EQ(sent.back()[j], sent[sent.size() - 2][j]);
  }
  ExpectWithinFrankaLimits(Peaks(sent, 0.01));
}

// --motion_limits velocity: each joint's speed per tick only, and a hold that stops the target
// dead.
TEST(SafetyFilter, VelocityLimitsAloneCapEachTick) {
  SafetyOptions options;
  options.limit_acceleration = false;
  options.position_margin = 0.1;
  options.max_joint_speed = 1.0;
  options.rate_hz = 10;
  absl::StatusOr<SafetyFilter> f = SafetyFilter::Create(
      {.lower = {-1, -2}, .upper = {1, 2}, .max_velocity = {10, 0.5}}, options);
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_THAT(f->max_velocity(), ::testing::ElementsAre(1.0, 0.5));
  MotionState state = f->Start(std::vector<double>{0.85, 0});
  FilteredTarget out = f->Apply(std::vector<double>{5, 0.01}, &state);
  EXPECT_TRUE(out.clamped);
  EXPECT_FALSE(out.rate_limited);
  EXPECT_DOUBLE_EQ(out.target[0], 0.9);
  out = f->Apply(std::vector<double>{0.5, -1}, &state);
  EXPECT_TRUE(out.rate_limited);
  EXPECT_DOUBLE_EQ(out.target[0], 0.8);  // 1 rad/s for a tick of 0.1 s.
  EXPECT_DOUBLE_EQ(out.target[1], 0.01 - 0.05);
  const std::vector<double> before = out.target;
  out = f->Hold(&state);
  EXPECT_EQ(out.target, before);
  out = f->Apply(std::vector<double>{NAN, 0}, &state);
  EXPECT_TRUE(out.rejected);
  EXPECT_EQ(out.target, before);
}

TEST(SafetyFilter, ClampsToTheLimitsAndHoldsOnNonFiniteTargets) {
  absl::StatusOr<SafetyFilter> f =
      SafetyFilter::Create({.lower = {-1, -2}, .upper = {1, 2}, .max_velocity = {10, 0.5}},
                           {.position_margin = 0.1,
                            .limit_acceleration = true,
                            .max_joint_speed = 1.0,
                            .max_velocity = {3, 3},
                            .max_acceleration = {100, 100},
                            .max_jerk = {1e5, 1e5},
                            .rate_hz = 10});
  ASSERT_TRUE(f.ok()) << f.status();
  // Speed: the lowest of the profile, --max_joint_speed and the bridge's limit.
  EXPECT_THAT(f->max_velocity(), ::testing::ElementsAre(1.0, 0.5));
  MotionState state = f->Start(std::vector<double>{0.85, 0});
  FilteredTarget out = f->Apply(std::vector<double>{5, 0.01}, &state);
  EXPECT_TRUE(out.clamped);
  EXPECT_FALSE(out.rate_limited);
  EXPECT_DOUBLE_EQ(out.target[0], 0.9);  // The limit less the margin.
  EXPECT_DOUBLE_EQ(out.target[1], 0.01);
  out = f->Apply(std::vector<double>{0.5, -1}, &state);
  EXPECT_TRUE(out.rate_limited);
  EXPECT_GT(out.target[0], 0.5);
  EXPECT_GE(out.target[1], 0.01 - 0.05 - 1e-12);  // 0.5 rad/s for a tick of 0.1 s.
  out = f->Apply(std::vector<double>{NAN, 0}, &state);
  EXPECT_TRUE(out.rejected);
  for (int j = 0; j < 2; ++j) EXPECT_TRUE(std::isfinite(out.target[j]));
  out = f->Apply(std::vector<double>{0}, &state);
  EXPECT_TRUE(out.rejected);
  EXPECT_EQ(out.target.size(), 2u);

  EXPECT_THAT(SafetyFilter::Create({.lower = {0}, .upper = {0.01}, .max_velocity = {}},
                                   {.max_velocity = {1}, .max_acceleration = {1}, .max_jerk = {1}})
                  .status()
                  .message(),
              HasSubstr("joint 0"));
  EXPECT_THAT(SafetyFilter::Create({.lower = {0, 0}, .upper = {1}, .max_velocity = {}}, {})
                  .status()
                  .message(),
              HasSubstr("joint_upper"));
  // Another arm than a Panda names its own limits.
  SafetyOptions franka;
  franka.limit_acceleration = true;
  EXPECT_THAT(SafetyFilter::Create({.lower = {0, 0}, .upper = {1, 1}, .max_velocity = {}}, franka)
                  .status()
                  .message(),
              HasSubstr("the Franka Panda's 7 joints; this arm has 2"));
  const JointLimits seven{
      .lower = std::vector<double>(7, -1), .upper = std::vector<double>(7, 1), .max_velocity = {}};
  SafetyOptions two_values;
  two_values.limit_acceleration = true;
  two_values.max_acceleration = {1, 2};
  EXPECT_THAT(SafetyFilter::Create(seven, two_values).status().message(),
              HasSubstr("max_acceleration: 2 values for 7 joints"));
  SafetyOptions negative;
  negative.max_joint_speed = -1;
  EXPECT_THAT(SafetyFilter::Create(seven, negative).status().message(),
              HasSubstr("max_joint_speed"));
}

TEST(SimRobotBridge, ReportsThePandaAndStepsOncePerTargetInLockstep) {
  Bridge bridge({.first_seed = 4});
  EXPECT_EQ(bridge.info.joint_names_size(), kArmJoints);
  EXPECT_TRUE(bridge.info.lockstep());
  EXPECT_TRUE(bridge.info.has_camera());
  absl::StatusOr<v1::RobotState> state = bridge.client->GetState(true, absl::Seconds(5));
  ASSERT_TRUE(state.ok()) << state.status();
  EXPECT_EQ(state->step(), 0u);
  EXPECT_FALSE(state->image().empty());
  EXPECT_EQ(state->image_width(), 0u);  // JPEG, not raw.

  std::vector<double> q(state->joint_positions().begin(), state->joint_positions().end());
  std::unique_ptr<TargetSession> session = bridge.client->OpenSession(absl::Milliseconds(200));
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(session->Write(q, i, false));
  // A stream's messages are taken in order; the state answers after what was sent before it
  // has been applied, so poll until the fifth step shows.
  for (int i = 0; i < 100 && bridge.client->GetState(false, absl::Seconds(1))->step() < 5; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  EXPECT_EQ(bridge.client->GetState(false, absl::Seconds(1))->step(), 5u);
  // A second arm controller at the same time is refused.
  std::unique_ptr<TargetSession> second = bridge.client->OpenSession(absl::Milliseconds(200));
  second->Write(q, 0, false);
  EXPECT_THAT(second->Finish().status().message(), HasSubstr("already open"));
  // A target of the wrong size ends the session with the field named.
  session->Write(std::vector<double>{1, 2}, 5, false);
  absl::StatusOr<v1::StreamTargetsSummary> ended = session->Finish();
  EXPECT_EQ(ended.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(ended.status().message(), HasSubstr("positions"));
}

TEST(SimRobotBridge, TheWatchdogHoldsTheArmWhenTargetsStopInRealTime) {
  Bridge bridge({.realtime = true});
  absl::StatusOr<v1::RobotState> state = bridge.client->GetState(false, absl::Seconds(5));
  ASSERT_TRUE(state.ok());
  std::vector<double> q(state->joint_positions().begin(), state->joint_positions().end());
  q[0] += 0.3;  // Somewhere the arm is not: without the watchdog it would go on tracking it.
  std::unique_ptr<TargetSession> session = bridge.client->OpenSession(absl::Milliseconds(50));
  ASSERT_TRUE(session->Write(q, 0, false));
  std::this_thread::sleep_for(std::chrono::milliseconds(400));
  absl::StatusOr<v1::StreamTargetsSummary> summary = session->Finish();
  ASSERT_TRUE(summary.ok()) << summary.status();
  EXPECT_EQ(summary->targets_received(), 1u);
  EXPECT_GE(summary->watchdog_holds(), 1u);
  // It held where the arm was when the watchdog fired, short of the target.
  const double reached = bridge.client->GetState(false, absl::Seconds(1))->joint_positions(0);
  EXPECT_LT(reached, q[0] - 0.05);
}

class RobotLoopTest : public ::testing::Test {
 protected:
  void SetUp() override {
    server_ = StartPolicy(TinyModel());
    ASSERT_NE(server_, nullptr);
    policy_ = Policy(server_->port());
  }
  std::unique_ptr<server::PolicyServer> server_;
  std::unique_ptr<client::PolicyClient> policy_;
};

TEST_F(RobotLoopTest, DrivesTheSimulatedPandaAndRecordsTheSession) {
  Bridge bridge;
  const diffclone::testing::TempDir temp_dir;
  const std::string& dir = temp_dir.path();
  auto log = SessionLog::Create(dir, /*frames=*/true);
  ASSERT_TRUE(log.ok());
  std::unique_ptr<client::ControlStream> stream = policy_->OpenControl();
  RobotLoopOptions options = Options(absl::Seconds(60));
  std::atomic<bool> stop{false};
  absl::StatusOr<RobotSessionSummary> summary =
      RunLoop(bridge,
              StopAfterChunks(
                  12, [&](const client::Observation& o) { return stream->Send(o); }, &stop),
              options, log->get(), nullptr, &stop);
  ASSERT_TRUE(summary.ok()) << summary.status();
  EXPECT_EQ(summary->end_reason, "stopped");
  EXPECT_GE(summary->chunks, 12);
  EXPECT_EQ(summary->call_failures, 0);
  EXPECT_EQ(stream->streams_opened(), 1);
  // Lockstep: every tick's target reached the arm, in order, within the limits.
  const int64_t steps = bridge.client->GetState(false, absl::Seconds(1))->step();
  EXPECT_EQ(steps, summary->ticks);
  ExpectWithinLimitsAndSpeed(bridge.Applied(), options, /*every_tick=*/true);

  const std::vector<nlohmann::json> lines = ReadLines((*log)->path());
  ASSERT_FALSE(lines.empty());
  int ticks = 0, chunks = 0, states = 0, rate_limited = 0;
  for (const nlohmann::json& line : lines) {
    ticks += line["type"] == "tick";
    chunks += line["type"] == "chunk";
    if (line["type"] == "tick") {
      ASSERT_EQ(line["target"].size(), size_t{kArmJoints});
      // Where the filter changed the target, what it was given is there too.
      const bool changed = line.contains("rate_limited") || line.contains("clamped");
      rate_limited += line.contains("rate_limited");
      ASSERT_EQ(line.contains("proposed"), changed) << line;
      if (changed) {
        ASSERT_EQ(line["proposed"].size(), size_t{kArmJoints});
      }
      // A tick whose GetState missed its deadline (a loaded sanitizer build) has no state.
      if (line.contains("q")) {
        ASSERT_EQ(line["q"].size(), size_t{kArmJoints});
        ++states;
      }
    }
  }
  EXPECT_EQ(ticks, summary->ticks);
  EXPECT_EQ(rate_limited, summary->rate_limited_ticks);
  EXPECT_EQ(ticks - states, summary->state_failures);
  EXPECT_GT(states, 0);
  EXPECT_EQ(chunks, summary->chunks);
  // A frame for every observation sent.
  EXPECT_GE(std::distance(fs::directory_iterator(dir + "/frames"), fs::directory_iterator{}), 12);
  fs::remove_all(dir);
}

TEST_F(RobotLoopTest, ADryRunSendsNoTargets) {
  Bridge bridge;
  const diffclone::testing::TempDir temp_dir;
  const std::string& dir = temp_dir.path();
  auto log = SessionLog::Create(dir, false);
  ASSERT_TRUE(log.ok());
  RobotLoopOptions options = Options(absl::Milliseconds(800));
  options.dry_run = true;
  absl::StatusOr<RobotSessionSummary> summary =
      RunLoop(bridge, ViaAct(policy_.get()), options, log->get());
  ASSERT_TRUE(summary.ok()) << summary.status();
  EXPECT_GT(summary->chunks, 0);
  EXPECT_EQ(bridge.client->GetState(false, absl::Seconds(1))->step(), 0u);  // Never moved.
  int targets = 0;
  for (const nlohmann::json& line : ReadLines((*log)->path())) targets += line.contains("target");
  EXPECT_EQ(targets, summary->ticks);
  fs::remove_all(dir);
}

TEST_F(RobotLoopTest, HoldsWhileTheServerIsDownAndResumesWhenItReturns) {
  // Lockstep: every tick is a step, held ones too, so the episode must outlast however long
  // the restart takes on a loaded machine (2000 steps is 20 s).
  Bridge bridge({.env = {.horizon = 1 << 20}});
  const int port = server_->port();
  std::unique_ptr<client::ControlStream> stream = policy_->OpenControl();
  RobotLoopOptions options = Options(absl::Minutes(10));  // Until `stop`.
  absl::StatusOr<RobotSessionSummary> summary;
  std::atomic<bool> stop{false};
  std::thread robot([&] {
    summary = RunLoop(
        bridge, [&](const client::Observation& o) { return stream->Send(o); }, options, nullptr,
        nullptr, &stop);
  });
  absl::Cleanup stop_robot = [&] {
    stop = true;
    robot.join();
  };
  // Each phase waits on what the arm did, not on the clock, so a loaded machine only makes
  // the phases longer: moving under chunks first...
  auto moved_since = [&](size_t from) {
    const std::vector<std::array<double, kArmJoints>> applied = bridge.Applied();
    for (size_t t = from + 1; t < applied.size(); ++t) {
      if (applied[t] != applied[from]) return true;
    }
    return false;
  };
  ASSERT_TRUE(WaitFor([&] { return bridge.Applied().size() > 20 && moved_since(10); }));
  server_->Drain(absl::Milliseconds(100));  // ...then killed mid-run for 150 ticks...
  server_.reset();
  const size_t down_at = bridge.Applied().size();
  ASSERT_TRUE(WaitFor([&] { return bridge.Applied().size() > down_at + 150; }));
  server_ = StartPolicy(TinyModel(), port);  // ...and back on the same port (once warmed up),
  const size_t up_at = bridge.Applied().size();
  EXPECT_TRUE(WaitFor([&] { return moved_since(up_at); }));  // ...where the arm moves again.
  std::move(stop_robot).Invoke();
  ASSERT_TRUE(summary.ok()) << summary.status();
  EXPECT_GE(summary->server_lost, 1);
  EXPECT_GT(summary->call_failures, 0);
  EXPECT_GT(summary->hold_ticks, 50);
  EXPECT_GT(stream->streams_opened(), 1);

  // The arm held one target through the outage (150 ticks, less the chunk's overrun rows), and
  // moved again after it.
  const std::vector<std::array<double, kArmJoints>> applied = bridge.Applied();
  size_t longest = 0, longest_end = 0;
  for (size_t t = 1, run = 0; t < applied.size(); ++t) {
    run = applied[t] == applied[t - 1] ? run + 1 : 0;
    if (run > longest) std::tie(longest, longest_end) = std::pair{run, t};
  }
  EXPECT_GT(longest, 100u);
  bool moved_after = false;
  for (size_t t = longest_end + 1; t < applied.size(); ++t) {
    moved_after |= applied[t] != applied[longest_end];
  }
  EXPECT_TRUE(moved_after) << "longest hold " << longest << " ending at " << longest_end << " of "
                           << applied.size() << "; chunks " << summary->chunks << ", holds "
                           << summary->hold_ticks << ", failures " << summary->call_failures;
  ExpectWithinLimitsAndSpeed(applied, options);
}

TEST_F(RobotLoopTest, LateChunksRunOnTheOldChunkThenHold) {
  Bridge bridge;
  // Chunks 5 ticks late at 10 Hz: the delay tops up this build's own latency to 500 ms.
  // Asking only when a chunk's 8 rows have run out, the next arrives 5 ticks later, and the
  // loop follows the old chunk's rows past execute_steps (overrun). Anything from 1 to 8 ticks
  // late shows it, so a sanitizer build or a loaded machine, which add to the latency, still
  // do; at 100 Hz they pushed chunks past the 16-row horizon.
  FaultyProxy slow(server_->port(), absl::ZeroDuration(), 0);
  std::vector<double> own;
  std::vector<double> q(kPrePose.begin(), kPrePose.end());
  std::vector<uint8_t> rgb(64 * 48 * 3, 128);
  for (int i = 0; i < 5; ++i) {
    auto chunk =
        slow.policy->Act({.joint_positions = q, .image = client::RgbImageView{64, 48, rgb}});
    ASSERT_TRUE(chunk.ok()) << chunk.status();
    own.push_back(chunk->latency_ms);
  }
  std::sort(own.begin(), own.end());
  slow.service.set_delay(std::max(absl::ZeroDuration(), absl::Milliseconds(5 * 100 - own[2])));
  RobotLoopOptions options = Options(absl::Seconds(120));
  options.rate_hz = 10;
  options.executor.ask_ahead_steps = 0;
  std::atomic<bool> stop{false};
  absl::StatusOr<RobotSessionSummary> summary =
      RunLoop(bridge, StopAfterChunks(6, ViaAct(slow.policy.get()), &stop), options, nullptr,
              nullptr, &stop);
  ASSERT_TRUE(summary.ok()) << summary.status();
  EXPECT_GE(summary->chunks, 6);
  EXPECT_GT(summary->overrun_ticks, 0);
  EXPECT_GT(summary->hold_ticks, 0);
  EXPECT_EQ(summary->call_failures, 0);
  ExpectWithinLimitsAndSpeed(bridge.Applied(), options);
}

TEST_F(RobotLoopTest, AChunkOlderThanItsHorizonIsNeverExecuted) {
  Bridge bridge;
  // 250 ms is 25 ticks, past the 16-tick horizon: every row is for a tick gone by.
  FaultyProxy stale(server_->port(), absl::Milliseconds(250), 0);
  std::atomic<bool> stop{false};
  absl::StatusOr<RobotSessionSummary> summary =
      RunLoop(bridge, StopAfterChunks(3, ViaAct(stale.policy.get()), &stop),
              Options(absl::Seconds(60)), nullptr, nullptr, &stop);
  ASSERT_TRUE(summary.ok()) << summary.status();
  EXPECT_GE(summary->chunks, 3);
  EXPECT_EQ(summary->hold_ticks, summary->ticks);
  const std::vector<std::array<double, kArmJoints>> applied = bridge.Applied();
  ASSERT_FALSE(applied.empty());
  for (const auto& q : applied) ASSERT_EQ(q, applied.front());  // It never moved.
}

TEST_F(RobotLoopTest, TargetsBeyondTheLimitsAreClampedAndRateLimited) {
  Bridge bridge;
  FaultyProxy wild(server_->port(), absl::ZeroDuration(), 5.0f);  // 5 rad off: every joint.
  // 20 Hz: a chunk's 16 rows span 800 ms, so a loaded machine's latency still leaves rows to
  // run (at 100 Hz, past 160 ms every chunk is stale and nothing reaches the filter).
  RobotLoopOptions options = Options(absl::Seconds(60));
  options.rate_hz = 20;
  std::atomic<bool> stop{false};
  absl::StatusOr<RobotSessionSummary> summary =
      RunLoop(bridge, StopAfterChunks(4, ViaAct(wild.policy.get()), &stop), options, nullptr,
              nullptr, &stop);
  ASSERT_TRUE(summary.ok()) << summary.status();
  EXPECT_GE(summary->chunks, 4);
  EXPECT_GT(summary->clamped_ticks, 0);
  EXPECT_GT(summary->rate_limited_ticks, 0);
  // What the arm was given, read from the simulation itself.
  ExpectWithinLimitsAndSpeed(bridge.Applied(), options);
}

TEST_F(RobotLoopTest, FramesThatDoNotDecodeAreSkipped) {
  Bridge bridge({.corrupt_every_nth_frame = 2});
  RobotLoopOptions options = Options(absl::Seconds(60));
  std::atomic<bool> stop{false};
  absl::StatusOr<RobotSessionSummary> summary = RunLoop(
      bridge, StopAfterChunks(8, ViaAct(policy_.get()), &stop), options, nullptr, nullptr, &stop);
  ASSERT_TRUE(summary.ok()) << summary.status();
  EXPECT_GT(summary->bad_frames, 3);  // Every second frame, between the 8 that were sent.
  EXPECT_GT(summary->chunks, 3);
  EXPECT_EQ(summary->call_failures, 0);  // Bad frames never reach the server.
}

// A driver that hangs while the bridge keeps serving its last reading: the state stops
// advancing, which counts as no state, and the session ends after bridge_timeout.
TEST_F(RobotLoopTest, AStateThatStopsAdvancingEndsTheSession) {
  Bridge bridge({.freeze_state_at_step = 30});
  RobotLoopOptions options = Options(absl::Seconds(20));
  const absl::Time start = absl::Now();
  absl::StatusOr<RobotSessionSummary> summary = RunLoop(bridge, ViaAct(policy_.get()), options);
  EXPECT_EQ(summary.status().code(), absl::StatusCode::kUnavailable) << summary.status();
  EXPECT_THAT(summary.status().message(), HasSubstr("the state has not advanced for"));
  EXPECT_THAT(summary.status().message(), HasSubstr("step 30"));
  // About 0.3 s to step 30, then the 1 s bridge_timeout; far below the 20 s session.
  EXPECT_LT(absl::Now() - start, absl::Seconds(10));
}

TEST_F(RobotLoopTest, AStalledLoopIsStoppedByTheWatchdog) {
  Bridge bridge;
  std::atomic<int> frames{0};
  // A camera whose read hangs on its tenth frame.
  FrameGrabber hanging = [&]() -> absl::StatusOr<camera::RgbFrame> {
    if (++frames == 10) std::this_thread::sleep_for(std::chrono::milliseconds(1500));
    camera::RgbFrame f{.width = 32, .height = 24, .rgb = std::vector<uint8_t>(32 * 24 * 3, 90)};
    return f;
  };
  RobotLoopOptions options = Options(absl::Seconds(10));
  options.watchdog = absl::Milliseconds(300);
  absl::StatusOr<RobotSessionSummary> summary =
      RunLoop(bridge, ViaAct(policy_.get()), options, nullptr, hanging);
  EXPECT_EQ(summary.status().code(), absl::StatusCode::kAborted);
  EXPECT_THAT(summary.status().message(), HasSubstr("watchdog"));
}

TEST_F(RobotLoopTest, OptionsAndRobotsThatDoNotFitAreRefused) {
  Bridge bridge;
  RobotLoopOptions options;
  options.rate_hz = 0;
  EXPECT_THAT(RunLoop(bridge, ViaAct(policy_.get()), options).status().message(),
              HasSubstr("rate_hz"));
  options = RobotLoopOptions{};
  options.watchdog = absl::Milliseconds(5);
  EXPECT_THAT(RunLoop(bridge, ViaAct(policy_.get()), options).status().message(),
              HasSubstr("watchdog"));
  options = RobotLoopOptions{};
  options.state_stall = absl::ZeroDuration();
  EXPECT_THAT(RunLoop(bridge, ViaAct(policy_.get()), options).status().message(),
              HasSubstr("state_stall"));
  v1::RobotInfo no_camera = bridge.info;
  no_camera.set_has_camera(false);
  EXPECT_THAT(
      RobotLoop::Create(bridge.client.get(), no_camera, ViaAct(policy_.get()), nullptr, nullptr, {})
          .status()
          .message(),
      HasSubstr("camera"));
}

// The program, as docs/hardware.md runs it.
std::string RobotBinary() { return diffclone::testing::BinaryPath("client/robot/diffclone_robot"); }
std::string SimBinary() { return diffclone::testing::BinaryPath("sim_client/diffclone_sim"); }

// The harness's RunProgram as (exit code, output), for std::tie.
std::pair<int, std::string> RunCommand(const std::string& command) {
  diffclone::testing::ProgramResult result = diffclone::testing::RunProgram(command);
  return {result.exit_code, std::move(result.output)};
}

// The "done when": diffclone_robot pours with the simulated Panda through the server,
// in real time at 100 Hz, with the shipped model. Two episodes; the model pours every one of
// 25 in the evaluation (docs/results.md), so the bound only catches a real regression.
TEST(RobotPourFull, DiffcloneRobotPoursTheSimulatedPandaWithTheShippedModel) {
  ASSERT_TRUE(fs::exists(PourModel())) << PourModel();
  std::unique_ptr<server::PolicyServer> server = StartPolicy(PourModel());
  ASSERT_NE(server, nullptr);
  Bridge bridge({.first_seed = 0, .episodes = 2});
  const diffclone::testing::TempDir temp_dir;
  const std::string& dir = temp_dir.path();
  auto [rc, out] =
      RunCommand(absl::StrCat(RobotBinary(), " run --server 127.0.0.1:", server->port(),
                              " --bridge 127.0.0.1:", bridge.port, " --sessions 2 --policy_seed 0",
                              " --record_dir ", dir, "/sessions"));
  ASSERT_EQ(rc, 0) << out;
  std::printf("%s", out.c_str());
  // Real time is the machine's to give. Past half a chunk's horizon of round trip (80 ms of
  // 160; an idle machine gives 23-30 ms, docs/results.md), chunks come too late to run and the
  // loop holds the arm, as it must: whether the policy pours cannot be judged then, so the
  // test says so and is skipped (ctest shows it as skipped, not passed).
  double slowest_p50 = 0;
  for (absl::string_view line : absl::StrSplit(out, '\n')) {
    const size_t at = line.find("latency p50 ");
    if (at == absl::string_view::npos) continue;
    const absl::string_view number = line.substr(at + 12);
    double p50 = 0;
    if (absl::SimpleAtod(number.substr(0, number.find(' ')), &p50)) {
      slowest_p50 = std::max(slowest_p50, p50);
    }
  }
  if (slowest_p50 > 80) {
    GTEST_SKIP() << "the machine is too loaded for real time: chunk round trip p50 " << slowest_p50
                 << " ms against a 160 ms horizon";
  }
  EXPECT_THAT(out, HasSubstr("session 0: bridge: simulated episode 0 (seed 0) over"));
  EXPECT_THAT(out, HasSubstr("session 1: bridge: simulated episode 1 (seed 1) over"));
  const std::vector<sim::SimEpisode> episodes = bridge.sim->finished_episodes();
  ASSERT_EQ(episodes.size(), 2u);
  double total = 0;
  int poured = 0;
  for (const sim::SimEpisode& e : episodes) {
    total += e.reward;
    poured += e.reward > 0;
  }
  EXPECT_EQ(poured, 2);
  EXPECT_GE(total / 2, 50);
  // Both sessions were recorded.
  int sessions = 0;
  for (const auto& entry : fs::directory_iterator(dir + "/sessions")) {
    sessions += fs::exists(entry.path() / "session.jsonl");
  }
  EXPECT_EQ(sessions, 2);
  fs::remove_all(dir);
}

// Replayed on held-out expert demonstrations, the shipped model's chunks follow the recorded
// actions: measured MAE 0.033 rad over the executed rows with its default DDIM-10 (0.014 with
// DDPM-50), against 0.1 here.
TEST(RobotPourFull, ReplayOfExpertDemonstrationsMatchesTheRecordedActions) {
  std::unique_ptr<server::PolicyServer> server = StartPolicy(PourModel());
  ASSERT_NE(server, nullptr);
  const diffclone::testing::TempDir temp_dir;
  const std::string& dir = temp_dir.path();
  auto [rc, out] =
      RunCommand(absl::StrCat(SimBinary(), " record --episodes 1 --seed 5000",
                              " --frame_every 20 --backend osmesa --out ", dir, "/demos"));
  ASSERT_EQ(rc, 0) << out;
  std::tie(rc, out) = RunCommand(
      absl::StrCat(RobotBinary(), " replay --server 127.0.0.1:", server->port(), " --dataset ", dir,
                   "/demos --every 1 --policy_seed 0 --json ", dir, "/replay.json"));
  ASSERT_EQ(rc, 0) << out;
  std::printf("%s", out.c_str());
  const nlohmann::json report =
      nlohmann::json::parse(diffclone::testing::ReadFile(dir + "/replay.json"));
  EXPECT_GT(report["frames"].get<int>(), 25);
  EXPECT_LT(report["mae_executed"].get<double>(), 0.1);
  fs::remove_all(dir);
}

TEST_F(RobotLoopTest, ReplayReportsTheActionErrorOfARecordedDataset) {
  const diffclone::testing::TempDir temp_dir;
  const std::string& dir = temp_dir.path();
  auto [rc, out] = RunCommand(absl::StrCat(SimBinary(), " record --episodes 1 --seed 7",
                                           " --horizon 120 --frame_every 10 --backend osmesa",
                                           " --out ", dir, "/demos"));
  ASSERT_EQ(rc, 0) << out;
  std::tie(rc, out) =
      RunCommand(absl::StrCat(RobotBinary(), " replay --server 127.0.0.1:", server_->port(),
                              " --dataset ", dir, "/demos --every 2 --json ", dir, "/replay.json"));
  ASSERT_EQ(rc, 0) << out;
  EXPECT_THAT(out, HasSubstr("replayed 6 frames of 1 trajectories"));
  const nlohmann::json report =
      nlohmann::json::parse(diffclone::testing::ReadFile(dir + "/replay.json"));
  EXPECT_EQ(report["frames"], 6);
  EXPECT_EQ(report["mae_per_joint"].size(), size_t{kArmJoints});
  EXPECT_EQ(report["mae_per_row"].size(), 16u);
  EXPECT_GT(report["mae"].get<double>(), 0);  // A random model is far from the expert.
  fs::remove_all(dir);
}

// TOTO's format: the pickle, converted to the simulation's layout (its frames copied from the
// paths it names relative to itself), replays; the pickle itself is refused with the command that
// converts it.
TEST_F(RobotLoopTest, ReplayReadsConvertedTotoPickles) {
  const diffclone::testing::TempDir temp_dir;
  const std::string& dir = temp_dir.path();
  const std::string pickle = absl::StrCat(DIFFCLONE_SOURCE_DIR, "/tests/data/toto/toto_replay.pkl");
  auto [rc, out] = RunCommand(absl::StrCat(DIFFCLONE_PYTHON, " ", DIFFCLONE_SOURCE_DIR,
                                           "/model/python/train/toto_to_sim.py ", pickle, " --out ",
                                           dir, "/converted"));
  ASSERT_EQ(rc, 0) << out;
  std::tie(rc, out) =
      RunCommand(absl::StrCat(RobotBinary(), " replay --server 127.0.0.1:", server_->port(),
                              " --dataset ", dir, "/converted --every 3"));
  ASSERT_EQ(rc, 0) << out;
  EXPECT_THAT(out, HasSubstr("replayed 4 frames of 1 trajectories"));
  EXPECT_THAT(out, HasSubstr("diffclone-sim"));
  std::tie(rc, out) = RunCommand(absl::StrCat(
      RobotBinary(), " replay --server 127.0.0.1:", server_->port(), " --dataset ", pickle));
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("model/python/train/toto_to_sim.py " + pickle));
  fs::remove_all(dir);
}

// The camera as its own source (here a folder of photos, played at 20 fps), not the bridge's,
// resized on the client before it is sent.
TEST_F(RobotLoopTest, TheProgramRunsWithACameraOfItsOwn) {
  Bridge bridge;
  const diffclone::testing::TempDir temp_dir;
  const std::string& dir = temp_dir.path();
  auto [rc, out] = RunCommand(
      absl::StrCat(RobotBinary(), " run --server 127.0.0.1:", server_->port(),
                   " --bridge 127.0.0.1:", bridge.port, " --camera ", DIFFCLONE_SOURCE_DIR,
                   "/tests/data/photos --camera_fps 20 --image_short_side 96 --duration 1500ms",
                   " --scheduler ddim --steps 4 --record_dir ", dir, "/sessions"));
  ASSERT_EQ(rc, 0) << out;
  EXPECT_THAT(out, HasSubstr("session 0: ran for 1.5s"));
  // (How many ticks and chunks fit in 1.5 s is the machine's load: some of each is the
  // behaviour.)
  EXPECT_GT(bridge.client->GetState(false, absl::Seconds(1))->step(), 0u);
  int summaries = 0;
  for (const auto& entry : fs::directory_iterator(dir + "/sessions")) {
    for (const nlohmann::json& line : ReadLines((entry.path() / "session.jsonl").string())) {
      if (line["type"] != "summary") continue;
      ++summaries;
      EXPECT_GT(line["chunks"].get<int>(), 0) << line;
      EXPECT_LE(line["bad_frames"].get<int>(), line["chunks"].get<int>() / 4) << line;
    }
  }
  EXPECT_EQ(summaries, 1);
  fs::remove_all(dir);
}

TEST(DiffcloneRobot, BadCommandLinesSayWhatIsWrong) {
  auto [rc, out] = RunCommand(RobotBinary());
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("run or replay"));
  std::tie(rc, out) = RunCommand(absl::StrCat(RobotBinary(), " fly"));
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("unknown command 'fly'"));
  std::tie(rc, out) = RunCommand(absl::StrCat(RobotBinary(), " replay"));
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("--dataset"));
  std::tie(rc, out) =
      RunCommand(absl::StrCat(RobotBinary(), " run --server 127.0.0.1:1 --wait_for_server 200ms"));
  EXPECT_NE(rc, 0);
  EXPECT_THAT(out, HasSubstr("127.0.0.1:1"));
  std::tie(rc, out) = RunCommand(absl::StrCat(RobotBinary(), " --help"));
  EXPECT_THAT(out, HasSubstr("--rate_hz"));
  EXPECT_THAT(out, HasSubstr("--dry_run"));
}

}  // namespace
}  // namespace diffclone::robot
