// TOTO's list-of-trajectories pickle, read as demos.py's load_toto_pickle does.
#include "client/dataset/toto_dataset.h"

#include <algorithm>
#include <climits>
#include <filesystem>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/dataset/pickle_convert.h"
#include "client/dataset/pickle_reader.h"
#include "client/dataset/read_file.h"

namespace diffclone::dataset {
namespace {

namespace fs = std::filesystem;
using Kind = PickleValue::Kind;

absl::Status Bad(const std::string& where, absl::string_view what) {
  return absl::InvalidArgumentError(absl::StrCat(where, ": ", what));
}

// t.get(key), where a stored None counts as absent.
const PickleValue* Optional(const PickleValue& dict, absl::string_view key) {
  const PickleValue* v = dict.Get(key);
  return v == nullptr || v->kind == Kind::kNone ? nullptr : v;
}

absl::StatusOr<FloatArray> Numbers(const PickleValue& dict, absl::string_view key,
                                   const std::string& where, ConversionBudget& budget) {
  absl::StatusOr<FloatArray> array = AsFloatArray(*dict.Get(key), budget);
  if (!array.ok()) return Bad(where, absl::StrCat("'", key, "': ", array.status().message()));
  for (int64_t d : array->shape) {
    if (d > INT_MAX) return Bad(where, absl::StrCat("'", key, "' is too large"));
  }
  return array;
}

absl::StatusOr<Trajectory> ReadTrajectory(const PickleValue& t, const std::string& where,
                                          int joint_dim, const fs::path& image_root,
                                          ConversionBudget& budget) {
  if (t.kind != Kind::kDict) return Bad(where, "not a dict");
  for (const char* key : {"observations", "actions", "rewards"}) {
    if (t.Get(key) == nullptr) return Bad(where, absl::StrCat("no '", key, "'"));
  }
  absl::StatusOr<FloatArray> obs = Numbers(t, "observations", where, budget);
  if (!obs.ok()) return obs.status();
  absl::StatusOr<FloatArray> actions = Numbers(t, "actions", where, budget);
  if (!actions.ok()) return actions.status();
  absl::StatusOr<FloatArray> rewards = Numbers(t, "rewards", where, budget);
  if (!rewards.ok()) return rewards.status();
  const std::vector<int64_t> reward_shape = {static_cast<int64_t>(rewards->values.size())};
  if (actions->shape.empty()) return Bad(where, "'actions' is a scalar");
  const int64_t h = actions->shape[0];
  if (obs->shape.size() != 2 || obs->shape[1] < joint_dim || obs->shape[0] != h ||
      reward_shape[0] != h) {
    return Bad(where, absl::StrCat("observations ", ShapeString(obs->shape), ", actions ",
                                   ShapeString(actions->shape), " and rewards ",
                                   ShapeString(reward_shape), " disagree"));
  }
  // demos.py leaves this to its callers; here a Trajectory needs action_dim.
  if (actions->shape.size() != 2) {
    return Bad(where,
               absl::StrCat("actions ", ShapeString(actions->shape), " are not [H, action_dim]"));
  }

  const PickleValue* embeddings = Optional(t, "embeddings");
  const PickleValue* cam0c = Optional(t, "cam0c");
  if (embeddings == nullptr && cam0c == nullptr) {
    return Bad(where, "neither 'cam0c' image paths nor 'embeddings'");
  }
  Trajectory trajectory;
  if (cam0c != nullptr) {
    absl::StatusOr<std::vector<std::string>> paths = AsStringList(*cam0c, budget);
    if (!paths.ok()) return Bad(where, absl::StrCat("'cam0c': ", paths.status().message()));
    if (static_cast<int64_t>(paths->size()) != h) {
      return Bad(where, absl::StrCat(paths->size(), " cam0c paths for ", h, " steps"));
    }
    for (const std::string& p : *paths) {
      trajectory.frame_paths.push_back(fs::path(p).is_absolute() ? p : (image_root / p).string());
    }
  }
  if (embeddings != nullptr) {
    absl::StatusOr<FloatArray> e = Numbers(t, "embeddings", where, budget);
    if (!e.ok()) return e.status();
    if (e->shape.size() != 2 || e->shape[0] != h) {
      return Bad(where, absl::StrCat("embeddings ", ShapeString(e->shape), " for ", h, " steps"));
    }
    trajectory.embedding_dim = static_cast<int>(e->shape[1]);
    trajectory.embeddings = std::move(e->values);
  }

  trajectory.joint_dim = joint_dim;
  trajectory.action_dim = static_cast<int>(actions->shape[1]);
  // The joint positions are the observations' first joint_dim columns.
  const int64_t columns = obs->shape[1];
  trajectory.joints.reserve(h * joint_dim);
  for (int64_t row = 0; row < h; ++row) {
    const auto begin = obs->values.begin() + row * columns;
    trajectory.joints.insert(trajectory.joints.end(), begin, begin + joint_dim);
  }
  trajectory.actions = std::move(actions->values);
  trajectory.rewards = std::move(rewards->values);
  trajectory.frame_steps.resize(h);
  for (int64_t step = 0; step < h; ++step) trajectory.frame_steps[step] = static_cast<int>(step);
  return trajectory;
}

}  // namespace

absl::StatusOr<Dataset> LoadTotoPickle(const std::string& path, const LoadOptions& options) {
  absl::StatusOr<std::string> contents = ReadWholeFile(path);
  if (!contents.ok()) return contents.status();
  return ParseTotoPickle(*std::move(contents), path, options);
}

absl::StatusOr<Dataset> ParseTotoPickle(std::string contents, const std::string& path,
                                        const LoadOptions& options) {
  if (options.toto_joint_dim < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("toto_joint_dim must be >= 0, not ", options.toto_joint_dim));
  }
  absl::StatusOr<std::unique_ptr<PickleDocument>> document = ParsePickle(std::move(contents), path);
  if (!document.ok()) return document.status();
  const PickleValue& data = (*document)->root();
  if (data.kind != Kind::kList || data.items.empty()) {
    return Bad(path, "expected a non-empty list of trajectory dicts");
  }
  std::error_code error;
  const fs::path image_root = !options.toto_image_root.empty()
                                  ? fs::path(options.toto_image_root)
                                  : fs::absolute(path, error).lexically_normal().parent_path();
  if (error) return Bad(path, absl::StrCat("cannot make the path absolute: ", error.message()));
  // Legitimate files expand little (a shared array or two); a hostile one could ask for
  // gigabytes with a few bytes per reference.
  ConversionBudget budget(std::max<int64_t>(int64_t{1} << 26, 64 * int64_t((*document)->size())));

  Dataset dataset{path, kTotoFormat, {}};
  for (size_t i = 0; i < data.items.size(); ++i) {
    const std::string where = absl::StrCat(path, ": trajectory ", i);
    absl::StatusOr<Trajectory> t =
        ReadTrajectory(*data.items[i], where, options.toto_joint_dim, image_root, budget);
    if (!t.ok()) return t.status();
    t->name = absl::StrFormat("toto_%05d", i);
    dataset.trajectories.push_back(*std::move(t));
  }
  return dataset;
}

}  // namespace diffclone::dataset
