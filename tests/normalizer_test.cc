// Both normalizer kinds on weights files built for the purpose (the exporter writes mean_std
// only; min_max is what Diffusion Policy's own checkpoints carry).
#include "model/normalizer.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "tests/test_util.h"

namespace diffclone {
namespace {

using ::testing::AllOf;
using ::testing::HasSubstr;

nlohmann::json SmallMetadata(const std::string& type) {
  return {{"format", "diffclone-weights"},
          {"layout",
           {{"joint_dim", 2},
            {"embedding_dim", 1},
            {"horizon", 2},
            {"action_dim", 2},
            {"execute_steps", 1},
            {"n_obs_steps", 2}}},
          {"encoder", {{"arch", "none"}}},
          {"unet", {{"input_dim", 2}, {"global_cond_dim", 6}, {"down_dims", {8}}}},
          {"normalizer", {{"type", type}}},
          {"scheduler", nlohmann::json::object()}};
}

// The statistics of SmallMetadata's mean_std tests.
const std::vector<std::pair<std::string, std::vector<float>>> kMeanStd = {
    {"normalizer.inp_mean", {1, 2, 3}},
    {"normalizer.inp_std", {2, 4, 0.5}},
    {"normalizer.out_mean", {0, 1, 2, 3}},
    {"normalizer.out_std", {1, 2, 3, 4}}};

class NormalizerTest : public ::testing::Test {
 protected:
  absl::StatusOr<Normalizer> Load(
      const nlohmann::json& meta,
      const std::vector<std::pair<std::string, std::vector<float>>>& t) {
    path_ = dir_.Write("normalizer.bin", testing::BuildWeightsFile(meta, t));
    absl::StatusOr<std::unique_ptr<WeightsFile>> file = WeightsFile::Open(path_);
    if (!file.ok()) return file.status();
    file_ = *std::move(file);
    absl::StatusOr<ModelConfig> config = ParseModelConfig(file_->metadata());
    if (!config.ok()) return config.status();
    return Normalizer::Load(*file_, *config);
  }
  testing::TempDir dir_;
  std::string path_;
  std::unique_ptr<WeightsFile> file_;
};

TEST_F(NormalizerTest, MeanStdTilesObservationStepsAndUnnormalizesTheFlatChunk) {
  absl::StatusOr<Normalizer> n = Load(SmallMetadata("mean_std"), kMeanStd);
  ASSERT_TRUE(n.ok()) << n.status();
  // Two samples of two observation steps of (2 joints + 1 embedding value).
  const float obs[12] = {3, 6, 4, 1, 2, 3, /**/ 5, 2, 3.5, -1, 10, 2};
  float out[12];
  n->NormalizeObservation(obs, 2, out);
  EXPECT_THAT(out, ::testing::ElementsAre(1, 1, 2, 0, 0, 0, 2, 0, 1, -1, 2, -2));
  const float x[8] = {1, 1, 1, 1, -1, 0, 0.5, 2};
  float a[8];
  n->UnnormalizeActions(x, 2, {}, a);
  EXPECT_THAT(a, ::testing::ElementsAre(1, 3, 5, 7, -1, 1, 3.5, 11));
}

TEST_F(NormalizerTest, MinMaxIsLinearPerFeatureAndInvertsForActions) {
  absl::StatusOr<Normalizer> n =
      Load(SmallMetadata("min_max"), {{"normalizer.obs.scale", {2, 0.5, 1}},
                                      {"normalizer.obs.offset", {-1, 0, 1}},
                                      {"normalizer.action.scale", {2, 4}},
                                      {"normalizer.action.offset", {1, -1}}});
  ASSERT_TRUE(n.ok()) << n.status();
  const float obs[6] = {1, 4, 0, 0, -2, 3};
  float out[6];
  n->NormalizeObservation(obs, 1, out);
  EXPECT_THAT(out, ::testing::ElementsAre(1, 2, 1, -1, -1, 4));
  // Actions: the inverse, (y - offset) / scale per action dimension over the horizon.
  const float y[4] = {3, 7, 1, -1};
  float a[4];
  n->UnnormalizeActions(y, 1, {}, a);
  EXPECT_THAT(a, ::testing::ElementsAre(1, 2, 0, 0));
}

TEST_F(NormalizerTest, RelativeActionsAreAddedToTheLatestObservedJoints) {
  nlohmann::json meta = SmallMetadata("mean_std");
  meta["layout"]["actions"] = "relative";
  absl::StatusOr<Normalizer> n = Load(meta, kMeanStd);
  ASSERT_TRUE(n.ok()) << n.status();
  // Two samples of two observation steps; the latest step's joints are (1, 2) and (-1, 10).
  const float obs[12] = {3, 6, 4, 1, 2, 3, /**/ 5, 2, 3.5, -1, 10, 2};
  const std::vector<float> origins = n->ActionOrigins(obs, 2);
  EXPECT_THAT(origins, ::testing::ElementsAre(1, 2, -1, 10));
  const float x[8] = {1, 1, 1, 1, -1, 0, 0.5, 2};
  float a[8];
  n->UnnormalizeActions(x, 2, origins, a);
  // The absolute test's chunks (1, 3, 5, 7 and -1, 1, 3.5, 11) plus each sample's joints.
  EXPECT_THAT(a, ::testing::ElementsAre(2, 5, 6, 9, -2, 11, 2.5, 21));
  // NormalizeActions inverts it, for a chunk's first rows, relative to that sample's origin.
  float back[4];
  n->NormalizeActions(a + 4, 4, std::span<const float>(origins).subspan(2), back);
  EXPECT_THAT(back, ::testing::ElementsAre(-1, 0, 0.5, 2));
  // Absolute files have no origins.
  absl::StatusOr<Normalizer> absolute = Load(SmallMetadata("mean_std"), kMeanStd);
  ASSERT_TRUE(absolute.ok()) << absolute.status();
  EXPECT_TRUE(absolute->ActionOrigins(obs, 2).empty());
}

TEST_F(NormalizerTest, IncrementsAreSummedUpFromTheFirstRow) {
  nlohmann::json meta = SmallMetadata("mean_std");
  meta["layout"]["actions"] = "increments";
  absl::StatusOr<Normalizer> n = Load(meta, kMeanStd);
  ASSERT_TRUE(n.ok()) << n.status();
  const float obs[12] = {3, 6, 4, 1, 2, 3, /**/ 5, 2, 3.5, -1, 10, 2};
  EXPECT_TRUE(n->ActionOrigins(obs, 2).empty());
  const float x[8] = {1, 1, 1, 1, -1, 0, 0.5, 2};
  float a[8];
  n->UnnormalizeActions(x, 2, {}, a);
  // Unnormalized rows (1, 3), (5, 7) and (-1, 1), (3.5, 11); row 1 adds to row 0.
  EXPECT_THAT(a, ::testing::ElementsAre(1, 3, 6, 10, -1, 1, 2.5, 12));
  float back[4];
  n->NormalizeActions(a + 4, 4, {}, back);
  EXPECT_THAT(back, ::testing::ElementsAre(-1, 0, 0.5, 2));
}

// Horizon 2: D = [[1, 1], [1, -1]] / sqrt(2), rows = D^T (mean + std * x).
TEST_F(NormalizerTest, DctCoefficientsAreTransformedBackToRows) {
  nlohmann::json meta = SmallMetadata("mean_std");
  meta["layout"]["actions"] = "dct";
  absl::StatusOr<Normalizer> n = Load(meta, kMeanStd);
  ASSERT_TRUE(n.ok()) << n.status();
  ASSERT_TRUE(n->dct());
  const float x[8] = {1, 1, 1, 1, -1, 0, 0.5, 2};
  float a[8];
  n->UnnormalizeActions(x, 2, {}, a);
  // Coefficients (1, 3), (5, 7) and (-1, 1), (3.5, 11).
  const float r = 1 / std::sqrt(2.0f);
  const float want[8] = {6 * r, 10 * r, -4 * r, -4 * r, 2.5f * r, 12 * r, -4.5f * r, -10 * r};
  for (int i = 0; i < 8; ++i) EXPECT_NEAR(a[i], want[i], 1e-5) << i;
  // The rows' space: targets minus the rows of x = 0 (coefficients (0, 1), (2, 3)).
  float rows[4];
  n->NormalizeActions(a + 4, 4, {}, rows);
  const float zero[4] = {2 * r, 4 * r, -2 * r, -2 * r};
  for (int i = 0; i < 4; ++i) EXPECT_NEAR(rows[i], a[4 + i] - zero[i], 1e-5) << i;
  // ... which RowsFromModel gives for the same x; MatchRows on every row gives x back.
  float from_x[4], back[4] = {0, 0, 0, 0};
  n->RowsFromModel(x + 4, from_x);
  const float hard[4] = {1, 1, 1, 1};
  n->MatchRows(from_x, hard, 4, back);
  for (int i = 0; i < 4; ++i) {
    EXPECT_NEAR(from_x[i], rows[i], 1e-5) << i;
    EXPECT_NEAR(back[i], x[4 + i], 1e-5) << i;
  }
  // On the first row only: that row is met, by the least change in the model's space, which
  // is along A^T (A[0][k] = D[k][0] std_k = std_k / sqrt(2)): the change of each coefficient
  // divided by its std is the same for both.
  float moved[4] = {1, 1, 1, 1};
  const float first[2] = {0.5f, -2};
  n->MatchRows(first, hard, 2, moved);
  float got[4];
  n->RowsFromModel(moved, got);
  EXPECT_NEAR(got[0], first[0], 1e-5);
  EXPECT_NEAR(got[1], first[1], 1e-5);
  const float stds[4] = {1, 2, 3, 4};  // kMeanStd's out_std, coefficient-major.
  for (int j = 0; j < 2; ++j) {
    EXPECT_NEAR((moved[j] - 1) / stds[j], (moved[2 + j] - 1) / stds[2 + j], 1e-5) << j;
    EXPECT_GT(std::abs(moved[j] - 1), 1e-3) << j;
  }
  // A soft row of weight w is pulled w of the way (one row alone: as a row-by-row blend).
  float pulled[4] = {1, 1, 1, 1}, start[4];
  n->RowsFromModel(pulled, start);
  const float soft[2] = {0.25f, 0.75f};
  n->MatchRows(first, soft, 2, pulled);
  n->RowsFromModel(pulled, got);
  for (int j = 0; j < 2; ++j) {
    EXPECT_NEAR(got[j], start[j] + soft[j] * (first[j] - start[j]), 1e-5) << j;
  }
  // After a hard row, a soft row of weight w is pulled w of the way from where the hard row
  // alone would put it.
  const float both[4] = {0.5f, -2, 3, 1};
  float after_hard[4] = {1, 1, 1, 1}, mixed[4] = {1, 1, 1, 1}, hard_rows[4], mixed_rows[4];
  n->MatchRows(both, hard, 2, after_hard);
  n->RowsFromModel(after_hard, hard_rows);
  const float hard_then_soft[4] = {1, 1, 0.25f, 0.5f};
  n->MatchRows(both, hard_then_soft, 4, mixed);
  n->RowsFromModel(mixed, mixed_rows);
  for (int j = 0; j < 2; ++j) {
    EXPECT_NEAR(mixed_rows[j], both[j], 1e-5) << j;
    EXPECT_NEAR(mixed_rows[2 + j],
                hard_rows[2 + j] + hard_then_soft[2 + j] * (both[2 + j] - hard_rows[2 + j]), 1e-5)
        << j;
  }
  // MeetRows: the hard rows exactly, the difference of the last carried into the rows after
  // it, faded by 0.5 (1 + cos(pi t / kMeetFadeRows)) for the t-th.
  float met[4] = {1, 1, 1, 1}, before[4], after[4];
  n->RowsFromModel(met, before);
  n->MeetRows(first, 2, met);
  n->RowsFromModel(met, after);
  const double fade = 0.5 * (1 + std::cos(M_PI / Normalizer::kMeetFadeRows));
  for (int j = 0; j < 2; ++j) {
    EXPECT_NEAR(after[j], first[j], 1e-5) << j;
    EXPECT_NEAR(after[2 + j], before[2 + j] + fade * (first[j] - before[j]), 1e-5) << j;
  }
  // Other layouts are row by row.
  absl::StatusOr<Normalizer> absolute = Load(SmallMetadata("mean_std"), kMeanStd);
  ASSERT_TRUE(absolute.ok()) << absolute.status();
  EXPECT_FALSE(absolute->dct());
}

// 'dct_relative': the rows of 'dct', plus the latest observed joints; NormalizeActions takes
// them off again before the rows' space.
TEST_F(NormalizerTest, DctRelativeRowsAreAddedToTheLatestObservedJoints) {
  nlohmann::json meta = SmallMetadata("mean_std");
  meta["layout"]["actions"] = "dct";
  absl::StatusOr<Normalizer> dct = Load(meta, kMeanStd);
  meta["layout"]["actions"] = "dct_relative";
  absl::StatusOr<Normalizer> n = Load(meta, kMeanStd);
  ASSERT_TRUE(dct.ok() && n.ok()) << dct.status() << n.status();
  ASSERT_TRUE(n->dct());
  const float obs[12] = {3, 6, 4, 1, 2, 3, /**/ 5, 2, 3.5, -1, 10, 2};
  const std::vector<float> origins = n->ActionOrigins(obs, 2);
  EXPECT_THAT(origins, ::testing::ElementsAre(1, 2, -1, 10));
  const float x[8] = {1, 1, 1, 1, -1, 0, 0.5, 2};
  float a[8], absolute[8];
  n->UnnormalizeActions(x, 2, origins, a);
  dct->UnnormalizeActions(x, 2, {}, absolute);
  for (int i = 0; i < 8; ++i) EXPECT_NEAR(a[i], absolute[i] + origins[(i / 4) * 2 + i % 2], 1e-5);
  float rows[4], absolute_rows[4];
  n->NormalizeActions(a + 4, 4, std::span<const float>(origins).subspan(2), rows);
  dct->NormalizeActions(absolute + 4, 4, {}, absolute_rows);
  for (int i = 0; i < 4; ++i) EXPECT_NEAR(rows[i], absolute_rows[i], 1e-5) << i;
}

TEST_F(NormalizerTest, DctNeedsStatisticsPerChunkValue) {
  nlohmann::json meta = SmallMetadata("min_max");
  meta["layout"]["actions"] = "dct";
  absl::StatusOr<Normalizer> n = Load(meta, {{"normalizer.obs.scale", {1, 2, 3}},
                                             {"normalizer.obs.offset", {0, 0, 0}},
                                             {"normalizer.action.scale", {1, 2}},
                                             {"normalizer.action.offset", {0, 0}}});
  EXPECT_THAT(n.status().message(), HasSubstr("layout.actions 'dct'"));
  EXPECT_THAT(n.status().message(), HasSubstr("'mean_std'"));
}

TEST_F(NormalizerTest, RelativeActionsNeedAJointPerAction) {
  nlohmann::json meta = SmallMetadata("mean_std");
  meta["layout"]["actions"] = "sideways";
  EXPECT_THAT(ParseModelConfig(meta).status().message(), HasSubstr("layout.actions"));
  meta["layout"]["actions"] = "relative";
  meta["layout"]["action_dim"] = 3;
  meta["unet"]["input_dim"] = 3;
  EXPECT_THAT(ParseModelConfig(meta).status().message(), HasSubstr("action_dim 3 > joint_dim 2"));
  meta["layout"]["actions"] = "dct_relative";
  EXPECT_THAT(ParseModelConfig(meta).status().message(),
              AllOf(HasSubstr("'dct_relative'"), HasSubstr("action_dim 3 > joint_dim 2")));
}

TEST_F(NormalizerTest, BadStatisticsAreNamed) {
  absl::StatusOr<Normalizer> zero =
      Load(SmallMetadata("mean_std"), {{"normalizer.inp_mean", {1, 2, 3}},
                                       {"normalizer.inp_std", {2, 0, 1}},
                                       {"normalizer.out_mean", {0, 1, 2, 3}},
                                       {"normalizer.out_std", {1, 2, 3, 4}}});
  EXPECT_THAT(zero.status().message(), HasSubstr("'normalizer.inp_std'[1] is 0"));
  absl::StatusOr<Normalizer> nan =
      Load(SmallMetadata("mean_std"), {{"normalizer.inp_mean", {1, std::nanf(""), 3}},
                                       {"normalizer.inp_std", {2, 1, 1}},
                                       {"normalizer.out_mean", {0, 1, 2, 3}},
                                       {"normalizer.out_std", {1, 2, 3, 4}}});
  EXPECT_THAT(nan.status().message(), HasSubstr("'normalizer.inp_mean'[1] is not finite"));
  absl::StatusOr<Normalizer> shape =
      Load(SmallMetadata("mean_std"), {{"normalizer.inp_mean", {1, 2}},
                                       {"normalizer.inp_std", {2, 1, 1}},
                                       {"normalizer.out_mean", {0, 1, 2, 3}},
                                       {"normalizer.out_std", {1, 2, 3, 4}}});
  EXPECT_THAT(shape.status().message(),
              HasSubstr("'normalizer.inp_mean' has shape [2], expected [3]"));
  absl::StatusOr<Normalizer> missing = Load(SmallMetadata("min_max"), {});
  EXPECT_THAT(missing.status().message(), HasSubstr("'normalizer.obs.scale' is missing"));
}

}  // namespace
}  // namespace diffclone
