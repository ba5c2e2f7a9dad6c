#include "sim_client/pour_env.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <mutex>
#include <random>
#include <system_error>

#include "absl/strings/str_cat.h"

namespace diffclone::sim {
namespace {

constexpr double kParticleRadius = 0.01;
// Reset noise per joint (rad), as the original environment draws it; joint 7 stays.
constexpr std::array<double, kArmJoints> kResetNoise = {0.18, 0.2, 0.3, 0.15, 0.25, 0.25, 0.0};

// MuJoCo's default error handler waits for Enter and writes MUJOCO_LOG.TXT; a server-side
// client must fail loudly instead.
void InstallHandlers() {
  static std::once_flag once;
  std::call_once(once, [] {
    mju_user_error = [](const char* message) {
      std::fprintf(stderr, "MuJoCo error: %s\n", message);
      std::abort();
    };
    mju_user_warning = [](const char* message) {
      std::fprintf(stderr, "MuJoCo warning: %s\n", message);
    };
  });
}

// Uniform in [0, 1) from 53 random bits: the same on every standard library.
double Uniform(std::mt19937_64& rng) { return double(rng() >> 11) * 0x1.0p-53; }

}  // namespace

std::string DefaultScenePath() {
  const std::string built = std::string(DIFFCLONE_SIM_ASSETS) + "/pour.xml";
  std::error_code error;
  if (std::filesystem::exists(built, error)) return built;
  // An installed program (cmake/install.cmake, the container image) has no source tree: its
  // scene sits in PREFIX/share/diffclone/sim next to PREFIX/bin.
  const std::filesystem::path exe = std::filesystem::read_symlink("/proc/self/exe", error);
  if (!error) {
    const std::filesystem::path installed =
        exe.parent_path().parent_path() / "share" / "diffclone" / "sim" / "pour.xml";
    if (std::filesystem::exists(installed, error)) return installed.string();
  }
  return built;  // Missing: the load names it.
}

absl::StatusOr<std::unique_ptr<PourEnv>> PourEnv::Create(const PourEnvOptions& options) {
  InstallHandlers();
  auto env = std::unique_ptr<PourEnv>(new PourEnv());
  env->options_ = options;
  if (env->options_.scene.empty()) env->options_.scene = DefaultScenePath();
  const std::string& path = env->options_.scene;
  if (options.horizon < 1) return absl::InvalidArgumentError("horizon must be >= 1");
  if (!(options.control_hz > 0)) return absl::InvalidArgumentError("control_hz must be > 0");

  char error[1000] = "";
  env->model_ = mj_loadXML(path.c_str(), nullptr, error, sizeof(error));
  if (env->model_ == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", error));
  }
  const mjModel* m = env->model_;
  auto id = [&](mjtObj type, const std::string& name) { return mj_name2id(m, type, name.c_str()); };
  auto missing = [&](const char* what, const std::string& name) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": no ", what, " named '", name, "'"));
  };
  for (int j = 0; j < kArmJoints; ++j) {
    const std::string joint = absl::StrCat("joint", j + 1);
    const int jid = id(mjOBJ_JOINT, joint);
    if (jid < 0) return missing("joint", joint);
    env->arm_qpos_[j] = m->jnt_qposadr[jid];
    env->arm_dof_[j] = m->jnt_dofadr[jid];
    const std::string actuator = absl::StrCat("act", j + 1);
    const int aid = id(mjOBJ_ACTUATOR, actuator);
    if (aid < 0) return missing("actuator", actuator);
    if (aid != j || m->actuator_trnid[2 * aid] != jid) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ": actuator ", j, " must be '", actuator, "' driving ", joint));
    }
  }
  env->tank_body_ = id(mjOBJ_BODY, "tank");
  if (env->tank_body_ < 0) return missing("body", "tank");
  env->mug_body_ = id(mjOBJ_BODY, "mug");
  if (env->mug_body_ < 0) return missing("body", "mug");
  for (int i = 0; i < kParticles; ++i) {
    const std::string body = absl::StrCat("particle", i);
    const int bid = id(mjOBJ_BODY, body);
    if (bid < 0 || m->body_jntnum[bid] != 1 || m->jnt_type[m->body_jntadr[bid]] != mjJNT_FREE) {
      return missing("free body", body);
    }
    env->particle_body_[i] = bid;
    env->particle_qpos_[i] = m->jnt_qposadr[m->body_jntadr[bid]];
  }
  const double substeps = 1.0 / (options.control_hz * m->opt.timestep);
  env->substeps_ = static_cast<int>(std::lround(substeps));
  if (env->substeps_ < 1 || std::abs(substeps - env->substeps_) > 1e-6) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": timestep ", m->opt.timestep,
                                                   " does not divide the control period 1/",
                                                   options.control_hz, " s"));
  }
  env->data_ = mj_makeData(m);
  env->Reset(0);
  return env;
}

PourEnv::~PourEnv() {
  if (data_ != nullptr) mj_deleteData(data_);
  if (model_ != nullptr) mj_deleteModel(model_);
}

PourObservation PourEnv::Reset(uint64_t seed) {
  std::mt19937_64 rng(seed);
  mj_resetData(model_, data_);
  for (int j = 0; j < kArmJoints; ++j) {
    const double q = kPrePourPose[j] + (2 * Uniform(rng) - 1) * kResetNoise[j];
    data_->qpos[arm_qpos_[j]] = std::clamp(q, kJointLower[j], kJointUpper[j]);
    data_->ctrl[j] = data_->qpos[arm_qpos_[j]];
  }
  model_->body_pos[3 * tank_body_ + 0] = 0.3 + 0.2 * Uniform(rng);
  model_->body_pos[3 * tank_body_ + 1] = -0.25 + 0.5 * Uniform(rng);
  mj_forward(model_, data_);
  // Particles in a 2 x 2 x 3 stack on the mug's floor, 2 mm apart.
  const mjtNum* mug_pos = data_->xpos + 3 * mug_body_;
  const mjtNum* mug_rot = data_->xmat + 9 * mug_body_;
  constexpr double kPitch = 2 * kParticleRadius + 0.002;
  for (int i = 0; i < kParticles; ++i) {
    const double local[3] = {(i % 2 == 0 ? -0.5 : 0.5) * kPitch,
                             ((i / 2) % 2 == 0 ? -0.5 : 0.5) * kPitch,
                             kMugFloor + kParticleRadius + 0.001 + (i / 4) * kPitch};
    std::array<double, 3> world;
    for (int r = 0; r < 3; ++r) {
      world[r] = mug_pos[r] + mug_rot[3 * r] * local[0] + mug_rot[3 * r + 1] * local[1] +
                 mug_rot[3 * r + 2] * local[2];
    }
    PlaceParticle(i, world);
  }
  mj_forward(model_, data_);
  steps_ = 0;
  done_ = false;
  return Observe();
}

PourObservation PourEnv::Observe() const {
  PourObservation obs;
  for (int j = 0; j < kArmJoints; ++j) obs.joint_positions[j] = data_->qpos[arm_qpos_[j]];
  return obs;
}

void PourEnv::PlaceParticle(int i, const std::array<double, 3>& position) {
  mjtNum* q = data_->qpos + particle_qpos_[i];
  q[0] = position[0];
  q[1] = position[1];
  q[2] = position[2];
  q[3] = 1;
  q[4] = q[5] = q[6] = 0;
  const int dof = model_->jnt_dofadr[model_->body_jntadr[particle_body_[i]]];
  for (int k = 0; k < 6; ++k) data_->qvel[dof + k] = 0;
}

absl::StatusOr<PourStep> PourEnv::Step(std::span<const double> joint_targets) {
  if (joint_targets.size() != kArmJoints) {
    return absl::InvalidArgumentError(
        absl::StrCat("joint_targets: got ", joint_targets.size(), " values, the Panda has 7"));
  }
  for (int j = 0; j < kArmJoints; ++j) {
    if (!std::isfinite(joint_targets[j])) {
      return absl::InvalidArgumentError(absl::StrCat("joint_targets[", j, "] is not finite"));
    }
  }
  if (done_) return absl::FailedPreconditionError("the episode is done; call Reset");
  for (int j = 0; j < kArmJoints; ++j) {
    data_->ctrl[j] = std::clamp(joint_targets[j], kJointLower[j], kJointUpper[j]);
  }
  for (int s = 0; s < substeps_; ++s) {
    // The Panda's own controller compensates gravity and Coriolis forces; without it the
    // position servos would sag under the arm's weight.
    for (int j = 0; j < kArmJoints; ++j) {
      data_->qfrc_applied[arm_dof_[j]] = data_->qfrc_bias[arm_dof_[j]];
    }
    mj_step(model_, data_);
  }
  ++steps_;
  PourStep step;
  step.observation = Observe();
  step.reward = Reward();
  done_ = ParticlesInTank() == kParticles || steps_ >= options_.horizon;
  step.done = done_;
  return step;
}

bool PourEnv::InMug(int i) const {
  const mjtNum* c = data_->xpos + 3 * mug_body_;
  const mjtNum* r = data_->xmat + 9 * mug_body_;
  const mjtNum* p = data_->xpos + 3 * particle_body_[i];
  const double d[3] = {p[0] - c[0], p[1] - c[1], p[2] - c[2]};
  // Into the mug's frame: R^T d.
  const double x = r[0] * d[0] + r[3] * d[1] + r[6] * d[2];
  const double y = r[1] * d[0] + r[4] * d[1] + r[7] * d[2];
  const double z = r[2] * d[0] + r[5] * d[1] + r[8] * d[2];
  return std::abs(x) < kMugInner && std::abs(y) < kMugInner && z > kMugFloor && z < kMugRim;
}

// A particle counts when it is inside the tank's walls and not in the mug: a mug lowered into
// the tank has poured nothing.
int PourEnv::ParticlesInTank() const {
  const std::array<double, 3> tank = tank_position();
  int n = 0;
  for (int i = 0; i < kParticles; ++i) {
    const mjtNum* p = data_->xpos + 3 * particle_body_[i];
    if (std::abs(p[0] - tank[0]) < kTankInner && std::abs(p[1] - tank[1]) < kTankInner &&
        std::abs(p[2] - tank[2]) < kTankHalfHeight && !InMug(i)) {
      ++n;
    }
  }
  return n;
}

int PourEnv::ParticlesInMug() const {
  int n = 0;
  for (int i = 0; i < kParticles; ++i) n += InMug(i) ? 1 : 0;
  return n;
}

double PourEnv::Reward() const { return 100.0 * ParticlesInTank() / kParticles; }

std::array<double, 3> PourEnv::tank_position() const {
  const mjtNum* p = model_->body_pos + 3 * tank_body_;
  return {p[0], p[1], p[2]};
}

std::array<double, 3> PourEnv::mug_position() const {
  const mjtNum* p = data_->xpos + 3 * mug_body_;
  return {p[0], p[1], p[2]};
}

std::array<double, 3> PourEnv::mug_axis() const {
  const mjtNum* r = data_->xmat + 9 * mug_body_;
  return {r[2], r[5], r[8]};
}

}  // namespace diffclone::sim
