// The pouring environment (../shared/docs/toto-pour-sim.md) on MuJoCo 2.2: a Panda holding a
// mug of 12 particles above a table, a target tank at a random spot. Actions are absolute
// joint targets (radians) at 100 Hz; the reward is the percentage of particles in the tank.
// Deterministic: the same seed and the same actions give the same trajectory, bit for bit.
#ifndef DIFFCLONE_SIM_CLIENT_POUR_ENV_H_
#define DIFFCLONE_SIM_CLIENT_POUR_ENV_H_

#include <mujoco/mujoco.h>

#include <array>
#include <cstdint>
#include <memory>
#include <span>
#include <string>

#include "absl/status/statusor.h"

namespace diffclone::sim {

inline constexpr int kArmJoints = 7;
inline constexpr int kParticles = 12;

// The mug's interior in its own frame (z along the opening): 6 x 6 cm, from the floor's top
// to the rim. The scene file and the expert's pouring geometry both follow these.
inline constexpr double kMugInner = 0.03;
inline constexpr double kMugFloor = -0.03;
inline constexpr double kMugRim = 0.05;
// The tank's inner half-width (0.075 outer minus the 6 mm wall) and half-height.
inline constexpr double kTankInner = 0.069;
inline constexpr double kTankHalfHeight = 0.03;

// Franka's joint limits (rad), the scene's joint ranges.
inline constexpr std::array<double, kArmJoints> kJointLower = {-2.8973, -1.7628, -2.8973, -3.0718,
                                                               -2.8973, -0.0175, -2.8973};
inline constexpr std::array<double, kArmJoints> kJointUpper = {2.8973, 1.7628, 2.8973, -0.0698,
                                                               2.8973, 3.7525, 2.8973};

// The pre-pour pose the episodes start near: the mug upright at (0.15, 0, 0.80).
inline constexpr std::array<double, kArmJoints> kPrePourPose = {0.5257,  1.3943, -0.1974, -1.9540,
                                                                -0.7723, 0.2825, 0.0};

struct PourEnvOptions {
  std::string scene{};  // MJCF path; empty: sim_client/assets/pour.xml of this checkout.
  int horizon = 2000;   // Control steps per episode (20 s at 100 Hz).
  double control_hz = 100;
};

struct PourObservation {
  std::array<double, kArmJoints> joint_positions{};
};

struct PourStep {
  PourObservation observation;
  double reward = 0;  // 100 * particles in the tank (and not in the mug) / 12.
  bool done = false;  // Reward 100, or the horizon reached.
};

class PourEnv {
 public:
  // Loads and checks the scene (every body, joint and actuator the environment uses); errors
  // name the file and what is missing.
  static absl::StatusOr<std::unique_ptr<PourEnv>> Create(const PourEnvOptions& options = {});
  ~PourEnv();
  PourEnv(const PourEnv&) = delete;
  PourEnv& operator=(const PourEnv&) = delete;

  // A new episode: the arm near kPrePourPose (joints 1-6 perturbed uniformly as the
  // original does), the tank at a random spot, the particles stacked in the mug.
  PourObservation Reset(uint64_t seed);
  // One control step towards `joint_targets` (7 values, clamped to the joint limits).
  // INVALID_ARGUMENT for a wrong count or a non-finite value; FAILED_PRECONDITION after done.
  absl::StatusOr<PourStep> Step(std::span<const double> joint_targets);

  PourObservation Observe() const;  // The current joint positions.
  double Reward() const;            // From the current state.
  int ParticlesInTank() const;
  int ParticlesInMug() const;
  int steps() const { return steps_; }
  bool done() const { return done_; }
  std::array<double, 3> tank_position() const;
  std::array<double, 3> mug_position() const;
  // The mug's axis (its opening direction) in world coordinates: +z when upright.
  std::array<double, 3> mug_axis() const;

  // For rendering, the expert and tests.
  const mjModel* model() const { return model_; }
  mjData* data() { return data_; }
  const PourEnvOptions& options() const { return options_; }
  // Moves particle `i` (free joint) to a world position at rest.
  void PlaceParticle(int i, const std::array<double, 3>& position);

 private:
  PourEnv() = default;
  bool InMug(int particle) const;

  PourEnvOptions options_;
  mjModel* model_ = nullptr;
  mjData* data_ = nullptr;
  int substeps_ = 5;
  int tank_body_ = -1, mug_body_ = -1;
  std::array<int, kArmJoints> arm_qpos_{}, arm_dof_{};
  std::array<int, kParticles> particle_qpos_{}, particle_body_{};
  int steps_ = 0;
  bool done_ = false;
};

// Where the scene is: this checkout's (DIFFCLONE_SIM_ASSETS at build time), else an installed
// program's PREFIX/share/diffclone/sim/pour.xml.
std::string DefaultScenePath();

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_POUR_ENV_H_
