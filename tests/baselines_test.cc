// The paper's baselines (docs/baselines.md) as Policies: BC (an MLP) and VINN (kernel-weighted
// nearest neighbours) against the PyTorch/numpy reference (tests/fixtures.md, tiny), their
// metadata checks, VINN's search on edge cases and at 40k keys, and their speed.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <functional>
#include <limits>
#include <numeric>
#include <random>
#include <tuple>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "model/policy.h"
#include "tests/test_util.h"

namespace diffclone {
namespace {

using nlohmann::json;
using ::testing::HasSubstr;

constexpr int kJoints = 7, kHorizon = 16, kActionDim = 7, kChunk = kHorizon * kActionDim;

std::string Tiny(const std::string& file) { return testing::FixtureDir("tiny") + "/" + file; }

absl::StatusOr<std::unique_ptr<Policy>> LoadBytes(const std::string& bytes,
                                                  const std::string& name) {
  const std::string path = ::testing::TempDir() + "/baselines_" + name + ".bin";
  testing::WriteFile(path, bytes);
  return Policy::Load(path);
}

// A weights file of 2-D (or 1-D) f32 tensors: BuildWeightsFile, with the shapes set.
std::string BuildFile(
    json meta, const std::vector<std::tuple<std::string, Shape, std::vector<float>>>& tensors) {
  std::vector<std::pair<std::string, std::vector<float>>> flat;
  for (const auto& [name, shape, values] : tensors) flat.emplace_back(name, values);
  const std::string bytes = testing::BuildWeightsFile(meta, flat);
  json m = testing::WeightsMetadata(bytes);
  for (size_t i = 0; i < tensors.size(); ++i) m["tensors"][i]["shape"] = std::get<1>(tensors[i]);
  return testing::WithWeightsMetadata(bytes, m);
}

// A VINN file without an encoder: `keys` [n, dim], `values` [n, kChunk].
json VinnMeta(int n, int dim, int k) {
  return {{"format", "diffclone-weights"},
          {"task", "vinn"},
          {"version", "1"},
          {"layout",
           {{"joint_dim", kJoints},
            {"embedding_dim", dim},
            {"horizon", kHorizon},
            {"action_dim", kActionDim},
            {"execute_steps", 8},
            {"image_size", 224},
            {"n_obs_steps", 1}}},
          {"encoder", {{"arch", "none"}, {"head", "none"}, {"output_dim", dim}}},
          {"policy", {{"kind", "vinn"}, {"k", k}, {"num_keys", n}}}};
}
std::string VinnFile(int n, int dim, int k, const std::vector<float>& keys,
                     const std::vector<float>& values) {
  return BuildFile(VinnMeta(n, dim, k),
                   {{"vinn.keys", {n, dim}, keys}, {"vinn.values", {n, kChunk}, values}});
}

// Observations [batch, joints + embedding] for a Policy without an encoder.
std::vector<float> Observations(const std::vector<float>& embeddings, int dim) {
  const int batch = static_cast<int>(embeddings.size()) / dim;
  std::vector<float> obs;
  for (int b = 0; b < batch; ++b) {
    for (int j = 0; j < kJoints; ++j) obs.push_back(0.1f * j - b);
    obs.insert(obs.end(), embeddings.begin() + b * dim, embeddings.begin() + (b + 1) * dim);
  }
  return obs;
}

std::vector<float> RunPolicy(const Policy& policy, const std::vector<float>& obs,
                             const DenoiseOptions& options = {}) {
  const int batch = static_cast<int>(obs.size()) / policy.observation_size();
  std::vector<float> actions(size_t(batch) * policy.chunk_size());
  absl::Status s = policy.Denoise(obs.data(), batch, options, {}, actions.data());
  EXPECT_TRUE(s.ok()) << s;
  return actions;
}

// --- Parity with the reference -------------------------------------------------------------

TEST(BaselineParity, BcMatchesPyTorch) {
  absl::StatusOr<std::unique_ptr<Policy>> loaded = Policy::Load(Tiny("model_bc.bin"));
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const Policy& policy = **loaded;
  EXPECT_EQ(policy.kind(), PolicyKind::kBcMlp);
  EXPECT_TRUE(policy.is_deterministic());
  EXPECT_EQ(policy.config().policy.hidden_dims, (std::vector<int>{64, 48}));
  ASSERT_NE(policy.bc_mlp(), nullptr);
  EXPECT_EQ(policy.bc_mlp()->input_dim(), kJoints + 32);
  EXPECT_EQ(policy.bc_mlp()->output_dim(), kChunk);
  const NpyArray obs = testing::LoadNpy(Tiny("ref/baseline_obs.npy"));
  const NpyArray expected = testing::LoadNpy(Tiny("ref/bc_actions.npy"));
  ASSERT_EQ(obs.shape, (Shape{3, policy.observation_size()}));
  const std::vector<float> actions = RunPolicy(policy, obs.f32);
  const double err = testing::MaxRelativeError(actions, expected.f32);
  std::printf("[tiny model_bc.bin] max relative error %.3g\n", err);
  EXPECT_LE(err, 1e-5);
  // One at a time gives the batch's chunks (the GEMM's column count changes nothing that
  // matters).
  for (int b = 0; b < 3; ++b) {
    const std::vector<float> one = RunPolicy(
        policy, std::vector<float>(obs.f32.begin() + b * policy.observation_size(),
                                   obs.f32.begin() + (b + 1) * policy.observation_size()));
    EXPECT_LE(testing::MaxRelativeError(
                  one, std::span<const float>(expected.f32).subspan(b * kChunk, kChunk)),
              1e-5);
  }
}

TEST(BaselineParity, VinnMatchesNumpy) {
  absl::StatusOr<std::unique_ptr<Policy>> loaded = Policy::Load(Tiny("model_vinn.bin"));
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const Policy& policy = **loaded;
  EXPECT_EQ(policy.kind(), PolicyKind::kVinn);
  ASSERT_NE(policy.vinn(), nullptr);
  EXPECT_EQ(policy.vinn()->k(), 5);
  EXPECT_EQ(policy.vinn()->num_keys(), 7 * 12 + 500);
  const NpyArray obs = testing::LoadNpy(Tiny("ref/baseline_obs.npy"));
  const NpyArray expected = testing::LoadNpy(Tiny("ref/vinn_actions.npy"));
  const NpyArray neighbours = testing::LoadNpy(Tiny("ref/vinn_neighbours.npy"));
  const NpyArray weights = testing::LoadNpy(Tiny("ref/vinn_weights.npy"));
  ASSERT_EQ(neighbours.shape, (Shape{3, 5}));
  const std::vector<float> actions = RunPolicy(policy, obs.f32);
  const double err = testing::MaxRelativeError(actions, expected.f32);
  std::printf("[tiny model_vinn.bin] max relative error %.3g\n", err);
  EXPECT_LE(err, 1e-5);
  const int stride = policy.observation_size();
  for (int b = 0; b < 3; ++b) {
    const std::vector<Vinn::Neighbour> got =
        policy.vinn()->Neighbours(obs.f32.data() + b * stride + kJoints);
    ASSERT_EQ(got.size(), 5u);
    for (int i = 0; i < 5; ++i) {
      EXPECT_EQ(got[i].index, neighbours.i64[b * 5 + i]) << "query " << b << " neighbour " << i;
      EXPECT_NEAR(got[i].weight, weights.f32[b * 5 + i], 1e-6);
    }
    // The weights are not uniform: the test would not see a wrong kernel otherwise.
    EXPECT_GT(got.front().weight, 1.5 * got.back().weight);
  }
}

// The server's path: images decoded, preprocessed and encoded in C++, joints appended, the
// head; against the reference heads on the reference encoder's keypoints.
TEST(BaselineParity, EndToEndFromImages) {
  const NpyArray obs = testing::LoadNpy(Tiny("ref/baseline_obs.npy"));
  for (const char* file : {"model_bc.bin", "model_vinn.bin"}) {
    SCOPED_TRACE(file);
    absl::StatusOr<std::unique_ptr<Policy>> loaded = Policy::Load(Tiny(file));
    ASSERT_TRUE(loaded.ok()) << loaded.status();
    const Policy& policy = **loaded;
    ASSERT_TRUE(policy.has_encoder());
    std::vector<RgbImage> images;
    for (const char* name : {"rocket_640x480.jpg", "coffee_320x240.png", "chelsea_500x333.jpg"}) {
      absl::StatusOr<RgbImage> image = DecodeImage(testing::ReadFile(Tiny("images/") + name));
      ASSERT_TRUE(image.ok()) << name << ": " << image.status();
      images.push_back(*std::move(image));
    }
    std::vector<RgbImageView> views(images.begin(), images.end());
    std::vector<float> embeddings(3 * 32);
    ASSERT_TRUE(policy.Encode(views, embeddings.data()).ok());
    std::vector<float> own = obs.f32;
    const int stride = policy.observation_size();
    for (int b = 0; b < 3; ++b) {
      std::copy(embeddings.begin() + b * 32, embeddings.begin() + (b + 1) * 32,
                own.begin() + b * stride + kJoints);
    }
    const NpyArray expected = testing::LoadNpy(
        Tiny(file == std::string("model_bc.bin") ? "ref/bc_actions.npy" : "ref/vinn_actions.npy"));
    const double err = testing::MaxRelativeError(RunPolicy(policy, own), expected.f32);
    std::printf("[tiny %s from images] max relative error %.3g\n", file, err);
    EXPECT_LE(err, 1e-4);
  }
}

TEST(BaselinePolicy, SamplingOptionsAndNoiseAreIgnored) {
  absl::StatusOr<std::unique_ptr<Policy>> loaded = Policy::Load(Tiny("model_bc.bin"));
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const Policy& policy = **loaded;
  const NpyArray obs = testing::LoadNpy(Tiny("ref/baseline_obs.npy"));
  const std::vector<float> base = RunPolicy(policy, obs.f32);
  EXPECT_TRUE(policy.ValidateOptions({SchedulerKind::kDdim, 100000, 7.0}).ok());
  EXPECT_EQ(RunPolicy(policy, obs.f32, {SchedulerKind::kDdim, 100000, 7.0}), base);
  std::vector<SampleInputs> noise(3);
  noise[0].seed = 99;
  std::vector<float> actions(base.size());
  ASSERT_TRUE(policy.Denoise(obs.f32.data(), 3, {}, noise, actions.data()).ok());
  EXPECT_EQ(actions, base);
  // A noise list of another length than the batch is still a caller's bug.
  EXPECT_FALSE(policy.Denoise(obs.f32.data(), 3, {}, {noise.data(), 2}, actions.data()).ok());
  std::vector<float> bad = obs.f32;
  bad[kJoints + 3] = std::nanf("");
  absl::Status s = policy.Denoise(bad.data(), 3, {}, {}, actions.data());
  EXPECT_THAT(s.message(), HasSubstr("not finite"));
}

// --- Metadata checks -----------------------------------------------------------------------

TEST(BaselineConfig, InconsistentFilesAreRefused) {
  const std::string bc = testing::ReadFile(Tiny("model_bc.bin"));
  const std::string vinn = testing::ReadFile(Tiny("model_vinn.bin"));
  ASSERT_FALSE(bc.empty());
  ASSERT_FALSE(vinn.empty());
  struct Case {
    const std::string* file;
    std::function<void(json&)> edit;
    std::string message;
  };
  const std::vector<Case> cases = {
      {&bc, [](json& m) { m["policy"]["kind"] = "transformer"; },
       "'policy.kind' = 'transformer' is not one of: diffusion, bc_mlp, vinn"},
      {&bc, [](json& m) { m["policy"]["k"] = 3; },
       "'policy.k' is not a field of policy.kind 'bc_mlp'"},
      {&bc,
       [](json& m) {
         m["unet"] = {{"input_dim", 7}};
       },
       "section 'unet' belongs to diffusion policies, but policy.kind is 'bc_mlp'"},
      {&vinn, [](json& m) { m["scheduler"] = json::object(); },
       "section 'scheduler' belongs to diffusion policies, but policy.kind is 'vinn'"},
      {&bc,
       [](json& m) {
         m["policy"]["hidden_dims"] = {64, 40};
       },
       "bc_mlp.layers.1.weight"},
      {&bc,
       [](json& m) {
         m["policy"]["hidden_dims"] = {64, 48, 30};
       },
       "bc_mlp.layers.2.weight"},
      {&bc, [](json& m) { m["policy"]["hidden_dims"] = "64"; }, "'policy.hidden_dims' must be"},
      {&bc, [](json& m) { m["layout"]["n_obs_steps"] = 2; }, "conditions on one observation"},
      {&vinn, [](json& m) { m["policy"]["k"] = 585; }, "'policy.k' = 585 exceeds"},
      {&vinn, [](json& m) { m["policy"]["k"] = 0; }, "'policy.k' = 0 is outside [1, 4096]"},
      {&vinn, [](json& m) { m["policy"].erase("num_keys"); },
       "are required for policy.kind 'vinn'"},
      {&vinn, [](json& m) { m["policy"]["num_keys"] = 500; }, "vinn.keys"},
      {&vinn,
       [](json& m) {
         m["normalizer"] = {{"type", "mean_std"}};
       },
       "section 'normalizer' is not used by policy.kind 'vinn'"},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.message);
    json meta = testing::WeightsMetadata(*c.file);
    c.edit(meta);
    absl::StatusOr<std::unique_ptr<Policy>> p =
        LoadBytes(testing::WithWeightsMetadata(*c.file, meta), "bad");
    ASSERT_FALSE(p.ok());
    EXPECT_THAT(p.status().message(), HasSubstr(c.message));
  }
  // A tensor the kind does not use (VINN has no normalizer): the file and the configuration
  // disagree.
  absl::StatusOr<std::unique_ptr<Policy>> extra = LoadBytes(
      BuildFile(VinnMeta(2, 3, 1), {{"vinn.keys", {2, 3}, std::vector<float>(6, 0.5f)},
                                    {"vinn.values", {2, kChunk}, std::vector<float>(2 * kChunk)},
                                    {"normalizer.inp_mean", {10}, std::vector<float>(10)}}),
      "extra");
  ASSERT_FALSE(extra.ok());
  EXPECT_THAT(extra.status().message(), HasSubstr("normalizer.inp_mean"));
}

TEST(BaselineConfig, NonFiniteKeysAreRefused) {
  std::vector<float> keys(4 * 3, 0.5f), values(4 * kChunk, 1.0f);
  keys[7] = std::numeric_limits<float>::infinity();
  absl::StatusOr<std::unique_ptr<Policy>> p = LoadBytes(VinnFile(4, 3, 2, keys, values), "inf");
  ASSERT_FALSE(p.ok());
  EXPECT_THAT(p.status().message(), HasSubstr("'vinn.keys'[2, 1] is not finite"));
}

// --- VINN's search ------------------------------------------------------------------------

TEST(VinnSearch, TiesGoToTheLowerIndexAndWeightsAreExpMinusD2) {
  // Keys on a line; the query at 0 has neighbours at 0, then 1 and -1 (a tie: 1 and 2), then 2.
  const int n = 5, dim = 1;
  const std::vector<float> keys = {0.0f, 1.0f, -1.0f, 2.0f, 40.0f};
  std::vector<float> values(n * kChunk);
  for (int i = 0; i < n; ++i) std::fill_n(values.begin() + i * kChunk, kChunk, float(10 * i));
  absl::StatusOr<std::unique_ptr<Policy>> p = LoadBytes(VinnFile(n, dim, 2, keys, values), "ties");
  ASSERT_TRUE(p.ok()) << p.status();
  const float query = 0.0f;
  std::vector<Vinn::Neighbour> nb = (*p)->vinn()->Neighbours(&query);
  ASSERT_EQ(nb.size(), 2u);
  EXPECT_EQ(nb[0].index, 0);
  EXPECT_EQ(nb[1].index, 1);  // not 2: the tie goes to the lower index
  EXPECT_NEAR(nb[0].weight, 1 / (1 + std::exp(-1.0)), 1e-12);
  const std::vector<float> actions = RunPolicy(**p, Observations({query}, dim));
  EXPECT_NEAR(actions[0], 10 * std::exp(-1.0) / (1 + std::exp(-1.0)), 1e-5);

  // Far from every key, exp(-d^2) alone would underflow to 0/0; shifted, it is the nearest
  // key's chunk (the next is 2 * 38 + 1 = 77 further in d^2).
  const float far = 39.0f;
  const std::vector<float> far_actions = RunPolicy(**p, Observations({far}, dim));
  for (float a : far_actions) EXPECT_NEAR(a, 40.0f, 1e-4);
}

// 40,000 keys of 64 dims (e.g. 200 demonstrations of 200 frames, spatial-softmax embeddings):
// the k nearest match a brute-force search in double, and the time for one observation.
TEST(VinnSearch, FortyThousandKeysMatchBruteForce) {
  const int n = 40000, dim = 64, k = 5;
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> uniform(-1.0f, 1.0f);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> keys(size_t(n) * dim), values(size_t(n) * kChunk);
  for (float& v : keys) v = uniform(rng);
  for (float& v : values) v = normal(rng);
  absl::StatusOr<std::unique_ptr<Policy>> loaded =
      LoadBytes(VinnFile(n, dim, k, keys, values), "40k");
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const Policy& policy = **loaded;

  const int queries = 16;
  std::vector<float> emb(size_t(queries) * dim);
  for (int q = 0; q < queries; ++q) {
    // Near a key (several keys close by for some), or anywhere.
    const int near = (q * 2477) % n;
    for (int d = 0; d < dim; ++d) {
      emb[q * dim + d] =
          q % 4 == 3 ? uniform(rng) : keys[size_t(near) * dim + d] + 0.1f * normal(rng);
    }
  }
  const std::vector<float> obs = Observations(emb, dim);
  const std::vector<float> batched = RunPolicy(policy, obs);
  for (int q = 0; q < queries; ++q) {
    std::vector<std::pair<double, int>> all(n);
    for (int i = 0; i < n; ++i) {
      double d2 = 0;
      for (int d = 0; d < dim; ++d) {
        const double diff = double{emb[q * dim + d]} - keys[size_t(i) * dim + d];
        d2 += diff * diff;
      }
      all[i] = {d2, i};
    }
    std::partial_sort(all.begin(), all.begin() + k, all.end());
    const std::vector<Vinn::Neighbour> got = policy.vinn()->Neighbours(emb.data() + q * dim);
    std::vector<double> expected(kChunk, 0.0);
    double total = 0;
    for (int i = 0; i < k; ++i) {
      EXPECT_EQ(got[i].index, all[i].second) << "query " << q;
      const double w = std::exp(-(all[i].first - all[0].first));
      total += w;
      for (int j = 0; j < kChunk; ++j)
        expected[j] += w * values[size_t(all[i].second) * kChunk + j];
    }
    for (int j = 0; j < kChunk; ++j) {
      EXPECT_NEAR(batched[q * kChunk + j], expected[j] / total, 1e-5) << "query " << q;
    }
  }
}

TEST(BcMlpTest, PaperSizedMlpLoadsAndRuns) {
  // TOTO's size: 2055 inputs (7 joints + a 2048-d MoCo embedding), 512-512 hidden, 112 out.
  const int in = kJoints + 2048, hidden = 512;
  std::mt19937 rng(3);
  std::normal_distribution<float> normal(0.0f, 0.02f);
  auto random = [&](size_t count) {
    std::vector<float> v(count);
    for (float& x : v) x = normal(rng);
    return v;
  };
  json meta = VinnMeta(1, 2048, 1);
  meta["policy"] = {{"kind", "bc_mlp"}, {"hidden_dims", {hidden, hidden}}};
  meta["normalizer"] = {{"type", "mean_std"}};
  const std::string bytes =
      BuildFile(meta, {{"bc_mlp.layers.0.weight", {hidden, in}, random(size_t(hidden) * in)},
                       {"bc_mlp.layers.0.bias", {hidden}, random(hidden)},
                       {"bc_mlp.layers.1.weight", {hidden, hidden}, random(hidden * hidden)},
                       {"bc_mlp.layers.1.bias", {hidden}, random(hidden)},
                       {"bc_mlp.layers.2.weight", {kChunk, hidden}, random(kChunk * hidden)},
                       {"bc_mlp.layers.2.bias", {kChunk}, random(kChunk)},
                       {"normalizer.inp_mean", {in}, std::vector<float>(in, 0.0f)},
                       {"normalizer.inp_std", {in}, std::vector<float>(in, 1.0f)},
                       {"normalizer.out_mean", {kChunk}, std::vector<float>(kChunk, 0.0f)},
                       {"normalizer.out_std", {kChunk}, std::vector<float>(kChunk, 1.0f)}});
  absl::StatusOr<std::unique_ptr<Policy>> loaded = LoadBytes(bytes, "bc_big");
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  EXPECT_EQ((*loaded)->bc_mlp()->num_parameters(),
            int64_t{hidden} * (in + 1) + hidden * (hidden + 1) + kChunk * (hidden + 1));
  // Its speed is bench/model_bench's to measure (--weights on such a file).
  std::vector<float> obs = random(in), actions(kChunk, std::nanf(""));
  ASSERT_TRUE((*loaded)->Denoise(obs.data(), 1, {}, {}, actions.data()).ok());
  for (float a : actions) EXPECT_TRUE(std::isfinite(a));
}

}  // namespace
}  // namespace diffclone
