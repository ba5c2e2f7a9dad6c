// The pouring environment on real MuJoCo: determinism, physics sanity, the reward.
#include "sim_client/pour_env.h"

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
