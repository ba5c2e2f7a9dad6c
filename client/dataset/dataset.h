// Recorded demonstration datasets for `diffclone_robot replay`, read as
// model/python/train/demos.py's load_sim_demos reads them (the reference): the simulation's
// recordings (`diffclone_sim record`, docs/simulation.md "Demonstrations"), a directory with
// dataset.json and, per trajectory, joint_positions.npy, joint_targets.npy, rewards.npy
// (float32) and frames/NNNNNN.jpg every `frame_every` steps. Other datasets are converted to it
// (model/python/train/toto_to_sim.py for TOTO's pickles), and two optional parts the recorder
// never writes serve them: a trajectory's embeddings.npy and a trajectory without frames/.
//
// The images are not opened here: a Trajectory names its frame files.
#ifndef DIFFCLONE_CLIENT_DATASET_DATASET_H_
#define DIFFCLONE_CLIENT_DATASET_DATASET_H_

#include <cstdint>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace diffclone::dataset {

struct Trajectory {
  std::string name;  // The trajectory's folder: "traj_00000" (recorded), "toto_00000" (converted).
  int joint_dim = 0;
  int action_dim = 0;
  std::vector<float> joints;   // [H, joint_dim]: the joint positions before step t.
  std::vector<float> actions;  // [H, action_dim]: the absolute joint targets sent at step t.
  std::vector<float> rewards;  // [H]: the reward after step t.
  // The steps that have a camera frame (every frame_every-th), ascending, and the frame files:
  // absolute, or relative to the working directory when the dataset path was. A trajectory
  // without a frames/ folder (converted with only embeddings) has no frame_paths.
  std::vector<int> frame_steps;
  std::vector<std::string> frame_paths;
  // [frame_steps.size(), embedding_dim] precomputed image embeddings (embeddings.npy), or empty.
  std::vector<float> embeddings;
  int embedding_dim = 0;
  std::vector<float> tank_position;  // The simulation's [3] tank position (privileged), or empty.
  std::optional<int64_t> seed;       // The simulation's episode seed; none for converted data.

  int length() const { return static_cast<int>(rewards.size()); }
  float final_reward() const { return rewards.empty() ? 0.0f : rewards.back(); }
  std::span<const float> joints_at(int t) const {
    return std::span<const float>(joints).subspan(size_t(t) * joint_dim, joint_dim);
  }
  std::span<const float> actions_at(int t) const {
    return std::span<const float>(actions).subspan(size_t(t) * action_dim, action_dim);
  }
  // Frame i's embedding (i indexes frame_steps); empty without embeddings.
  std::span<const float> embedding_at(int i) const {
    if (embeddings.empty()) return {};
    return std::span<const float>(embeddings).subspan(size_t(i) * embedding_dim, embedding_dim);
  }
};

struct Dataset {
  std::string source;  // The path it was loaded from.
  std::string format;  // kSimFormat (the replay report names it).
  std::vector<Trajectory> trajectories;
};

inline constexpr char kSimFormat[] = "diffclone-sim";

// `path` is a dataset directory or its dataset.json. Errors name the file and the problem:
// NotFound for missing files, InvalidArgument for malformed or disagreeing contents and for any
// other file (a TOTO pickle, say), whose error gives the command that converts it.
absl::StatusOr<Dataset> LoadDataset(const std::string& path);

// The directory reader LoadDataset calls.
absl::StatusOr<Dataset> LoadSimDataset(const std::string& root);

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_DATASET_H_
