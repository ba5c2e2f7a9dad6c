// The demonstration dataset reader (client/dataset): the simulation's recording directories,
// written here, and TOTO's pickles (tests/data/toto, model/python/tools/make_toto_fixtures.py)
// converted by model/python/train/toto_to_sim.py, which must read back as the pickles hold them.
// The hostile pickles are refused on the Python side (model/python/tests/test_toto_to_sim.py).
#include "client/dataset/dataset.h"

#include <stdio.h>
#include <sys/wait.h>

#include <filesystem>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "common/npy.h"
#include "tests/test_util.h"

namespace diffclone::dataset {
namespace {

namespace fs = std::filesystem;
using ::testing::ElementsAre;
using ::testing::HasSubstr;
using testing::ReadFile;
using testing::TempDir;
using testing::WriteFile;

// ---------------------------------------------------------------------------------------------
// The simulation's recordings.

template <typename T>
void WriteNpy(const std::string& path, const std::string& descr, const std::vector<int64_t>& shape,
              const std::vector<T>& values, bool fortran = false) {
  const absl::string_view bytes(reinterpret_cast<const char*>(values.data()),
                                values.size() * sizeof(T));
  ASSERT_TRUE(diffclone::WriteNpy(path, descr, bytes, shape, fortran).ok()) << path;
}

// The values the simulation fixture holds: trajectory i, step t, joint j.
float Joint(int i, int t, int j) { return static_cast<float>(t * 7 + j + 100 * i); }
float Target(int i, int t, int j) { return Joint(i, t, j) + 0.5f; }
float Reward(int i, int t) { return static_cast<float>(10 * t + i); }

// Writes a recording like `diffclone_sim record` (lengths per trajectory) and returns its
// dataset.json, which tests may change and rewrite with WriteIndex.
nlohmann::json WriteSimDataset(const std::string& root, std::vector<int> lengths = {5, 3},
                               int frame_every = 2) {
  nlohmann::json trajectories = nlohmann::json::array();
  for (size_t i = 0; i < lengths.size(); ++i) {
    const int h = lengths[i];
    char dir_name[32];
    std::snprintf(dir_name, sizeof(dir_name), "traj_%05zu", i);
    const fs::path dir = fs::path(root) / dir_name;
    fs::create_directories(dir / "frames");
    std::vector<float> q, targets, rewards;
    for (int t = 0; t < h; ++t) {
      for (int j = 0; j < 7; ++j) {
        q.push_back(Joint(i, t, j));
        targets.push_back(Target(i, t, j));
      }
      rewards.push_back(Reward(i, t));
    }
    WriteNpy((dir / "joint_positions.npy").string(), "<f4", {h, 7}, q);
    WriteNpy((dir / "joint_targets.npy").string(), "<f4", {h, 7}, targets);
    WriteNpy((dir / "rewards.npy").string(), "<f4", {h}, rewards);
    WriteNpy((dir / "terminated.npy").string(), "|u1", {h}, std::vector<uint8_t>(h, 0));
    trajectories.push_back({{"dir", dir_name},
                            {"seed", 10 + i},
                            {"length", h},
                            {"final_reward", rewards.back()},
                            {"tank_position", {0.4, 0.1 * i, 0.555}},
                            {"frames", (h + frame_every - 1) / frame_every}});
  }
  nlohmann::json meta = {{"format", "diffclone-sim-demonstrations"},
                         {"version", 1},
                         {"joint_dim", 7},
                         {"action_dim", 7},
                         {"frame_every", frame_every},
                         {"trajectories", trajectories}};
  WriteFile((fs::path(root) / "dataset.json").string(), meta.dump(2));
  return meta;
}

void WriteIndex(const std::string& root, const nlohmann::json& meta) {
  WriteFile((fs::path(root) / "dataset.json").string(), meta.dump(2));
}

TEST(SimDatasetTest, ReadsArraysFramesAndTank) {
  TempDir root;
  WriteSimDataset(root.path());
  absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  EXPECT_EQ(dataset->format, "diffclone-sim");
  EXPECT_EQ(dataset->source, root.path());
  ASSERT_EQ(dataset->trajectories.size(), 2u);
  for (int i = 0; i < 2; ++i) {
    const Trajectory& t = dataset->trajectories[i];
    const int h = i == 0 ? 5 : 3;
    EXPECT_EQ(t.name, i == 0 ? "traj_00000" : "traj_00001");
    EXPECT_EQ(t.length(), h);
    EXPECT_EQ(t.joint_dim, 7);
    EXPECT_EQ(t.action_dim, 7);
    ASSERT_EQ(t.joints.size(), size_t(h) * 7);
    ASSERT_EQ(t.actions.size(), size_t(h) * 7);
    for (int s = 0; s < h; ++s) {
      for (int j = 0; j < 7; ++j) {
        EXPECT_EQ(t.joints_at(s)[j], Joint(i, s, j));
        EXPECT_EQ(t.actions_at(s)[j], Target(i, s, j));
      }
      EXPECT_EQ(t.rewards[s], Reward(i, s));
    }
    EXPECT_EQ(t.final_reward(), Reward(i, h - 1));
    EXPECT_EQ(t.seed, 10 + i);
    EXPECT_THAT(t.tank_position, ElementsAre(0.4f, static_cast<float>(0.1 * i), 0.555f));
    EXPECT_TRUE(t.embeddings.empty());
    EXPECT_EQ(t.embedding_dim, 0);
    EXPECT_TRUE(t.embedding_at(0).empty());
  }
  const std::string dir0 = root / "traj_00000";
  EXPECT_THAT(dataset->trajectories[0].frame_steps, ElementsAre(0, 2, 4));
  EXPECT_THAT(dataset->trajectories[0].frame_paths,
              ElementsAre(dir0 + "/frames/000000.jpg", dir0 + "/frames/000002.jpg",
                          dir0 + "/frames/000004.jpg"));
  EXPECT_THAT(dataset->trajectories[1].frame_steps, ElementsAre(0, 2));
  EXPECT_EQ(dataset->trajectories[1].frame_paths[1], root / "traj_00001/frames/000002.jpg");
}

TEST(SimDatasetTest, FrameEveryStepAndTheIndexFileAsPath) {
  TempDir root;
  WriteSimDataset(root.path(), {4}, 1);
  absl::StatusOr<Dataset> dataset = LoadDataset(root / "dataset.json");
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  ASSERT_EQ(dataset->trajectories.size(), 1u);
  EXPECT_THAT(dataset->trajectories[0].frame_steps, ElementsAre(0, 1, 2, 3));
  EXPECT_EQ(dataset->trajectories[0].frame_paths[3], root / "traj_00000/frames/000003.jpg");
}

TEST(SimDatasetTest, AnEmptyRecordingHasNoTrajectories) {
  TempDir root;
  WriteSimDataset(root.path(), {});
  absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  EXPECT_TRUE(dataset->trajectories.empty());
}

TEST(SimDatasetTest, FortranOrderArraysReadInRowMajorOrder) {
  TempDir root;
  WriteSimDataset(root.path(), {3});
  std::vector<float> column_major;
  for (int j = 0; j < 7; ++j) {
    for (int t = 0; t < 3; ++t) column_major.push_back(Joint(0, t, j));
  }
  WriteNpy(root / "traj_00000/joint_positions.npy", "<f4", {3, 7}, column_major, true);
  absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  for (int t = 0; t < 3; ++t) {
    for (int j = 0; j < 7; ++j) EXPECT_EQ(dataset->trajectories[0].joints_at(t)[j], Joint(0, t, j));
  }
}

TEST(SimDatasetTest, AMissingIndexIsNotFound) {
  TempDir root;
  absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
  EXPECT_EQ(dataset.status().code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(dataset.status().message(), HasSubstr(root / "dataset.json: cannot read"));
  EXPECT_EQ(LoadDataset(root / "nothing_here").status().code(), absl::StatusCode::kNotFound);
}

TEST(SimDatasetTest, AWrongFormatOrVersionIsRefused) {
  TempDir root;
  const nlohmann::json meta = WriteSimDataset(root.path());
  for (const auto& [key, value] : std::vector<std::pair<std::string, nlohmann::json>>{
           {"format", "diffclone-sim-demos"}, {"version", 2}, {"version", "1"}}) {
    nlohmann::json changed = meta;
    changed[key] = value;
    WriteIndex(root.path(), changed);
    absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
    EXPECT_EQ(dataset.status().code(), absl::StatusCode::kInvalidArgument) << key;
    EXPECT_THAT(dataset.status().message(),
                HasSubstr("dataset.json: not a diffclone-sim-demonstrations version 1 index"));
  }
  WriteFile(root / "dataset.json", "{\"format\": ");
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("dataset.json: cannot read"));
  WriteFile(root / "dataset.json", "[1, 2]");
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("not a diffclone-sim"));
}

TEST(SimDatasetTest, BadIndexFieldsAreNamed) {
  TempDir root;
  const nlohmann::json meta = WriteSimDataset(root.path());
  nlohmann::json changed = meta;
  changed.erase("joint_dim");
  WriteIndex(root.path(), changed);
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("no 'joint_dim'"));
  changed = meta;
  changed["frame_every"] = 0;
  WriteIndex(root.path(), changed);
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("'frame_every' is 0"));
  changed = meta;
  changed["trajectories"][1].erase("dir");
  WriteIndex(root.path(), changed);
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("without a 'dir'"));
  changed = meta;
  changed["trajectories"][0]["seed"] = "ten";
  WriteIndex(root.path(), changed);
  EXPECT_THAT(LoadDataset(root.path()).status().message(),
              HasSubstr("traj_00000: 'seed' is not a number"));
  changed = meta;
  changed["trajectories"][1]["tank_position"] = 0.4;
  WriteIndex(root.path(), changed);
  EXPECT_THAT(LoadDataset(root.path()).status().message(),
              HasSubstr("traj_00001: 'tank_position' is not a list"));
}

TEST(SimDatasetTest, AnArrayOfTheWrongDtypeOrShapeIsNamed) {
  TempDir root;
  WriteSimDataset(root.path());
  const std::string targets = root / "traj_00001/joint_targets.npy";
  WriteNpy(targets, "<f8", {3, 7}, std::vector<double>(21, 0.0));
  EXPECT_THAT(LoadDataset(root.path()).status().message(),
              HasSubstr(targets + ": expected float32 [H, 7], got float64 [3, 7]"));
  WriteNpy(targets, "<f4", {3, 6}, std::vector<float>(18, 0.0f));
  EXPECT_THAT(LoadDataset(root.path()).status().message(),
              HasSubstr(targets + ": expected float32 [H, 7], got float32 [3, 6]"));
  WriteNpy(targets, ">f4", {3, 7}, std::vector<float>(21, 0.0f));
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("got >f4 [3, 7]"));
  const std::string rewards = root / "traj_00000/rewards.npy";
  WriteNpy(rewards, "<f4", {5, 1}, std::vector<float>(5, 0.0f));
  EXPECT_THAT(LoadDataset(root.path()).status().message(),
              HasSubstr(rewards + ": expected float32 [H], got float32 [5, 1]"));
}

TEST(SimDatasetTest, LengthsThatDisagreeAreNamed) {
  TempDir root;
  nlohmann::json meta = WriteSimDataset(root.path());
  WriteNpy(root / "traj_00001/rewards.npy", "<f4", {4}, std::vector<float>(4, 0.0f));
  absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
  EXPECT_EQ(dataset.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(dataset.status().message(),
              HasSubstr(root / "traj_00001: arrays disagree with dataset.json's length 3"));

  TempDir other;
  meta = WriteSimDataset(other.path());
  meta["trajectories"][0]["length"] = 6;
  WriteIndex(other.path(), meta);
  EXPECT_THAT(LoadDataset(other.path()).status().message(),
              HasSubstr("traj_00000: arrays disagree with dataset.json's length 6"));
}

TEST(SimDatasetTest, MissingOrBrokenArrayFilesAreNamed) {
  TempDir root;
  WriteSimDataset(root.path());
  const std::string joints = root / "traj_00000/joint_positions.npy";
  const std::string good = ReadFile(joints);
  WriteFile(joints, good.substr(0, good.size() - 3));
  EXPECT_THAT(LoadDataset(root.path()).status().message(),
              HasSubstr(joints + ": cannot read: truncated data"));
  for (size_t n : {0, 5, 9, 40}) {
    WriteFile(joints, good.substr(0, n));
    absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
    EXPECT_EQ(dataset.status().code(), absl::StatusCode::kInvalidArgument) << n;
    EXPECT_THAT(dataset.status().message(), HasSubstr(joints + ": cannot read")) << n;
  }
  WriteFile(joints, "not an npy file at all");
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("no \\x93NUMPY magic"));
  fs::remove(joints);
  absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
  EXPECT_EQ(dataset.status().code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(dataset.status().message(), HasSubstr(joints + ": cannot read"));
}

// What only converted datasets have: embeddings.npy, and no frames/ folder (embeddings only),
// no seed and no tank position.
TEST(SimDatasetTest, EmbeddingsAndTrajectoriesWithoutFrames) {
  TempDir root;
  nlohmann::json meta = WriteSimDataset(root.path(), {5}, 2);
  meta["trajectories"][0].erase("seed");
  meta["trajectories"][0].erase("tank_position");
  WriteIndex(root.path(), meta);
  std::vector<float> embeddings;
  for (int k = 0; k < 3 * 4; ++k) embeddings.push_back(k * 0.5f);
  WriteNpy(root / "traj_00000/embeddings.npy", "<f4", {3, 4}, embeddings);
  fs::remove_all(root / "traj_00000/frames");
  absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  const Trajectory& t = dataset->trajectories[0];
  EXPECT_THAT(t.frame_steps, ElementsAre(0, 2, 4));
  EXPECT_TRUE(t.frame_paths.empty());
  EXPECT_EQ(t.embedding_dim, 4);
  EXPECT_THAT(t.embedding_at(2), ElementsAre(4, 4.5, 5, 5.5));
  EXPECT_FALSE(t.seed.has_value());
  EXPECT_TRUE(t.tank_position.empty());

  WriteNpy(root / "traj_00000/embeddings.npy", "<f4", {5, 4}, std::vector<float>(20, 0.0f));
  EXPECT_THAT(LoadDataset(root.path()).status().message(),
              HasSubstr("embeddings.npy: expected float32 [3, E] (one row per frame), got "
                        "float32 [5, 4]"));
}

// A pickle is not read here; the error says how to convert it.
TEST(LoadDatasetTest, AnyOtherFileIsToldHowToConvertIt) {
  const std::string pickle = std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/toto/toto_p4.pkl";
  absl::StatusOr<Dataset> dataset = LoadDataset(pickle);
  EXPECT_EQ(dataset.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(dataset.status().message(),
              HasSubstr(pickle + ": not a dataset directory or its dataset.json"));
  EXPECT_THAT(dataset.status().message(),
              HasSubstr("/usr/bin/python3 model/python/train/toto_to_sim.py " + pickle + " --out " +
                        std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/toto/toto_p4_sim"));
}

// ---------------------------------------------------------------------------------------------
// TOTO's pickles through the converter (model/python/train/toto_to_sim.py), then this reader.

std::string TotoDir() { return std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/toto"; }

// Runs the converter on tests/data/toto/NAME into `out`; returns its exit status and output.
std::pair<int, std::string> Convert(const std::string& name, const std::string& out,
                                    const std::string& flags = "") {
  const std::string command = absl::StrCat(DIFFCLONE_PYTHON, " ", DIFFCLONE_SOURCE_DIR,
                                           "/model/python/train/toto_to_sim.py ", TotoDir(), "/",
                                           name, " --out ", out, " ", flags, " 2>&1");
  FILE* pipe = ::popen(command.c_str(), "r");
  if (pipe == nullptr) return {-1, "popen failed"};
  std::string output;
  char buffer[4096];
  while (size_t n = std::fread(buffer, 1, sizeof(buffer), pipe)) output.append(buffer, n);
  const int status = ::pclose(pipe);
  return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, output};
}

class TotoConversionTest : public ::testing::TestWithParam<int> {};

// The fixtures' values (make_toto_fixtures.py's dataset()) are exact in float32.
TEST_P(TotoConversionTest, ReadsTheGeneratorsValuesExactly) {
  TempDir dir;
  const std::string out = dir / "converted";
  // Their cam0c files do not exist: only the arrays are converted.
  auto [rc, output] = Convert(absl::StrCat("toto_p", GetParam(), ".pkl"), out, "--no-frames");
  ASSERT_EQ(rc, 0) << output;
  absl::StatusOr<Dataset> dataset = LoadDataset(out);
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  EXPECT_EQ(dataset->format, "diffclone-sim");
  ASSERT_EQ(dataset->trajectories.size(), 2u);

  // Trajectory 0: observations arange(27).reshape(3, 9) * 0.5 (float64), of which the first 7
  // columns are joints; actions arange(21).reshape(3, 7) * 0.25 + 100; rewards 20 t.
  const Trajectory& t0 = dataset->trajectories[0];
  EXPECT_EQ(t0.name, "toto_00000");
  EXPECT_EQ(t0.length(), 3);
  EXPECT_EQ(t0.joint_dim, 7);
  EXPECT_EQ(t0.action_dim, 7);
  ASSERT_EQ(t0.joints.size(), 21u);
  ASSERT_EQ(t0.actions.size(), 21u);
  for (int t = 0; t < 3; ++t) {
    for (int j = 0; j < 7; ++j) {
      EXPECT_EQ(t0.joints_at(t)[j], (t * 9 + j) * 0.5f);
      EXPECT_EQ(t0.actions_at(t)[j], (t * 7 + j) * 0.25f + 100);
    }
  }
  EXPECT_THAT(t0.rewards, ElementsAre(0, 20, 40));
  EXPECT_EQ(t0.final_reward(), 40);
  EXPECT_THAT(t0.frame_steps, ElementsAre(0, 1, 2));
  EXPECT_TRUE(t0.frame_paths.empty());
  EXPECT_TRUE(t0.embeddings.empty());
  EXPECT_TRUE(t0.tank_position.empty());
  EXPECT_FALSE(t0.seed.has_value());

  // Trajectory 1 (an OrderedDict): observations arange(14) + 1000 (float32), actions
  // arange(14) - 7 (int64), rewards [[1.5], [2.5]], Fortran-order embeddings
  // arange(8).reshape(2, 4) * 0.125.
  const Trajectory& t1 = dataset->trajectories[1];
  EXPECT_EQ(t1.name, "toto_00001");
  EXPECT_EQ(t1.length(), 2);
  ASSERT_EQ(t1.joints.size(), 14u);
  for (int k = 0; k < 14; ++k) {
    EXPECT_EQ(t1.joints[k], k + 1000.0f);
    EXPECT_EQ(t1.actions[k], k - 7.0f);
  }
  EXPECT_THAT(t1.rewards, ElementsAre(1.5f, 2.5f));
  EXPECT_THAT(t1.frame_steps, ElementsAre(0, 1));
  EXPECT_EQ(t1.embedding_dim, 4);
  EXPECT_THAT(t1.embeddings, ElementsAre(0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875));
  EXPECT_THAT(t1.embedding_at(1), ElementsAre(0.5, 0.625, 0.75, 0.875));
}

INSTANTIATE_TEST_SUITE_P(PickleProtocols, TotoConversionTest, ::testing::Values(2, 4, 5));

TEST(TotoReplayFixtureTest, FramesAreCopiedAndTheHostileFixtureIsRefused) {
  TempDir dir;
  const std::string out = dir / "replay";
  auto [rc, output] = Convert("toto_replay.pkl", out);
  ASSERT_EQ(rc, 0) << output;
  absl::StatusOr<Dataset> dataset = LoadDataset(out + "/dataset.json");
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  const Trajectory& t = dataset->trajectories[0];
  EXPECT_EQ(t.length(), 12);
  ASSERT_EQ(t.frame_paths.size(), 12u);
  EXPECT_EQ(t.frame_paths[11], out + "/toto_00000/frames/000011.jpg");
  // cam0c names ../sim/pour_frame.jpg, relative to the pickle: copied byte for byte.
  EXPECT_EQ(ReadFile(t.frame_paths[11]),
            ReadFile(std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/sim/pour_frame.jpg"));
  EXPECT_FLOAT_EQ(t.final_reward(), 100);

  // The hostile fixture is refused by the converter, and nothing is written.
  std::tie(rc, output) = Convert("evil_os_system.pkl", dir / "evil");
  EXPECT_EQ(rc, 1);
  EXPECT_THAT(output, HasSubstr("refusing to unpickle os.system"));
  EXPECT_FALSE(fs::exists(dir / "evil"));
}

}  // namespace
}  // namespace diffclone::dataset
