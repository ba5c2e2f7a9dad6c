// The pouring environment on real MuJoCo: determinism, physics sanity, the reward.
#include "sim_client/pour_env.h"
#include "sim_client/renderer.h"

#include <cmath>
#include <vector>

#include <gtest/gtest.h>

namespace diffclone::sim {
namespace {

std::unique_ptr<PourEnv> MakeEnv(PourEnvOptions options = {}) {
  absl::StatusOr<std::unique_ptr<PourEnv>> env = PourEnv::Create(options);
  EXPECT_TRUE(env.ok()) << env.status();
  return env.ok() ? *std::move(env) : nullptr;
}

std::vector<double> State(PourEnv& env) {
  const mjModel* m = env.model();
  std::vector<double> s(env.data()->qpos, env.data()->qpos + m->nq);
  s.insert(s.end(), env.data()->qvel, env.data()->qvel + m->nv);
  return s;
}

// A wavy target around the start pose: exercises every joint.
std::array<double, kArmJoints> Wave(const PourObservation& start, int t) {
  std::array<double, kArmJoints> q = start.joint_positions;
  for (int j = 0; j < kArmJoints; ++j) q[j] += 0.2 * std::sin(0.05 * t + j);
  return q;
}

TEST(PourEnv, ResetIsRandomizedWithinTheSpec) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  for (uint64_t seed = 0; seed < 20; ++seed) {
    const PourObservation obs = env->Reset(seed);
    for (int j = 0; j < kArmJoints; ++j) {
      EXPECT_GE(obs.joint_positions[j], kJointLower[j]);
      EXPECT_LE(obs.joint_positions[j], kJointUpper[j]);
      EXPECT_LE(std::abs(obs.joint_positions[j] - kPrePourPose[j]), 0.3 + 1e-12);
    }
    const auto tank = env->tank_position();
    EXPECT_GE(tank[0], 0.3);
    EXPECT_LE(tank[0], 0.5);
    EXPECT_GE(tank[1], -0.25);
    EXPECT_LE(tank[1], 0.25);
    EXPECT_EQ(env->ParticlesInMug(), kParticles) << "seed " << seed;
    EXPECT_EQ(env->ParticlesInTank(), 0);
    // Upright up to the reset noise (about 30 degrees at most).
    EXPECT_GT(env->mug_axis()[2], 0.8) << "seed " << seed;
  }
}

TEST(PourEnv, SameSeedAndActionsGiveTheSameTrajectory) {
  auto a = MakeEnv(), b = MakeEnv();
  ASSERT_NE(a, nullptr);
  const PourObservation start_a = a->Reset(7), start_b = b->Reset(7);
  ASSERT_EQ(start_a.joint_positions, start_b.joint_positions);
  for (int t = 0; t < 150; ++t) {
    const auto q = Wave(start_a, t);
    ASSERT_TRUE(a->Step(q).ok());
    ASSERT_TRUE(b->Step(q).ok());
  }
  EXPECT_EQ(State(*a), State(*b));  // Bit for bit.
  // Another seed starts elsewhere.
  const PourObservation other = b->Reset(8);
  EXPECT_NE(other.joint_positions, start_a.joint_positions);
  // And a reset to the first seed replays it exactly.
  a->Reset(7);
  b->Reset(7);
  EXPECT_EQ(State(*a), State(*b));
}

TEST(PourEnv, ParticlesStayInTheUprightMugWhileTheArmHolds) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  for (uint64_t seed : {0, 1, 2}) {
    const PourObservation start = env->Reset(seed);
    const auto mug_before = env->mug_position();
    for (int t = 0; t < 300; ++t) ASSERT_TRUE(env->Step(start.joint_positions).ok());
    EXPECT_EQ(env->ParticlesInMug(), kParticles) << "seed " << seed;
    EXPECT_EQ(env->Reward(), 0);
    // The servos (with gravity compensation) hold the pose to within a few mm.
    const auto mug_after = env->mug_position();
    for (int k = 0; k < 3; ++k) EXPECT_NEAR(mug_after[k], mug_before[k], 0.005) << k;
  }
}

TEST(PourEnv, TiltingTheMugPoursTheParticlesOut) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  const PourObservation start = env->Reset(0);
  std::array<double, kArmJoints> q = start.joint_positions;
  q[2] -= 1.5;  // Joint 3 swings the flange axis from up to below horizontal.
  for (int t = 0; t < 200; ++t) ASSERT_TRUE(env->Step(q).ok());
  EXPECT_LT(env->mug_axis()[2], 0.0) << "the opening points down";
  EXPECT_LT(env->ParticlesInMug(), kParticles / 2);
}

TEST(PourEnv, RewardCountsParticlesInTheTank) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  env->Reset(3);
  const auto tank = env->tank_position();
  for (int i = 0; i < 5; ++i) {
    env->PlaceParticle(i, {tank[0] - 0.04 + 0.02 * i, tank[1], 0.535});
  }
  // Just outside the walls, and above the rim: not in the tank.
  env->PlaceParticle(5, {tank[0] + 0.09, tank[1], 0.535});
  env->PlaceParticle(6, {tank[0], tank[1], 0.62});
  mj_forward(env->model(), env->data());
  EXPECT_EQ(env->ParticlesInTank(), 5);
  EXPECT_DOUBLE_EQ(env->Reward(), 100.0 * 5 / 12);
  // All twelve in: reward 100 ends the episode.
  for (int i = 0; i < kParticles; ++i) {
    env->PlaceParticle(i,
                       {tank[0] - 0.03 + 0.02 * (i % 4), tank[1] - 0.02 + 0.02 * (i / 4), 0.536});
  }
  mj_forward(env->model(), env->data());
  absl::StatusOr<PourStep> step = env->Step(env->Reset(3).joint_positions);
  ASSERT_TRUE(step.ok());
  EXPECT_FALSE(step->done) << "Reset put them back in the mug";
  for (int i = 0; i < kParticles; ++i) {
    env->PlaceParticle(i,
                       {tank[0] - 0.03 + 0.02 * (i % 4), tank[1] - 0.02 + 0.02 * (i / 4), 0.536});
  }
  mj_forward(env->model(), env->data());
  step = env->Step(step->observation.joint_positions);
  ASSERT_TRUE(step.ok());
  EXPECT_DOUBLE_EQ(step->reward, 100);
  EXPECT_TRUE(step->done);
  EXPECT_EQ(env->Step(step->observation.joint_positions).status().code(),
            absl::StatusCode::kFailedPrecondition);
}

// Particles still in the mug never count, even when the mug is inside the tank's walls.
TEST(PourEnv, ParticlesInTheMugDoNotCountInTheTank) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  env->Reset(0);
  mjModel* m = const_cast<mjModel*>(env->model());
  const int tank = mj_name2id(m, mjOBJ_BODY, "tank");
  const auto mug = env->mug_position();
  for (int k = 0; k < 3; ++k) m->body_pos[3 * tank + k] = mug[k];  // The tank around the mug.
  mj_forward(m, env->data());
  EXPECT_EQ(env->ParticlesInMug(), kParticles);
  EXPECT_EQ(env->ParticlesInTank(), 0);
  // A particle taken out of the mug but still within the walls counts.
  env->PlaceParticle(0, {mug[0] + 0.055, mug[1], mug[2]});
  mj_forward(m, env->data());
  EXPECT_EQ(env->ParticlesInTank(), 1);
}

TEST(PourEnv, HorizonEndsTheEpisode) {
  PourEnvOptions options;
  options.horizon = 30;
  auto env = MakeEnv(options);
  ASSERT_NE(env, nullptr);
  const PourObservation start = env->Reset(1);
  for (int t = 0; t < 29; ++t) {
    absl::StatusOr<PourStep> step = env->Step(start.joint_positions);
    ASSERT_TRUE(step.ok());
    ASSERT_FALSE(step->done) << t;
  }
  absl::StatusOr<PourStep> last = env->Step(start.joint_positions);
  ASSERT_TRUE(last.ok());
  EXPECT_TRUE(last->done);
  EXPECT_EQ(env->steps(), 30);
}

TEST(PourEnv, BadActionsAndScenesAreErrors) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  env->Reset(0);
  const std::vector<double> six(6, 0.0);
  EXPECT_EQ(env->Step(six).status().code(), absl::StatusCode::kInvalidArgument);
  std::vector<double> nan(7, 0.0);
  nan[3] = std::nan("");
  EXPECT_NE(env->Step(nan).status().message().find("joint_targets[3]"), std::string::npos);
  // Far outside the limits: clamped, not an error, and the arm stays within them.
  const std::vector<double> far(7, 100.0);
  for (int t = 0; t < 50; ++t) ASSERT_TRUE(env->Step(far).ok());
  for (int j = 0; j < kArmJoints; ++j) EXPECT_LE(env->data()->ctrl[j], kJointUpper[j]);

  absl::StatusOr<std::unique_ptr<PourEnv>> missing =
      PourEnv::Create(PourEnvOptions{.scene = "/nonexistent/pour.xml"});
  ASSERT_FALSE(missing.ok());
  EXPECT_NE(missing.status().message().find("/nonexistent/pour.xml"), std::string::npos);
}

}  // namespace
}  // namespace diffclone::sim

namespace diffclone::sim {
namespace {

// Pixels that look like the tank's green walls, and their mean column.
struct GreenBlob {
  int count = 0;
  double mean_x = 0;
};
GreenBlob FindGreen(const Frame& f) {
  GreenBlob blob;
  for (int y = 0; y < f.height; ++y) {
    for (int x = 0; x < f.width; ++x) {
      const uint8_t* p = f.rgb.data() + (size_t(y) * f.width + x) * 3;
      if (p[1] > p[0] + 40 && p[1] > p[2] + 40) {
        ++blob.count;
        blob.mean_x += x;
      }
    }
  }
  if (blob.count > 0) blob.mean_x /= blob.count;
  return blob;
}

// Renders with `backend` and checks what the camera sees; returns the number of failed checks
// (printed), so it can run in a child process: MuJoCo's GL loader binds one backend per
// process. The children leave with _Exit: the GL drivers' own allocations are not ours for
// LeakSanitizer to judge.
int CheckTankIsRendered(RenderBackend backend) {
  int failures = 0;
  auto check = [&](bool ok, const std::string& what) {
    if (!ok) {
      std::fprintf(stderr, "check failed: %s\n", what.c_str());
      ++failures;
    }
  };
  auto env = PourEnv::Create();
  if (!env.ok()) return 100;
  absl::StatusOr<std::unique_ptr<OffscreenRenderer>> renderer =
      OffscreenRenderer::Create((*env)->model(), 320, 240, backend);
  if (!renderer.ok()) {
    std::fprintf(stderr, "%s\n", std::string(renderer.status().message()).c_str());
    return 100;
  }
  mjModel* m = const_cast<mjModel*>((*env)->model());
  const int tank = mj_name2id(m, mjOBJ_BODY, "tank");
  auto render_tank_at = [&](double x, double y) {
    (*env)->Reset(0);
    m->body_pos[3 * tank + 0] = x;
    m->body_pos[3 * tank + 1] = y;
    mj_forward(m, (*env)->data());
    absl::StatusOr<Frame> frame = (*renderer)->Render((*env)->data(), "newerview");
    check(frame.ok() && frame->rgb.size() == 320u * 240 * 3, "a 320x240 frame");
    return frame.ok() ? FindGreen(*frame) : GreenBlob{};
  };
  const GreenBlob near_left = render_tank_at(0.3, -0.2);
  const GreenBlob far_left = render_tank_at(0.3, 0.2);
  const GreenBlob near_right = render_tank_at(0.5, -0.2);
  check(near_left.count > 100 && far_left.count > 100, "the tank is visible");
  // The camera looks along world y: farther away the tank looks smaller; along world x it
  // moves right in the image.
  check(far_left.count < near_left.count, "a farther tank looks smaller");
  check(near_right.mean_x > near_left.mean_x + 5, "the tank moves right with world x");
  check(!(*renderer)->Render((*env)->data(), "no_such_camera").ok(), "unknown camera refused");
  return failures;
}

TEST(PourRender, EglFrameShowsTheTankWhereItIs) {
  EXPECT_EXIT(std::_Exit(CheckTankIsRendered(RenderBackend::kEgl)), ::testing::ExitedWithCode(0),
              "");
}

TEST(PourRender, OneBackendPerProcess) {
  auto other_after_first = [] {
    auto env = PourEnv::Create();
    if (!env.ok()) std::_Exit(2);
    auto first = OffscreenRenderer::Create((*env)->model(), 64, 48, RenderBackend::kOsmesa);
    if (!first.ok()) std::_Exit(3);
    auto second = OffscreenRenderer::Create((*env)->model(), 64, 48, RenderBackend::kEgl);
    auto same = OffscreenRenderer::Create((*env)->model(), 64, 48, RenderBackend::kAuto);
    const bool ok = second.status().code() == absl::StatusCode::kFailedPrecondition && same.ok() &&
                    std::string((*same)->backend_name()) == "osmesa";
    std::_Exit(ok ? 0 : 1);
  };
  EXPECT_EXIT(other_after_first(), ::testing::ExitedWithCode(0), "");
}

TEST(PourRender, OsmesaFrameShowsTheTankWhereItIs) {
  EXPECT_EXIT(std::_Exit(CheckTankIsRendered(RenderBackend::kOsmesa)), ::testing::ExitedWithCode(0),
              "");
}

}  // namespace
}  // namespace diffclone::sim
