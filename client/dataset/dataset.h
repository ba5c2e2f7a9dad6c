// Recorded demonstration datasets for `diffclone_robot replay`, in one in-memory form from either
// source the project trains on, read as model/python/train/demos.py reads them (the reference):
//
// - The simulation's recordings (`diffclone_sim record`, docs/simulation.md "Demonstrations"): a
//   directory with dataset.json and, per trajectory, joint_positions.npy, joint_targets.npy,
//   rewards.npy (float32) and frames/NNNNNN.jpg every `frame_every` steps.
// - TOTO's pickle: a list of trajectory dicts with `observations` [H, >= joint_dim] (the first
//   joint_dim columns are the joint positions), `actions` [H, action_dim], `rewards` [H], `cam0c`
//   (H image paths, relative to the pickle's folder unless absolute) and optionally `embeddings`
//   [H, E]. It is read by a restricted pickle reader (pickle_reader.h) that never runs code.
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
  std::string name;  // The simulation's trajectory folder ("traj_00000"), or "toto_00000".
  int joint_dim = 0;
  int action_dim = 0;
  std::vector<float> joints;   // [H, joint_dim]: the joint positions before step t.
  std::vector<float> actions;  // [H, action_dim]: the absolute joint targets sent at step t.
  std::vector<float> rewards;  // [H]: the reward after step t.
  // The steps that have a camera frame, ascending, and the frame files: absolute, or relative to
  // the working directory when the dataset path was. TOTO trajectories with only embeddings
  // have every step in frame_steps and no frame_paths.
  std::vector<int> frame_steps;
  std::vector<std::string> frame_paths;
  // [frame_steps.size(), embedding_dim] precomputed image embeddings (TOTO), or empty.
  std::vector<float> embeddings;
  int embedding_dim = 0;
  std::vector<float> tank_position;  // The simulation's [3] tank position (privileged), or empty.
  std::optional<int64_t> seed;       // The simulation's episode seed.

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
  std::string format;  // kSimFormat or kTotoFormat.
  std::vector<Trajectory> trajectories;
};

inline constexpr char kSimFormat[] = "diffclone-sim";
inline constexpr char kTotoFormat[] = "toto-pickle";

struct LoadOptions {
  // TOTO pickles do not say how many observation columns are joints (demos.py's joint_dim).
  int toto_joint_dim = 7;
  // Where TOTO's relative cam0c paths start; empty: the pickle's folder (demos.py's image_root).
  std::string toto_image_root;
};

// `path` is a simulation recording directory (or its dataset.json), or a TOTO pickle file.
// Errors name the file and the problem: NotFound for missing files, InvalidArgument for
// malformed or disagreeing contents and refused pickle globals.
absl::StatusOr<Dataset> LoadDataset(const std::string& path, const LoadOptions& options = {});

// The two readers LoadDataset picks between.
absl::StatusOr<Dataset> LoadSimDataset(const std::string& root);
absl::StatusOr<Dataset> LoadTotoPickle(const std::string& path, const LoadOptions& options = {});

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_DATASET_H_
