// The demonstration dataset reader (client/dataset): the simulation's recording directories,
// written here, and TOTO pickles, from tests/data/toto (model/python/tools/make_toto_fixtures.py
// writes them with NumPy) and built byte by byte here for what no well-behaved writer makes.
#include "client/dataset/dataset.h"

#include <stdlib.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iterator>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "client/dataset/array.h"
#include "client/dataset/npy_reader.h"
#include "client/dataset/pickle_convert.h"
#include "client/dataset/pickle_reader.h"
#include "client/dataset/toto_dataset.h"

namespace diffclone::dataset {
namespace {

namespace fs = std::filesystem;
using ::testing::ElementsAre;
using ::testing::ElementsAreArray;
using ::testing::HasSubstr;
using Kind = PickleValue::Kind;

std::string ReadBytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

void WriteBytes(const std::string& path, const std::string& bytes) {
  std::ofstream(path, std::ios::binary | std::ios::trunc).write(bytes.data(), bytes.size());
}

class TempDir {
 public:
  TempDir() {
    std::string pattern = (fs::temp_directory_path() / "dataset_test_XXXXXX").string();
    path_ = ::mkdtemp(pattern.data());
  }
  ~TempDir() { fs::remove_all(path_); }
  const std::string& path() const { return path_; }
  std::string operator/(const std::string& name) const { return (fs::path(path_) / name).string(); }

 private:
  std::string path_;
};

// ---------------------------------------------------------------------------------------------
// The simulation's recordings.

// A .npy file as NumPy (and sim_client/demo_recorder.cc) writes it: version 1.0, the header
// padded so the data starts 64-byte aligned.
void WriteNpy(const std::string& path, const std::string& descr, const std::vector<int64_t>& shape,
              const void* data, size_t bytes, bool fortran = false) {
  std::string dims;
  for (int64_t d : shape) dims += std::to_string(d) + ", ";
  if (shape.size() > 1) dims.resize(dims.size() - 2);
  if (shape.size() == 1) dims.resize(dims.size() - 1);
  std::string header = "{'descr': '" + descr +
                       "', 'fortran_order': " + (fortran ? "True" : "False") + ", 'shape': (" +
                       dims + "), }";
  header.append((64 - (10 + header.size() + 1) % 64) % 64, ' ');
  header += '\n';
  std::string file("\x93NUMPY\x01\x00", 8);
  file += static_cast<char>(header.size() & 0xff);
  file += static_cast<char>(header.size() >> 8);
  file += header;
  file.append(static_cast<const char*>(data), bytes);
  WriteBytes(path, file);
}

template <typename T>
void WriteNpy(const std::string& path, const std::string& descr, const std::vector<int64_t>& shape,
              const std::vector<T>& values, bool fortran = false) {
  WriteNpy(path, descr, shape, values.data(), values.size() * sizeof(T), fortran);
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
  WriteBytes((fs::path(root) / "dataset.json").string(), meta.dump(2));
  return meta;
}

void WriteIndex(const std::string& root, const nlohmann::json& meta) {
  WriteBytes((fs::path(root) / "dataset.json").string(), meta.dump(2));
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
  WriteBytes(root / "dataset.json", "{\"format\": ");
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("dataset.json: cannot read"));
  WriteBytes(root / "dataset.json", "[1, 2]");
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
  changed["trajectories"][0].erase("seed");
  WriteIndex(root.path(), changed);
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("traj_00000: no 'seed'"));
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
  const std::string good = ReadBytes(joints);
  WriteBytes(joints, good.substr(0, good.size() - 3));
  EXPECT_THAT(LoadDataset(root.path()).status().message(),
              HasSubstr(joints + ": cannot read: truncated data"));
  for (size_t n : {0, 5, 9, 40}) {
    WriteBytes(joints, good.substr(0, n));
    absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
    EXPECT_EQ(dataset.status().code(), absl::StatusCode::kInvalidArgument) << n;
    EXPECT_THAT(dataset.status().message(), HasSubstr(joints + ": cannot read")) << n;
  }
  WriteBytes(joints, "not an npy file at all");
  EXPECT_THAT(LoadDataset(root.path()).status().message(), HasSubstr("no \\x93NUMPY magic"));
  fs::remove(joints);
  absl::StatusOr<Dataset> dataset = LoadDataset(root.path());
  EXPECT_EQ(dataset.status().code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(dataset.status().message(), HasSubstr(joints + ": cannot read"));
}

TEST(NpyReaderTest, ParsesHeadersNumPyWrites) {
  const std::vector<int32_t> values = {1, -2, 3};
  std::string header = "{'descr': '<i4', 'fortran_order': False, 'shape': (3,), }";
  header.append((64 - (10 + header.size() + 1) % 64) % 64, ' ');
  header += '\n';
  std::string file("\x93NUMPY\x01\x00", 8);
  file += static_cast<char>(header.size());
  file += '\0';
  file += header;
  file.append(reinterpret_cast<const char*>(values.data()), 12);
  absl::StatusOr<NpyArray> npy = ParseNpy(file, "x.npy");
  ASSERT_TRUE(npy.ok()) << npy.status();
  EXPECT_EQ(npy->dtype.Name(), "int32");
  EXPECT_THAT(npy->shape, ElementsAre(3));
  absl::StatusOr<std::vector<float>> floats = ToFloats(npy->bytes());
  ASSERT_TRUE(floats.ok());
  EXPECT_THAT(*floats, ElementsAre(1.0f, -2.0f, 3.0f));

  std::string bad = file;
  bad.replace(bad.find("'<i4'"), 5, "'<c8'");
  EXPECT_THAT(ParseNpy(bad, "x.npy").status().message(),
              HasSubstr("x.npy: cannot read: unsupported dtype '<c8'"));
  bad = file;
  bad.replace(bad.find("'shape'"), 7, "'shapf'");
  EXPECT_THAT(ParseNpy(bad, "x.npy").status().message(), HasSubstr("unexpected header key"));
  bad = file;
  bad.replace(bad.find("'<i4'"), 5, "'|O8'");
  EXPECT_THAT(ParseNpy(bad, "x.npy").status().message(), HasSubstr("allow_pickle=False"));
}

TEST(ArrayTest, ConvertsEveryNumberTypeAsNumPyDoes) {
  struct Case {
    std::string type;
    std::string bytes;
    std::vector<float> expected;
  };
  auto raw = [](auto... v) {
    std::string s;
    ((s.append(reinterpret_cast<const char*>(&v), sizeof(v))), ...);
    return s;
  };
  const std::vector<Case> cases = {
      {"|b1", std::string("\x01\x00\x02", 3), {1, 0, 1}},
      {"|i1", raw(int8_t{-3}, int8_t{4}), {-3, 4}},
      {"|u1", raw(uint8_t{250}), {250}},
      {"<i2", raw(int16_t{-300}), {-300}},
      {"<u2", raw(uint16_t{65535}), {65535}},
      {"<i4", raw(int32_t{-70000}), {-70000}},
      {"<u4", raw(uint32_t{4000000000u}), {4000000000.0f}},
      {"<i8", raw(int64_t{-(int64_t{1} << 40)}), {-1099511627776.0f}},
      {"<u8", raw(uint64_t{1} << 63), {9223372036854775808.0f}},
      {"<f2", raw(uint16_t{0x3c00}, uint16_t{0xc500}, uint16_t{0x0001}), {1, -5, 5.9604645e-8f}},
      {"<f4", raw(1.25f), {1.25f}},
      {"<f8", raw(0.1), {0.1f}},
  };
  for (const Case& c : cases) {
    absl::StatusOr<DType> dtype = ParseTypeString(c.type);
    ASSERT_TRUE(dtype.ok()) << c.type << ": " << dtype.status();
    const int64_t n = static_cast<int64_t>(c.expected.size());
    absl::StatusOr<std::vector<float>> values = ToFloats({*dtype, {n}, false, c.bytes});
    ASSERT_TRUE(values.ok()) << c.type << ": " << values.status();
    EXPECT_THAT(*values, ElementsAreArray(c.expected)) << c.type;
  }
  EXPECT_EQ(ParseTypeString("f4")->Name(), "float32");
  EXPECT_EQ(ParseTypeString("=f8")->Name(), "float64");
  EXPECT_EQ(ParseTypeString("b1")->Name(), "bool");
  EXPECT_EQ(ParseTypeString("U5")->itemsize, 20);
  for (const char* bad : {"", "<", "f3", "c8", "M8", "V16", "S5", "i 4", "f+4"}) {
    EXPECT_FALSE(ParseTypeString(bad).ok()) << bad;
  }
  // Sizes that disagree with the shape, and big-endian data, are errors.
  EXPECT_FALSE(ToFloats({*ParseTypeString("<f4"), {2}, false, raw(1.0f)}).ok());
  EXPECT_FALSE(ToFloats({*ParseTypeString("<f4"), {-1}, false, ""}).ok());
  EXPECT_THAT(ToFloats({*ParseTypeString(">f4"), {1}, false, raw(1.0f)}).status().message(),
              HasSubstr("big-endian"));
}

TEST(ArrayTest, FortranOrderBecomesRowMajor) {
  // A [2, 3, 2] array whose element (i, j, k) is 100 i + 10 j + k, stored column-major.
  const std::vector<int64_t> shape = {2, 3, 2};
  std::vector<float> column_major;
  for (int k = 0; k < 2; ++k) {
    for (int j = 0; j < 3; ++j) {
      for (int i = 0; i < 2; ++i) column_major.push_back(100 * i + 10 * j + k);
    }
  }
  EXPECT_THAT(FortranToC(column_major, shape),
              ElementsAre(0, 1, 10, 11, 20, 21, 100, 101, 110, 111, 120, 121));
  EXPECT_TRUE(FortranToC(std::vector<float>{}, {0, 4}).empty());
}

// ---------------------------------------------------------------------------------------------
// TOTO pickles from NumPy (make_toto_fixtures.py).

std::string TotoDir() { return std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/toto"; }
std::string TotoFixture(int protocol) {
  return TotoDir() + "/toto_p" + std::to_string(protocol) + ".pkl";
}

class TotoProtocolTest : public ::testing::TestWithParam<int> {};

TEST_P(TotoProtocolTest, ReadsTheGeneratorsValuesExactly) {
  absl::StatusOr<Dataset> dataset = LoadDataset(TotoFixture(GetParam()));
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  EXPECT_EQ(dataset->format, "toto-pickle");
  EXPECT_EQ(dataset->source, TotoFixture(GetParam()));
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
  EXPECT_THAT(t0.frame_paths,
              ElementsAre(TotoDir() + "/cam/0_0.jpg", TotoDir() + "/cam/0_1.jpg", "/abs/0_2.jpg"));
  EXPECT_TRUE(t0.embeddings.empty());
  EXPECT_EQ(t0.embedding_dim, 0);
  EXPECT_TRUE(t0.tank_position.empty());
  EXPECT_FALSE(t0.seed.has_value());

  // Trajectory 1 (an OrderedDict): observations arange(14) + 1000 (float32), actions
  // arange(14) - 7 (int64), rewards [[1.5], [2.5]], Fortran-order embeddings
  // arange(8).reshape(2, 4) * 0.125, and cam0c a unicode array with an e-acute.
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
  EXPECT_THAT(t1.frame_paths,
              ElementsAre(TotoDir() + "/cam/1_0.jpg", TotoDir() + "/cam/1_\xc3\xa9.jpg"));
  EXPECT_EQ(t1.embedding_dim, 4);
  EXPECT_THAT(t1.embeddings, ElementsAre(0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875));
  EXPECT_THAT(t1.embedding_at(1), ElementsAre(0.5, 0.625, 0.75, 0.875));
}

TEST_P(TotoProtocolTest, HoldsPlainPythonValuesAndNumPyScalars) {
  absl::StatusOr<std::unique_ptr<PickleDocument>> doc = ReadPickleFile(TotoFixture(GetParam()));
  ASSERT_TRUE(doc.ok()) << doc.status();
  const PickleValue& root = (*doc)->root();
  ASSERT_EQ(root.kind, Kind::kList);
  ASSERT_EQ(root.items.size(), 2u);
  const PickleValue* info = root.items[1]->Get("info");
  ASSERT_NE(info, nullptr);
  ASSERT_EQ(info->kind, Kind::kDict);
  EXPECT_EQ(info->Get("seed")->integer, 7);
  EXPECT_EQ(info->Get("big")->integer, -(int64_t{1} << 40));
  EXPECT_EQ(info->Get("ok")->kind, Kind::kBool);
  EXPECT_TRUE(info->Get("ok")->boolean);
  EXPECT_EQ(info->Get("none")->kind, Kind::kNone);
  EXPECT_EQ(info->Get("missing"), nullptr);
  const PickleValue* tuple = info->Get("tuple");
  ASSERT_EQ(tuple->kind, Kind::kTuple);
  ASSERT_EQ(tuple->items.size(), 4u);
  EXPECT_EQ(tuple->items[0]->integer, 1);
  EXPECT_EQ(tuple->items[1]->real, 2.5);
  EXPECT_EQ(tuple->items[2]->text, "x");
  EXPECT_EQ(tuple->items[3]->kind, Kind::kBytes);
  EXPECT_EQ(tuple->items[3]->text, absl::string_view("\x00\xff", 2));

  ConversionBudget budget(1000);
  absl::StatusOr<FloatArray> flags = AsFloatArray(*info->Get("flags"), budget);
  ASSERT_TRUE(flags.ok()) << flags.status();
  EXPECT_THAT(flags->values, ElementsAre(0, 1));
  absl::StatusOr<std::vector<std::string>> names = AsStringList(*info->Get("names"), budget);
  ASSERT_TRUE(names.ok()) << names.status();
  EXPECT_THAT(*names, ElementsAre("a", "bc"));
  // Rewards of trajectory 0 are a list of np.float64 scalars: 0-d arrays here.
  const PickleValue* rewards = root.items[0]->Get("rewards");
  ASSERT_EQ(rewards->kind, Kind::kList);
  ASSERT_EQ(rewards->items[2]->kind, Kind::kArray);
  EXPECT_TRUE(rewards->items[2]->array->shape.empty());
  EXPECT_EQ(rewards->items[2]->array->dtype.Name(), "float64");
}

// Every prefix of a fixture fails with an error that names the file and an offset, and every
// single-byte corruption either loads or fails cleanly (AddressSanitizer watches both).
TEST_P(TotoProtocolTest, TruncatedOrCorruptedBytesFailCleanly) {
  const std::string good = ReadBytes(TotoFixture(GetParam()));
  ASSERT_FALSE(good.empty());
  for (size_t n = 0; n < good.size(); ++n) {
    absl::StatusOr<std::unique_ptr<PickleDocument>> doc = ParsePickle(good.substr(0, n), "cut.pkl");
    ASSERT_FALSE(doc.ok()) << n;
    EXPECT_THAT(doc.status().message(), HasSubstr("cut.pkl: cannot read: ")) << n;
    EXPECT_THAT(doc.status().message(), HasSubstr("offset")) << n;
    if (n >= 2) {
      EXPECT_THAT(doc.status().message(), HasSubstr("truncated")) << n;
    }
  }
  // Without protocol 4's FRAME (which announces the whole length up front), cuts land inside
  // the opcodes themselves.
  if (GetParam() >= 4) {
    ASSERT_EQ(static_cast<uint8_t>(good[2]), 0x95);
    const std::string unframed = good.substr(0, 2) + good.substr(11);
    ASSERT_TRUE(ParsePickle(unframed, "unframed.pkl").ok());
    for (size_t n = 2; n < unframed.size(); ++n) {
      absl::Status s = ParsePickle(unframed.substr(0, n), "cut.pkl").status();
      EXPECT_THAT(s.message(), HasSubstr("cut.pkl: cannot read: truncated")) << n;
    }
  }
  for (size_t i = 0; i < good.size(); ++i) {
    for (char replacement : {'\x00', '\xff', '\x7f', 'N'}) {
      if (good[i] == replacement) continue;
      std::string corrupt = good;
      corrupt[i] = replacement;
      absl::StatusOr<Dataset> dataset = ParseTotoPickle(corrupt, "corrupt.pkl");
      if (!dataset.ok()) {
        EXPECT_THAT(dataset.status().message(), HasSubstr("corrupt.pkl: ")) << i;
      }
    }
  }
  TempDir dir;
  const std::string path = dir / "cut.pkl";
  WriteBytes(path, good.substr(0, good.size() / 2));
  EXPECT_THAT(LoadDataset(path).status().message(), HasSubstr(path + ": cannot read: truncated"));
}

INSTANTIATE_TEST_SUITE_P(Protocols, TotoProtocolTest, ::testing::Values(2, 4, 5),
                         [](const auto& info) { return "Protocol" + std::to_string(info.param); });

TEST(TotoPickleTest, JointDimAndImageRootOptions) {
  LoadOptions options;
  options.toto_joint_dim = 9;
  absl::StatusOr<Dataset> dataset = LoadDataset(TotoFixture(4), options);
  // Trajectory 1's observations have only 7 columns.
  EXPECT_THAT(dataset.status().message(),
              HasSubstr("toto_p4.pkl: trajectory 1: observations [2, 7], actions [2, 7] and "
                        "rewards [2] disagree"));
  options.toto_joint_dim = 3;
  options.toto_image_root = "/images";
  dataset = LoadDataset(TotoFixture(4), options);
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  EXPECT_EQ(dataset->trajectories[0].joint_dim, 3);
  EXPECT_THAT(dataset->trajectories[0].joints_at(2), ElementsAre(9, 9.5, 10));
  EXPECT_EQ(dataset->trajectories[0].frame_paths[0], "/images/cam/0_0.jpg");
  EXPECT_EQ(dataset->trajectories[0].frame_paths[2], "/abs/0_2.jpg");
  options.toto_joint_dim = -1;
  EXPECT_FALSE(LoadDataset(TotoFixture(4), options).ok());
}

TEST(TotoPickleTest, AHostileGlobalIsRefusedWithoutRunning) {
  const std::string marker = "/tmp/diffclone_dataset_test_owned";  // make_toto_fixtures.py's.
  fs::remove(marker);
  const std::string path = TotoDir() + "/evil_os_system.pkl";
  absl::StatusOr<Dataset> dataset = LoadDataset(path);
  EXPECT_EQ(dataset.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(dataset.status().message(),
              HasSubstr(path + ": refusing to unpickle os.system: only numpy arrays are allowed"));
  EXPECT_THAT(dataset.status().message(), HasSubstr("GLOBAL at offset 27"));
  EXPECT_FALSE(fs::exists(marker));
}

// ---------------------------------------------------------------------------------------------
// Pickles built opcode by opcode, protocol 4 without frames: what pickle.dump never writes.

class PickleBuilder {
 public:
  PickleBuilder() : bytes_("\x80\x04", 2) {}
  PickleBuilder& Op(char op) {
    bytes_ += op;
    return *this;
  }
  PickleBuilder& Raw(absl::string_view raw) {
    bytes_.append(raw.data(), raw.size());
    return *this;
  }
  PickleBuilder& Str(absl::string_view s) {  // SHORT_BINUNICODE
    return Op('\x8c').Op(static_cast<char>(s.size())).Raw(s);
  }
  PickleBuilder& Bytes(absl::string_view s) {  // BINBYTES
    Op('B');
    Le(s.size(), 4);
    return Raw(s);
  }
  PickleBuilder& Int(int32_t v) {  // BININT
    Op('J');
    return Le(static_cast<uint32_t>(v), 4);
  }
  PickleBuilder& Float(double v) {  // BINFLOAT, big-endian
    uint64_t bits;
    std::memcpy(&bits, &v, 8);
    Op('G');
    for (int i = 7; i >= 0; --i) bytes_ += static_cast<char>(bits >> (8 * i));
    return *this;
  }
  PickleBuilder& Global(absl::string_view module, absl::string_view name) {  // STACK_GLOBAL
    return Str(module).Str(name).Op('\x93');
  }
  PickleBuilder& Le(uint64_t v, int width) {
    for (int i = 0; i < width; ++i) bytes_ += static_cast<char>(v >> (8 * i));
    return *this;
  }
  // A list of `rows` lists of `cols` floats, value(r, c).
  template <typename F>
  PickleBuilder& Rows(int rows, int cols, F value) {
    Op(']').Op('(');
    for (int r = 0; r < rows; ++r) {
      Op(']').Op('(');
      for (int c = 0; c < cols; ++c) Float(value(r, c));
      Op('e');
    }
    return Op('e');
  }
  // A numpy array as protocol 5 writes it: _frombuffer(buffer, dtype, shape, 'C').
  PickleBuilder& Array(absl::string_view type, absl::string_view data, std::vector<int> shape,
                       absl::string_view order = "C", absl::string_view byte_order = "<") {
    Global("numpy.core.numeric", "_frombuffer").Op('(');
    Bytes(data).Global("numpy", "dtype").Str(type).Op('\x89').Op('\x88').Op('\x87').Op('R');
    Op('(').Int(3).Str(byte_order).Op('N').Op('N').Op('N').Int(-1).Int(-1).Int(0).Op('t');
    Op('b').Op('(');
    for (int d : shape) Int(d);
    return Op('t').Str(order).Op('t').Op('R');
  }
  std::string Stop() const { return bytes_ + "."; }
  std::string Unfinished() const { return bytes_; }

 private:
  std::string bytes_;
};

// [{"observations": rows x 7, "actions": rows x 7, "rewards": rows, "cam0c": rows paths}],
// with `extra` appended to the dict's items before SETITEMS.
std::string Trajectories(int rows, const std::function<void(PickleBuilder&)>& extra = nullptr) {
  PickleBuilder p;
  p.Op(']').Op('}').Op('(');
  p.Str("observations").Rows(rows, 7, [](int r, int c) { return r * 7 + c; });
  p.Str("actions").Rows(rows, 7, [](int r, int c) { return -(r * 7 + c); });
  p.Str("rewards").Op(']').Op('(');
  for (int r = 0; r < rows; ++r) p.Int(r);
  p.Op('e');
  p.Str("cam0c").Op(']').Op('(');
  for (int r = 0; r < rows; ++r) p.Str(absl::StrCat("f", r, ".jpg"));
  p.Op('e');
  if (extra) extra(p);
  return p.Op('u').Op('a').Stop();
}

absl::StatusOr<Dataset> LoadBytes(const TempDir& dir, const std::string& bytes) {
  const std::string path = dir / "built.pkl";
  WriteBytes(path, bytes);
  return LoadDataset(path);
}

TEST(TotoPickleTest, ListsOfListsAndPythonNumbersConvert) {
  TempDir dir;
  absl::StatusOr<Dataset> dataset = LoadBytes(dir, Trajectories(3));
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  const Trajectory& t = dataset->trajectories[0];
  EXPECT_THAT(t.joints_at(2), ElementsAre(14, 15, 16, 17, 18, 19, 20));
  EXPECT_THAT(t.actions_at(1), ElementsAre(-7, -8, -9, -10, -11, -12, -13));
  EXPECT_THAT(t.rewards, ElementsAre(0, 1, 2));
  EXPECT_EQ(t.frame_paths[1], dir / "f1.jpg");
}

TEST(TotoPickleTest, TrajectoryErrorsAreNamed) {
  TempDir dir;
  struct Case {
    std::string bytes, error;
  };
  const std::string eval_pickle =
      PickleBuilder().Global("builtins", "eval").Str("40+2").Op('\x85').Op('R').Stop();
  const std::vector<Case> cases = {
      {PickleBuilder().Int(1).Stop(), "expected a non-empty list of trajectory dicts"},
      {PickleBuilder().Op(']').Stop(), "expected a non-empty list of trajectory dicts"},
      {PickleBuilder().Op(']').Op(']').Op('a').Stop(), "trajectory 0: not a dict"},
      {PickleBuilder()
           .Op(']')
           .Op('}')
           .Str("observations")
           .Rows(1, 7, [](int, int) { return 0; })
           .Op('s')
           .Op('a')
           .Stop(),
       "trajectory 0: no 'actions'"},
      {Trajectories(2, [](PickleBuilder& p) { p.Str("rewards").Op(']'); }),
       "observations [2, 7], actions [2, 7] and rewards [0] disagree"},
      {Trajectories(2, [](PickleBuilder& p) { p.Str("cam0c").Op('N'); }),
       "trajectory 0: neither 'cam0c' image paths nor 'embeddings'"},
      {Trajectories(2, [](PickleBuilder& p) { p.Str("cam0c").Op(']').Str("a.jpg").Op('a'); }),
       "trajectory 0: 1 cam0c paths for 2 steps"},
      {Trajectories(2, [](PickleBuilder& p) { p.Str("cam0c").Op(']').Int(3).Op('a'); }),
       "'cam0c': item 0: expected a str, got int"},
      {Trajectories(
           2, [](PickleBuilder& p) { p.Str("embeddings").Rows(3, 4, [](int, int) { return 1; }); }),
       "trajectory 0: embeddings [3, 4] for 2 steps"},
      {Trajectories(
           2,
           [](PickleBuilder& p) {
             p.Str("observations").Op(']').Op('(').Op(']').Float(1).Op('a').Op(']').Op('e');
           }),
       "'observations': the nested sequences have an inhomogeneous shape"},
      {Trajectories(2, [](PickleBuilder& p) { p.Str("actions").Str("fast"); }),
       "'actions': expected numbers, got str"},
      {Trajectories(2,
                    [](PickleBuilder& p) {
                      p.Str("actions").Rows(2, 1, [](int, int) { return 0; }).Op('\x85');
                    }),
       "observations [2, 7], actions [1, 2, 1] and rewards [2] disagree"},
      {Trajectories(
           2, [](PickleBuilder& p) { p.Str("actions").Op(']').Int(1).Op('a').Int(2).Op('a'); }),
       "trajectory 0: actions [2] are not [H, action_dim]"},
      {eval_pickle, "refusing to unpickle builtins.eval: only numpy arrays are allowed"},
      {Trajectories(1,
                    [](PickleBuilder& p) {
                      p.Str("embeddings").Global("posix", "system").Str("id").Op('\x85').Op('R');
                    }),
       "refusing to unpickle posix.system"},
  };
  for (const Case& c : cases) {
    absl::StatusOr<Dataset> dataset = LoadBytes(dir, c.bytes);
    EXPECT_EQ(dataset.status().code(), absl::StatusCode::kInvalidArgument) << c.error;
    EXPECT_THAT(dataset.status().message(), HasSubstr(dir / "built.pkl: ")) << c.error;
    EXPECT_THAT(dataset.status().message(), HasSubstr(c.error));
  }
}

TEST(TotoPickleTest, NumPyArraysFromBuffersAndTheirErrors) {
  TempDir dir;
  std::string embeddings;
  for (int k = 0; k < 6; ++k) {
    const float v = k * 0.5f;
    embeddings.append(reinterpret_cast<const char*>(&v), 4);
  }
  absl::StatusOr<Dataset> dataset =
      LoadBytes(dir, Trajectories(2, [&](PickleBuilder& p) {
                  p.Str("embeddings").Array("f4", embeddings, {2, 3}, "F");
                }));
  ASSERT_TRUE(dataset.ok()) << dataset.status();
  // Column-major [2, 3]: element (r, c) is at c * 2 + r.
  EXPECT_THAT(dataset->trajectories[0].embeddings, ElementsAre(0, 1, 2, 0.5, 1.5, 2.5));

  const std::vector<std::pair<std::function<void(PickleBuilder&)>, std::string>> cases = {
      {[&](PickleBuilder& p) {
         p.Str("embeddings").Array("f4", embeddings, {2, 4});
       },
       "needs 32 data bytes, not 24"},
      {[&](PickleBuilder& p) {
         p.Str("embeddings").Array("f4", embeddings, {2, 3}, "C", ">");
       },
       "big-endian >f4 data is not supported"},
      {[&](PickleBuilder& p) {
         p.Str("embeddings").Array("c8", embeddings, {2, 3});
       },
       "unsupported dtype 'c8'"},
      {[&](PickleBuilder& p) {
         p.Str("embeddings").Array("f4", embeddings, {2, 3}, "K");
       },
       "order 'K'"},
  };
  for (const auto& [extra, error] : cases) {
    absl::Status s = LoadBytes(dir, Trajectories(2, extra)).status();
    EXPECT_THAT(s.message(), HasSubstr(error));
    EXPECT_THAT(s.message(), HasSubstr("built.pkl"));
  }
}

TEST(TotoPickleTest, SharedReferencesCannotExpandWithoutBound) {
  TempDir dir;
  // One 1000-float array referenced 70000 times: 7e7 values from a 150 KB file.
  const std::string data(4000, '\0');
  absl::StatusOr<Dataset> dataset =
      LoadBytes(dir, Trajectories(1, [&](PickleBuilder& p) {
                  p.Array("f4", data, {1000}).Op('\x94').Op('0');  // MEMOIZE as 0, POP
                  p.Str("embeddings").Op(']').Op('(');
                  for (int i = 0; i < 70000; ++i) p.Op('j').Le(0, 4);  // LONG_BINGET 0: the array.
                  p.Op('e');
                }));
  EXPECT_THAT(dataset.status().message(), HasSubstr("'embeddings': expands to more than"));
}

TEST(PickleReaderTest, RunsTheStackOpcodesAsPython) {
  // [d, d, (True, False, None, -2**63, 2**63 - 1, 255, 65535, -1.5), b'\x01'] where
  // d = {'k': 2} (the first 'k': 1 replaced); DUP, POP, POP_MARK, MEMOIZE and LONG1 on the way.
  PickleBuilder p;
  p.Op(']').Op('\x94').Op('(');                                       // list, memo 0, MARK
  p.Op('}').Op('\x94').Str("k").Int(1).Op('s');                       // d, memo 1, d['k'] = 1
  p.Str("k").Int(2).Op('s');                                          // d['k'] = 2
  p.Op('2').Op('(').Int(9).Int(9).Op('1');                            // DUP d, MARK 9 9 POP_MARK
  p.Op('(').Op('\x88').Op('\x89').Op('N');                            // MARK True False None
  p.Op('\x8a').Op('\x08').Raw(std::string("\0\0\0\0\0\0\0\x80", 8));  // LONG1 -2**63
  p.Op('\x8a').Op('\x09').Raw(std::string("\xff\xff\xff\xff\xff\xff\xff\x7f\x00", 9));
  p.Op('K').Op('\xff').Op('M').Raw("\xff\xff").Float(-1.5).Op('t');
  p.Bytes("\x01").Int(5).Op('0');  // b'\x01', 5 popped
  p.Op('e');                       // APPENDS onto the list
  absl::StatusOr<std::unique_ptr<PickleDocument>> doc = ParsePickle(p.Stop(), "ops.pkl");
  ASSERT_TRUE(doc.ok()) << doc.status();
  const PickleValue& root = (*doc)->root();
  ASSERT_EQ(root.kind, Kind::kList);
  ASSERT_EQ(root.items.size(), 4u);
  EXPECT_EQ(root.items[0], root.items[1]);  // The same dict, as pickle's memo shares it.
  ASSERT_EQ(root.items[0]->items.size(), 2u);
  EXPECT_EQ(root.items[0]->Get("k")->integer, 2);
  const PickleValue& t = *root.items[2];
  ASSERT_EQ(t.items.size(), 8u);
  EXPECT_TRUE(t.items[0]->boolean);
  EXPECT_FALSE(t.items[1]->boolean);
  EXPECT_EQ(t.items[2]->kind, Kind::kNone);
  EXPECT_EQ(t.items[3]->integer, INT64_MIN);
  EXPECT_EQ(t.items[4]->integer, INT64_MAX);
  EXPECT_EQ(t.items[5]->integer, 255);
  EXPECT_EQ(t.items[6]->integer, 65535);
  EXPECT_EQ(t.items[7]->real, -1.5);
  EXPECT_EQ(root.items[3]->text, "\x01");
}

TEST(PickleReaderTest, MalformedStreamsNameTheOffset) {
  const std::vector<std::pair<std::string, std::string>> cases = {
      {std::string("\x80\x01N.", 4), "not a pickle of protocol 2 to 5"},
      {"(lp0\n.", "not a pickle of protocol 2 to 5"},
      {PickleBuilder().Op('a').Stop(), "stack underflow (APPEND at offset 2)"},
      {PickleBuilder().Op('.').Stop(), "stack underflow (STOP at offset 2)"},
      {PickleBuilder().Op('N').Op('(').Op('\x85').Stop(), "stack underflow (TUPLE1 at offset 4)"},
      {PickleBuilder().Op('t').Stop(), "no MARK to pop (TUPLE at offset 2)"},
      {PickleBuilder().Op('h').Op('\x05').Stop(),
       "memo entry 5 was never stored (BINGET at offset 2)"},
      {PickleBuilder().Op('N').Op('N').Op('a').Stop(), "appending to a NoneType"},
      {PickleBuilder().Op('}').Op('(').Op('N').Op('u').Stop(), "an odd number of keys and values"},
      {PickleBuilder().Op('}').Op(']').Op('N').Op('s').Stop(), "unhashable dict key of type list"},
      {PickleBuilder().Op('\x8a').Op('\x09').Raw(std::string(8, '\0') + "\x01").Stop(),
       "integer does not fit in 64 bits (LONG1 at offset 2)"},
      {PickleBuilder().Op('\x8a').Op('\x08').Raw(std::string(7, '\0')).Unfinished(),
       "truncated: LONG1 at offset 2 needs 8 more bytes, 7 are left"},
      {PickleBuilder().Op('\x8c').Op('\x02').Raw("\xc3\x28").Stop(), "a str that is not UTF-8"},
      {PickleBuilder().Op('\x8e').Le(uint64_t{1} << 62, 8).Stop(),
       "truncated: BINBYTES8 at offset 2 needs 4611686018427387904 more bytes"},
      {PickleBuilder().Op('i').Raw("os\nsystem\n").Stop(), "does not run (INST at offset 2)"},
      {PickleBuilder().Op('P').Raw("0\n").Stop(), "(PERSID at offset 2)"},
      {PickleBuilder().Op('\x97').Stop(), "(NEXT_BUFFER at offset 2)"},
      {PickleBuilder().Op('\xf0').Stop(), "(unknown opcode 0xf0 at offset 2)"},
      {PickleBuilder().Op('c').Raw("os\nsys").Stop(), "truncated: GLOBAL at offset 2"},
      {PickleBuilder().Str("os").Int(1).Op('\x93').Stop(), "STACK_GLOBAL needs a str"},
      {PickleBuilder().Global("numpy", "ndarray").Op(')').Op('R').Stop(),
       "numpy.ndarray: cannot be called"},
      {PickleBuilder().Global("numpy", "dtype").Str("f4").Op('R').Stop(),
       "the arguments are a str"},
      {PickleBuilder().Op('N').Op(')').Op('R').Stop(), "cannot call a NoneType"},
      {PickleBuilder().Op(']').Op(')').Op('b').Stop(), "BUILD on a list"},
      {PickleBuilder()
           .Global("_codecs", "encode")
           .Str("\xc4\x80")
           .Str("latin1")
           .Op('\x86')
           .Op('R')
           .Stop(),
       "code point 256 is not latin-1"},
      {PickleBuilder().Global("_codecs", "encode").Str("x").Str("rot13").Op('\x86').Op('R').Stop(),
       "unsupported encoding 'rot13'"},
      {PickleBuilder().Global("\x1b[31mevil", "x").Stop(), "refusing to unpickle \\x1b[31mevil.x"},
      {PickleBuilder().Op('N').Stop().substr(0, 3),
       "truncated: the pickle ends at offset 3 without STOP"},
  };
  for (const auto& [bytes, error] : cases) {
    absl::Status s = ParsePickle(bytes, "bad.pkl").status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << error;
    EXPECT_THAT(s.message(), HasSubstr("bad.pkl: ")) << error;
    EXPECT_THAT(s.message(), HasSubstr(error));
  }
}

TEST(PickleReaderTest, SelfContainingListsStopAtTheDepthLimit) {
  // l = []; l.append(l): fine to hold, an error to convert (NumPy would also refuse it).
  const std::string bytes = PickleBuilder().Op(']').Op('\x94').Op('h').Op('\0').Op('a').Stop();
  absl::StatusOr<std::unique_ptr<PickleDocument>> doc = ParsePickle(bytes, "loop.pkl");
  ASSERT_TRUE(doc.ok()) << doc.status();
  const PickleValue& root = (*doc)->root();
  EXPECT_EQ(root.items[0], &root);
  ConversionBudget budget(1 << 20);
  EXPECT_THAT(AsFloatArray(root, budget).status().message(), HasSubstr("nested more than 32"));
}

TEST(PickleReaderTest, Protocol2BytesAndDTypeStateRoundTrip) {
  // _codecs.encode('\xe9\x00', 'latin1') -> b'\xe9\x00'; bytes() -> b''; a '<U2' dtype whose
  // state sets its itemsize; an ndarray from _reconstruct + BUILD.
  PickleBuilder p;
  p.Op('(');
  p.Global("_codecs", "encode").Str(std::string("\xc3\xa9\x00", 3)).Str("latin-1").Op('\x86');
  p.Op('R');
  p.Global("builtins", "bytes").Op(')').Op('R');
  p.Global("numpy.core.multiarray", "_reconstruct").Global("numpy", "ndarray").Int(0).Op('\x85');
  p.Bytes("b").Op('\x87').Op('R');
  p.Op('(').Int(1).Int(2).Op('\x85').Global("numpy", "dtype").Str("U1").Op('\x89').Op('\x88');
  p.Op('\x87').Op('R').Op('(').Int(3).Str("<").Op('N').Op('N').Op('N').Int(8).Int(4).Int(8);
  p.Op('t').Op('b').Op('\x89').Bytes(std::string("a\0\0\0b\0\0\0c\0\0\0\0\0\0\0", 16)).Op('t');
  p.Op('b').Op('t');
  absl::StatusOr<std::unique_ptr<PickleDocument>> doc = ParsePickle(p.Stop(), "p2.pkl");
  ASSERT_TRUE(doc.ok()) << doc.status();
  const PickleValue& root = (*doc)->root();
  ASSERT_EQ(root.items.size(), 3u);
  EXPECT_EQ(root.items[0]->text, absl::string_view("\xe9\x00", 2));
  EXPECT_EQ(root.items[1]->kind, Kind::kBytes);
  EXPECT_TRUE(root.items[1]->text.empty());
  ASSERT_EQ(root.items[2]->kind, Kind::kArray);
  EXPECT_EQ(root.items[2]->array->dtype.Name(), "<U2");
  ConversionBudget budget(100);
  absl::StatusOr<std::vector<std::string>> strings = AsStringList(*root.items[2], budget);
  ASSERT_TRUE(strings.ok()) << strings.status();
  EXPECT_THAT(*strings, ElementsAre("ab", "c"));
}

}  // namespace
}  // namespace diffclone::dataset
