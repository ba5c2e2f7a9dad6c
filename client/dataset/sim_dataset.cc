// The simulation's recordings (sim_client/demo_recorder.cc writes them) and the datasets
// converted to their layout (model/python/train/toto_to_sim.py), read as demos.py's
// load_sim_demos does.
#include <climits>
#include <cmath>
#include <filesystem>

#include <nlohmann/json.hpp>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/dataset/dataset.h"
#include "common/file.h"
#include "common/npy.h"
#include "common/status_macros.h"

namespace diffclone::dataset {
namespace {

using json = nlohmann::json;
namespace fs = std::filesystem;

constexpr char kIndexFormat[] = "diffclone-sim-demonstrations";

absl::Status Bad(const std::string& where, absl::string_view what) {
  return absl::InvalidArgumentError(absl::StrCat(where, ": ", what));
}

// int(object[key]) as Python computes it: an integer, or a float truncated toward zero.
absl::StatusOr<int64_t> IntField(const json& object, const char* key, const std::string& where,
                                 int64_t min = INT64_MIN, int64_t max = INT64_MAX) {
  auto it = object.find(key);
  if (it == object.end()) return Bad(where, absl::StrCat("no '", key, "'"));
  int64_t value;
  if (it->is_number_unsigned()) {
    if (it->get<uint64_t>() > static_cast<uint64_t>(INT64_MAX)) {
      return Bad(where, absl::StrCat("'", key, "' is out of range"));
    }
    value = static_cast<int64_t>(it->get<uint64_t>());
  } else if (it->is_number_integer()) {
    value = it->get<int64_t>();
  } else if (it->is_number_float() && std::isfinite(it->get<double>()) &&
             std::abs(it->get<double>()) < 9e18) {
    value = static_cast<int64_t>(std::trunc(it->get<double>()));
  } else {
    return Bad(where, absl::StrCat("'", key, "' is not a number"));
  }
  if (value < min || value > max) {
    return Bad(where, absl::StrCat("'", key, "' is ", value, ", outside [", min, ", ", max, "]"));
  }
  return value;
}

// A float32 array of shape [H] (columns < 0) or [H, columns], as demos.py's _npy checks it.
absl::StatusOr<std::vector<float>> ReadFloat32(const std::string& path, int64_t columns,
                                               int64_t* rows) {
  DC_ASSIGN_OR_RETURN(NpyArray npy, ReadNpy(path));
  const bool shape_ok =
      columns < 0 ? npy.shape.size() == 1 : npy.shape.size() == 2 && npy.shape[1] == columns;
  if (npy.dtype != kNpyFloat32 || !shape_ok) {
    return Bad(path,
               absl::StrCat("expected float32 [H", columns < 0 ? "" : absl::StrCat(", ", columns),
                            "], got ", npy.Describe()));
  }
  *rows = npy.shape[0];
  return std::move(npy.f32);
}

// embeddings.npy, float32 [frames, E]: precomputed image embeddings (converted datasets have
// them; recordings do not). Absent: an empty list.
absl::Status ReadEmbeddings(const fs::path& dir, Trajectory* t) {
  const fs::path path = dir / "embeddings.npy";
  std::error_code error;
  if (!fs::exists(path, error)) return absl::OkStatus();
  DC_ASSIGN_OR_RETURN(NpyArray npy, ReadNpy(path.string()));
  const int64_t frames = static_cast<int64_t>(t->frame_steps.size());
  if (npy.dtype != kNpyFloat32 || npy.shape.size() != 2 || npy.shape[0] != frames ||
      npy.shape[1] > INT_MAX) {
    return Bad(path.string(), absl::StrCat("expected float32 [", frames,
                                           ", E] (one row per frame), got ", npy.Describe()));
  }
  t->embedding_dim = static_cast<int>(npy.shape[1]);
  t->embeddings = std::move(npy.f32);
  return absl::OkStatus();
}

absl::StatusOr<Trajectory> ReadTrajectory(const std::string& root, const json& entry,
                                          const std::string& index, int joint_dim, int action_dim,
                                          int frame_every) {
  if (!entry.is_object() || !entry.contains("dir") || !entry["dir"].is_string()) {
    return Bad(index, "a trajectory entry without a 'dir' string");
  }
  Trajectory t;
  t.name = entry["dir"].get<std::string>();
  t.joint_dim = joint_dim;
  t.action_dim = action_dim;
  const fs::path dir = fs::path(root) / t.name;  // Like os.path.join: an absolute dir wins.
  int64_t joint_rows, action_rows, reward_rows;
  DC_ASSIGN_OR_RETURN(t.joints,
                      ReadFloat32((dir / "joint_positions.npy").string(), joint_dim, &joint_rows));
  DC_ASSIGN_OR_RETURN(t.actions,
                      ReadFloat32((dir / "joint_targets.npy").string(), action_dim, &action_rows));
  DC_ASSIGN_OR_RETURN(t.rewards, ReadFloat32((dir / "rewards.npy").string(), -1, &reward_rows));
  const std::string where = absl::StrCat(index, ": ", t.name);
  DC_ASSIGN_OR_RETURN(const int64_t length, IntField(entry, "length", where));
  if (joint_rows != length || action_rows != length || reward_rows != length) {
    return Bad(dir.string(), absl::StrCat("arrays disagree with dataset.json's length ", length,
                                          " (joint_positions ", joint_rows, ", joint_targets ",
                                          action_rows, ", rewards ", reward_rows, ")"));
  }
  if (length > INT_MAX) return Bad(dir.string(), "too many steps");
  // A converted trajectory with only embeddings has no frames/ folder.
  std::error_code error;
  const bool has_frames = fs::is_directory(dir / "frames", error);
  for (int64_t step = 0; step < length; step += frame_every) {
    t.frame_steps.push_back(static_cast<int>(step));
    if (has_frames) {
      t.frame_paths.push_back((dir / "frames" / absl::StrFormat("%06d.jpg", step)).string());
    }
  }
  DC_RETURN_IF_ERROR(ReadEmbeddings(dir, &t));

  // The simulation's privileged state and seed; converted datasets have neither.
  if (auto tank = entry.find("tank_position"); tank != entry.end()) {
    if (!tank->is_array()) return Bad(where, "'tank_position' is not a list");
    for (const json& x : *tank) {
      if (!x.is_number()) return Bad(where, "'tank_position' holds a non-number");
      t.tank_position.push_back(x.get<float>());
    }
  }
  if (entry.contains("seed")) {
    DC_ASSIGN_OR_RETURN(t.seed, IntField(entry, "seed", where));
  }
  return t;
}

}  // namespace

absl::StatusOr<Dataset> LoadSimDataset(const std::string& root) {
  const std::string index = (fs::path(root) / "dataset.json").string();
  DC_ASSIGN_OR_RETURN(const std::string text, ReadWholeFile(index));
  json meta;
  try {
    meta = json::parse(text);
  } catch (const json::exception& e) {
    return Bad(index, absl::StrCat("cannot read: ", e.what()));
  }
  const auto version = meta.is_object() ? meta.find("version") : meta.end();
  if (!meta.is_object() || meta.value("format", json()) != kIndexFormat || version == meta.end() ||
      !version->is_number() || version->get<double>() != 1.0) {
    return Bad(index, absl::StrCat("not a ", kIndexFormat, " version 1 index"));
  }
  DC_ASSIGN_OR_RETURN(const int64_t joint_dim, IntField(meta, "joint_dim", index, 0, INT_MAX));
  DC_ASSIGN_OR_RETURN(const int64_t action_dim, IntField(meta, "action_dim", index, 0, INT_MAX));
  DC_ASSIGN_OR_RETURN(const int64_t frame_every, IntField(meta, "frame_every", index, 1, INT_MAX));
  auto entries = meta.find("trajectories");
  if (entries == meta.end() || !entries->is_array()) return Bad(index, "no 'trajectories' list");

  Dataset dataset{root, kSimFormat, {}};
  for (const json& entry : *entries) {
    DC_ASSIGN_OR_RETURN(Trajectory t,
                        ReadTrajectory(root, entry, index, joint_dim, action_dim, frame_every));
    dataset.trajectories.push_back(std::move(t));
  }
  return dataset;
}

}  // namespace diffclone::dataset
