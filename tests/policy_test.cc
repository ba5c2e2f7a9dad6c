// The whole sampling loop against the PyTorch reference pipeline (tests/fixtures.md), the
// diffclone_infer CLI, and the model-level checks on inconsistent weights files.
#include "model/policy.h"

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "model/gemm.h"
#include "tests/harness.h"

namespace diffclone {
namespace {

using ::testing::HasSubstr;

struct Reference {
  NpyArray obs, ddim_noise, ddim_actions, ddpm_noise, ddpm_step_noise, ddpm_actions;
};

Reference LoadReference(const std::string& dir) {
  return {testing::LoadNpy(dir + "/ref/policy_obs.npy"),
          testing::LoadNpy(dir + "/ref/ddim_noise.npy"),
          testing::LoadNpy(dir + "/ref/ddim_actions.npy"),
          testing::LoadNpy(dir + "/ref/ddpm_noise.npy"),
          testing::LoadNpy(dir + "/ref/ddpm_step_noise.npy"),
          testing::LoadNpy(dir + "/ref/ddpm_actions.npy")};
}

// Relative error of the unnormalized chunk against the reference, in the model's own
// (z-scored) action space so that large action means do not hide errors.
void ExpectSamplerParity(const std::string& size, const std::string& file, double bound) {
  const std::string dir = testing::FixtureDir(size);
  absl::StatusOr<std::unique_ptr<Policy>> policy = Policy::Load(dir + "/" + file);
  ASSERT_TRUE(policy.ok()) << policy.status();
  const Reference ref = LoadReference(dir);
  const int batch = static_cast<int>(ref.obs.shape[0]);
  ASSERT_EQ(ref.obs.shape[1], (*policy)->observation_size());
  const int n = (*policy)->chunk_size();

  for (bool ddim : {true, false}) {
    SCOPED_TRACE(ddim ? "DDIM-10" : "DDPM-50");
    const DenoiseOptions options{ddim ? SchedulerKind::kDdim : SchedulerKind::kDdpm, ddim ? 10 : 50,
                                 0.0};
    const NpyArray& x_t = ddim ? ref.ddim_noise : ref.ddpm_noise;
    const NpyArray& expected = ddim ? ref.ddim_actions : ref.ddpm_actions;
    std::vector<SampleInputs> noise(batch);
    std::vector<std::vector<float>> rows(batch);
    for (int b = 0; b < batch; ++b) {
      noise[b].initial_noise = std::span<const float>(x_t.f32).subspan(b * n, n);
      if (!ddim) {
        // ddpm_step_noise is [steps, batch, n]: gather this sample's rows.
        for (int s = 0; s < 50; ++s) {
          const float* src = ref.ddpm_step_noise.f32.data() + (int64_t{s} * batch + b) * n;
          rows[b].insert(rows[b].end(), src, src + n);
        }
        noise[b].step_noise = rows[b];
      }
    }
    std::vector<float> actions(int64_t{batch} * n);
    absl::Status s = (*policy)->Denoise(ref.obs.f32.data(), batch, options, noise, actions.data());
    ASSERT_TRUE(s.ok()) << s;
    const double err = testing::MaxRelativeError(actions, expected.f32);
    std::printf("[%s %s %s] max relative error %.3g\n", size.c_str(), file.c_str(),
                ddim ? "ddim-10" : "ddpm-50", err);
    EXPECT_LE(err, bound);
  }
}

TEST(PolicyParity, TinySamplersMatchPyTorch) { ExpectSamplerParity("tiny", "model.bin", 1e-4); }
TEST(PolicyParityFull, SamplersMatchPyTorch) { ExpectSamplerParity("full", "model.bin", 1e-4); }
// Half-precision weights: reported, loosely bounded (fp32 is the exact-parity mode).
TEST(PolicyParityFull, Bf16SamplersStayClose) {
  ExpectSamplerParity("full", "model_bf16.bin", 5e-2);
}
// int8 U-Net weights (one scale per output channel) and a bf16 encoder: the cost of both.
TEST(PolicyParity, TinyInt8SamplersStayClose) {
  ExpectSamplerParity("tiny", "model_int8.bin", 5e-2);
}
TEST(PolicyParityFull, Int8SamplersStayClose) {
  ExpectSamplerParity("full", "model_int8.bin", 5e-2);
}

// The narrow ResNet-18 (width 16) + spatial softmax (16 keypoints) model as a whole Policy,
// the path diffclone_infer and the server take: images decoded, preprocessed and encoded in
// C++, joints appended, DDIM-10 with injected x_T, against the PyTorch pipeline run on the
// reference encoder's keypoints. global_cond_dim = joint_dim + 2K = 7 + 32.
TEST(PolicyParity, NarrowSpatialSoftmaxModelEndToEnd) {
  const std::string dir = testing::FixtureDir("tiny");
  absl::StatusOr<std::unique_ptr<Policy>> loaded =
      Policy::Load(dir + "/model_spatial.bin", PolicyOptions{.num_threads = 2});
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const Policy& policy = **loaded;
  const ModelConfig& c = policy.config();
  EXPECT_EQ(c.encoder.arch, "resnet18");
  EXPECT_EQ(c.encoder.width, 16);
  EXPECT_EQ(c.encoder.head, "spatial_softmax");
  ASSERT_EQ(c.layout.embedding_dim, 32);
  ASSERT_EQ(policy.observation_size(), c.layout.joint_dim + 32);
  ASSERT_TRUE(policy.has_encoder());

  const NpyArray obs = testing::LoadNpy(dir + "/ref/spatial_policy_obs.npy");
  const NpyArray x_t = testing::LoadNpy(dir + "/ref/spatial_ddim_noise.npy");
  const NpyArray expected = testing::LoadNpy(dir + "/ref/spatial_ddim_actions.npy");
  ASSERT_EQ(obs.shape, (Shape{2, policy.observation_size()}));
  const int n = policy.chunk_size();
  std::vector<SampleInputs> noise(2);
  for (int b = 0; b < 2; ++b)
    noise[b].initial_noise = std::span<const float>(x_t.f32).subspan(b * n, n);
  const DenoiseOptions ddim{SchedulerKind::kDdim, 10, 0.0};

  // (a) The denoising loop on the reference observations.
  std::vector<float> actions(2 * n);
  absl::Status s = policy.Denoise(obs.f32.data(), 2, ddim, noise, actions.data());
  ASSERT_TRUE(s.ok()) << s;
  const double err_denoise = testing::MaxRelativeError(actions, expected.f32);

  // (b) The whole path from the image files.
  std::vector<RgbImage> images;
  for (const char* name : {"rocket_640x480.jpg", "coffee_320x240.png"}) {
    absl::StatusOr<RgbImage> image = DecodeImage(testing::ReadFile(dir + "/images/" + name));
    ASSERT_TRUE(image.ok()) << name << ": " << image.status();
    images.push_back(*std::move(image));
  }
  const std::vector<RgbImageView> views(images.begin(), images.end());
  std::vector<float> embeddings(2 * 32);
  s = policy.Encode(views, embeddings.data());
  ASSERT_TRUE(s.ok()) << s;
  std::vector<float> own_obs = obs.f32, ref_embeddings;
  const int joints = c.layout.joint_dim;
  for (int b = 0; b < 2; ++b) {
    std::copy(embeddings.begin() + b * 32, embeddings.begin() + (b + 1) * 32,
              own_obs.begin() + b * policy.observation_size() + joints);
    ref_embeddings.insert(ref_embeddings.end(),
                          obs.f32.begin() + b * policy.observation_size() + joints,
                          obs.f32.begin() + (b + 1) * policy.observation_size());
  }
  const double err_embedding = testing::MaxRelativeError(embeddings, ref_embeddings);
  s = policy.Denoise(own_obs.data(), 2, ddim, noise, actions.data());
  ASSERT_TRUE(s.ok()) << s;
  const double err_full = testing::MaxRelativeError(actions, expected.f32);
  std::printf(
      "[tiny model_spatial.bin ddim-10] max relative error: denoise %.3g; keypoints from "
      "the images %.3g, chunk from the images %.3g\n",
      err_denoise, err_embedding, err_full);
  EXPECT_LE(err_denoise, 1e-4);
  EXPECT_LE(err_embedding, 1e-3);
  EXPECT_LE(err_full, 1e-3);
}

// bf16 files run the encoder in its bf16 speed mode where the CPU can; f32 files, or an
// explicit kF32, keep the parity mode.
TEST(Policy, EncoderPrecisionFollowsTheFile) {
  __builtin_cpu_init();
  const bool bf16_cpu = __builtin_cpu_supports("avx512bf16") && ResNetEncoder::HasBf16Mode();
  const std::string dir = testing::FixtureDir("tiny");
  absl::StatusOr<std::unique_ptr<Policy>> f32 = Policy::Load(dir + "/model.bin");
  absl::StatusOr<std::unique_ptr<Policy>> bf16 = Policy::Load(dir + "/model_bf16.bin");
  absl::StatusOr<std::unique_ptr<Policy>> forced = Policy::Load(
      dir + "/model_bf16.bin", PolicyOptions{.encoder_precision = EncoderPrecision::kF32});
  ASSERT_TRUE(f32.ok() && bf16.ok() && forced.ok());
  EXPECT_STREQ((*f32)->encoder_precision(), "f32");
  EXPECT_STREQ((*bf16)->encoder_precision(), bf16_cpu ? "bf16" : "f32");
  EXPECT_STREQ((*forced)->encoder_precision(), "f32");
  absl::StatusOr<std::unique_ptr<Policy>> asked =
      Policy::Load(dir + "/model.bin", PolicyOptions{.encoder_precision = EncoderPrecision::kBf16});
  EXPECT_EQ(asked.ok(), bf16_cpu) << asked.status();
  if (asked.ok()) {
    EXPECT_STREQ((*asked)->encoder_precision(), "bf16");
  }

  // An int8 encoder runs in int8 where oneDNN is built in and the CPU has VNNI (else, as kF32
  // and kBf16 do, its dequantized
  // weights; kInt8 on a file that is not int8 is refused, saying why.
  const bool int8_build = ResNetEncoder::HasInt8Mode();
  absl::StatusOr<std::unique_ptr<Policy>> int8 = Policy::Load(dir + "/model_int8.bin");
  ASSERT_TRUE(int8.ok()) << int8.status();
  EXPECT_STREQ((*int8)->encoder_precision(), int8_build && CpuHasAvx512Vnni() ? "int8"
                                             : bf16_cpu                       ? "bf16"
                                                                              : "f32");
  absl::StatusOr<std::unique_ptr<Policy>> dequantized = Policy::Load(
      dir + "/model_int8.bin", PolicyOptions{.encoder_precision = EncoderPrecision::kF32});
  ASSERT_TRUE(dequantized.ok()) << dequantized.status();
  EXPECT_STREQ((*dequantized)->encoder_precision(), "f32");
  absl::StatusOr<std::unique_ptr<Policy>> not_int8 = Policy::Load(
      dir + "/model_bf16.bin", PolicyOptions{.encoder_precision = EncoderPrecision::kInt8});
  EXPECT_FALSE(not_int8.ok());
  EXPECT_THAT(std::string(not_int8.status().message()),
              ::testing::HasSubstr(int8_build ? "not int8" : "oneDNN"));
}

// What the U-Net multiplies follows the file and the CPU (ModelInfo.unet_precision).
TEST(Policy, UnetPrecisionFollowsTheFileAndTheCpu) {
  const std::string dir = testing::FixtureDir("tiny");
  const std::vector<std::pair<std::string, std::string>> cases = {
      {"model.bin", "f32/f32"},
      {"model_f16.bin", "f16/f32"},
      {"model_bf16.bin", GemmRoundsBf16Activations() ? "bf16/bf16" : "bf16/f32"},
      // int8 but the outermost level, kept in f16 (export.py --int8-keep auto).
      {"model_int8.bin",
       std::string(GemmQuantizesInt8Activations() ? "int8/int8" : "int8/f32") + "+f16/f32"},
      {"model_vinn.bin", "none"}};
  for (const auto& [file, precision] : cases) {
    absl::StatusOr<std::unique_ptr<Policy>> p = Policy::Load(dir + "/" + file);
    ASSERT_TRUE(p.ok()) << p.status();
    EXPECT_EQ((*p)->unet_precision(), precision) << file;
  }
}

TEST(Policy, SeedsAreDeterministicAndDistinct) {
  absl::StatusOr<std::unique_ptr<Policy>> policy =
      Policy::Load(testing::FixtureDir("tiny") + "/model.bin");
  ASSERT_TRUE(policy.ok()) << policy.status();
  const NpyArray obs = testing::LoadNpy(testing::FixtureDir("tiny") + "/ref/policy_obs.npy");
  const int n = (*policy)->chunk_size();
  auto run = [&](uint64_t seed, SchedulerKind kind) {
    std::vector<float> a(n);
    SampleInputs noise{seed, {}, {}, {}};
    EXPECT_TRUE((*policy)->Denoise(obs.f32.data(), 1, {kind, 10, 0.0}, {&noise, 1}, a.data()).ok());
    return a;
  };
  for (SchedulerKind kind : {SchedulerKind::kDdim, SchedulerKind::kDdpm}) {
    EXPECT_EQ(run(3, kind), run(3, kind));
    EXPECT_NE(run(3, kind), run(4, kind));
  }
  // A batch gives each sample what it would get alone.
  std::vector<float> two_obs(obs.f32.begin(), obs.f32.begin() + 2 * (*policy)->observation_size());
  std::vector<float> batched(2 * n);
  SampleInputs noise[2] = {{5, {}, {}, {}}, {6, {}, {}, {}}};
  ASSERT_TRUE(
      (*policy)
          ->Denoise(two_obs.data(), 2, {SchedulerKind::kDdpm, 10, 0.0}, noise, batched.data())
          .ok());
  std::vector<float> alone(n);
  const float* second = two_obs.data() + (*policy)->observation_size();
  ASSERT_TRUE(
      (*policy)
          ->Denoise(second, 1, {SchedulerKind::kDdpm, 10, 0.0}, {&noise[1], 1}, alone.data())
          .ok());
  EXPECT_LE(testing::MaxRelativeError(std::span<const float>(batched).subspan(n), alone), 1e-5);
}

// Inpainting (ActionPrefix): the chunk begins with the prefix, for DDPM and DDIM, alone and in
// a batch with a sample without one, deterministically for a seed.
TEST(Policy, SamplesBeginWithTheirPrefix) {
  absl::StatusOr<std::unique_ptr<Policy>> policy =
      Policy::Load(testing::FixtureDir("tiny") + "/model.bin");
  ASSERT_TRUE(policy.ok()) << policy.status();
  const NpyArray obs = testing::LoadNpy(testing::FixtureDir("tiny") + "/ref/policy_obs.npy");
  const int n = (*policy)->chunk_size(), dim = (*policy)->config().layout.action_dim;
  const int obs_size = (*policy)->observation_size();
  std::vector<float> two_obs(obs.f32.begin(), obs.f32.begin() + 2 * obs_size);
  for (SchedulerKind kind : {SchedulerKind::kDdim, SchedulerKind::kDdpm}) {
    SCOPED_TRACE(kind == SchedulerKind::kDdim ? "DDIM" : "DDPM");
    const DenoiseOptions options{kind, 10, 0.0};
    // The prefix: another seed's chunk's first 5 rows, so it is a plausible motion that this
    // seed would not sample by itself.
    std::vector<float> other(n);
    SampleInputs other_noise{99, {}, {}, {}};
    ASSERT_TRUE(
        (*policy)->Denoise(two_obs.data(), 1, options, {&other_noise, 1}, other.data()).ok());
    constexpr int kRows = 5;
    const std::vector<float> prefix(other.begin(), other.begin() + kRows * dim);

    std::vector<float> free(n), inpainted(n), again(n);
    SampleInputs plain{7, {}, {}, {}}, with{7, {}, {}, {prefix, 0}};
    ASSERT_TRUE((*policy)->Denoise(two_obs.data(), 1, options, {&plain, 1}, free.data()).ok());
    ASSERT_TRUE((*policy)->Denoise(two_obs.data(), 1, options, {&with, 1}, inpainted.data()).ok());
    ASSERT_TRUE((*policy)->Denoise(two_obs.data(), 1, options, {&with, 1}, again.data()).ok());
    EXPECT_EQ(inpainted, again);
    for (int i = 0; i < kRows * dim; ++i) {
      EXPECT_NEAR(inpainted[i], prefix[i], 1e-5 * (1 + std::abs(prefix[i]))) << i;
    }
    // The free sample does not begin there, and the inpainted one differs after it too.
    EXPECT_GT(testing::MaxRelativeError(std::span<const float>(free).first(kRows * dim), prefix),
              1e-3);
    EXPECT_NE(std::vector<float>(free.begin() + kRows * dim, free.end()),
              std::vector<float>(inpainted.begin() + kRows * dim, inpainted.end()));

    // In a batch, next to a sample without a prefix: each gets what it gets alone.
    std::vector<float> batched(2 * n);
    SampleInputs pair[2] = {{7, {}, {}, {prefix, 0}}, {8, {}, {}, {}}};
    ASSERT_TRUE((*policy)->Denoise(two_obs.data(), 2, options, pair, batched.data()).ok());
    std::vector<float> second(n);
    ASSERT_TRUE((*policy)
                    ->Denoise(two_obs.data() + obs_size, 1, options, {&pair[1], 1}, second.data())
                    .ok());
    EXPECT_LE(testing::MaxRelativeError(std::span<const float>(batched).first(n), inpainted), 1e-5);
    EXPECT_LE(testing::MaxRelativeError(std::span<const float>(batched).subspan(n), second), 1e-5);

    // Soft rows: the 2 rows after 3 hard ones are pulled toward the prefix, not onto it.
    std::vector<float> soft(n);
    SampleInputs soft_noise{7, {}, {}, {prefix, 2}};
    ASSERT_TRUE((*policy)->Denoise(two_obs.data(), 1, options, {&soft_noise, 1}, soft.data()).ok());
    for (int i = 0; i < 3 * dim; ++i)
      EXPECT_NEAR(soft[i], prefix[i], 1e-5 * (1 + std::abs(prefix[i])));
    double soft_gap = 0, free_gap = 0;
    for (int i = 3 * dim; i < kRows * dim; ++i) {
      soft_gap += std::abs(soft[i] - prefix[i]);
      free_gap += std::abs(free[i] - prefix[i]);
    }
    EXPECT_GT(soft_gap, 1e-6);
    EXPECT_LT(soft_gap, free_gap);
  }
}

// layout.actions: the same weights and noise give the same model-space sample, which a
// 'relative' file returns plus the observed joints, an 'increments' file summed up row by
// row, a 'dct' file transformed from coefficients to rows (D^T, per action dimension) and a
// 'dct_relative' file those rows plus the observed joints; a prefix (absolute targets) is still
// where each chunk begins.
TEST(Policy, ActionLayoutsTurnTheSampleIntoTargets) {
  const std::string dir = testing::FixtureDir("tiny");
  const std::string bytes = testing::ReadFile(dir + "/model.bin");
  auto load_as = [&](const std::string& actions) {
    nlohmann::json meta = testing::WeightsMetadata(bytes);
    meta["layout"]["actions"] = actions;
    const testing::TempDir dir;
    return Policy::Load(dir.Write(actions + ".bin", testing::WithWeightsMetadata(bytes, meta)));
  };
  absl::StatusOr<std::unique_ptr<Policy>> absolute = Policy::Load(dir + "/model.bin");
  absl::StatusOr<std::unique_ptr<Policy>> relative = load_as("relative");
  absl::StatusOr<std::unique_ptr<Policy>> increments = load_as("increments");
  absl::StatusOr<std::unique_ptr<Policy>> dct = load_as("dct");
  absl::StatusOr<std::unique_ptr<Policy>> dct_relative = load_as("dct_relative");
  ASSERT_TRUE(absolute.ok() && relative.ok() && increments.ok() && dct.ok() && dct_relative.ok())
      << relative.status() << increments.status() << dct.status() << dct_relative.status();
  const NpyArray obs = testing::LoadNpy(dir + "/ref/policy_obs.npy");
  const int n = (*absolute)->chunk_size(), dim = (*absolute)->config().layout.action_dim;
  const int rows = n / dim;
  const DenoiseOptions options{SchedulerKind::kDdim, 10, 0.0};
  auto sample = [&](const Policy& policy, const SampleInputs& in) {
    std::vector<float> out(n);
    EXPECT_TRUE(policy.Denoise(obs.f32.data(), 1, options, {&in, 1}, out.data()).ok());
    return out;
  };
  const SampleInputs plain{7, {}, {}, {}};
  const std::vector<float> a = sample(**absolute, plain), r = sample(**relative, plain),
                           c = sample(**increments, plain), d = sample(**dct, plain),
                           dr = sample(**dct_relative, plain);
  std::vector<float> summed(a), transformed(n, 0.0f);
  for (int i = dim; i < n; ++i) summed[i] += summed[i - dim];
  for (int row = 0; row < rows; ++row) {
    for (int k = 0; k < rows; ++k) {
      const double basis = std::sqrt((k == 0 ? 1.0 : 2.0) / rows) *
                           std::cos(M_PI * k * (2 * row + 1) / (2.0 * rows));
      for (int j = 0; j < dim; ++j) transformed[row * dim + j] += basis * a[k * dim + j];
    }
  }
  for (int i = 0; i < n; ++i) {
    EXPECT_NEAR(r[i], a[i] + obs.f32[i % dim], 1e-5 * (1 + std::abs(a[i]))) << i;
    EXPECT_NEAR(c[i], summed[i], 1e-5 * rows * (1 + std::abs(summed[i]))) << i;
    EXPECT_NEAR(d[i], transformed[i], 1e-5 * rows * (1 + std::abs(transformed[i]))) << i;
    EXPECT_NEAR(dr[i], transformed[i] + obs.f32[i % dim],
                1e-5 * rows * (1 + std::abs(transformed[i])))
        << i;
  }
  // Inpainting: the prefix (absolute targets) comes back as the chunk's first rows.
  constexpr int kRows = 5;
  for (const auto* policy : {&*relative, &*increments, &*dct, &*dct_relative}) {
    const std::vector<float> prefix(a.begin(), a.begin() + kRows * dim);
    const std::vector<float> got = sample(**policy, SampleInputs{7, {}, {}, {prefix, 0}});
    for (int i = 0; i < kRows * dim; ++i) {
      EXPECT_NEAR(got[i], prefix[i], 1e-4 * (1 + std::abs(prefix[i]))) << i;
    }
  }
}

TEST(Policy, BadPrefixesAreErrorsNamingTheField) {
  absl::StatusOr<std::unique_ptr<Policy>> policy =
      Policy::Load(testing::FixtureDir("tiny") + "/model.bin");
  ASSERT_TRUE(policy.ok()) << policy.status();
  const int dim = (*policy)->config().layout.action_dim;
  const int horizon = (*policy)->config().layout.horizon;
  std::vector<float> rows(3 * dim, 0.1f), ragged(3 * dim + 1, 0.1f),
      too_long((horizon + 1) * dim, 0.1f);
  EXPECT_TRUE((*policy)->CheckPrefix({rows, 0}).ok());
  EXPECT_TRUE((*policy)->CheckPrefix({}).ok());
  EXPECT_THAT((*policy)->CheckPrefix({ragged, 0}).message(),
              HasSubstr("prefix_actions: 22 values are not whole rows of action_dim 7"));
  EXPECT_THAT((*policy)->CheckPrefix({too_long, 0}).message(), HasSubstr("prefix_actions"));
  EXPECT_THAT((*policy)->CheckPrefix({rows, 4}).message(),
              HasSubstr("soft_overlap_steps: 4 is not in [0, 3]"));
  EXPECT_THAT((*policy)->CheckPrefix({{}, 2}).message(),
              HasSubstr("soft_overlap_steps: 2 without prefix_actions"));
  rows[dim + 2] = std::nanf("");
  EXPECT_THAT((*policy)->CheckPrefix({rows, 0}).message(),
              HasSubstr("prefix_actions[1, 2] is not finite"));
  // Denoise checks it too.
  std::vector<float> obs((*policy)->observation_size(), 0.f), a((*policy)->chunk_size());
  SampleInputs bad{0, {}, {}, {ragged, 0}};
  EXPECT_THAT((*policy)
                  ->Denoise(obs.data(), 1, {SchedulerKind::kDdim, 10, 0.0}, {&bad, 1}, a.data())
                  .message(),
              HasSubstr("prefix_actions"));
}

TEST(Policy, BadRequestsAreErrors) {
  absl::StatusOr<std::unique_ptr<Policy>> policy =
      Policy::Load(testing::FixtureDir("tiny") + "/model.bin");
  ASSERT_TRUE(policy.ok()) << policy.status();
  std::vector<float> obs((*policy)->observation_size(), 0.f), a((*policy)->chunk_size());
  SampleInputs noise{};
  EXPECT_THAT((*policy)
                  ->Denoise(obs.data(), 1, {SchedulerKind::kDdim, 0, 0.0}, {&noise, 1}, a.data())
                  .message(),
              HasSubstr("num_inference_steps = 0"));
  EXPECT_THAT((*policy)
                  ->Denoise(obs.data(), 1, {SchedulerKind::kDdim, 101, 0.0}, {&noise, 1}, a.data())
                  .message(),
              HasSubstr("num_inference_steps = 101"));
  EXPECT_THAT((*policy)
                  ->Denoise(obs.data(), 1, {SchedulerKind::kDdim, 10, 1.5}, {&noise, 1}, a.data())
                  .message(),
              HasSubstr("eta = 1.5 is outside [0, 1]"));
  EXPECT_THAT((*policy)
                  ->Denoise(obs.data(), 1, {SchedulerKind::kDdim, 10, -1.0}, {&noise, 1}, a.data())
                  .message(),
              HasSubstr("eta"));
  std::vector<float> short_noise(5);
  SampleInputs bad{0, short_noise, {}, {}};
  EXPECT_THAT((*policy)
                  ->Denoise(obs.data(), 1, {SchedulerKind::kDdim, 10, 0.0}, {&bad, 1}, a.data())
                  .message(),
              HasSubstr("initial_noise has 5 values, expected 112"));
  obs[3] = std::nanf("");
  EXPECT_THAT((*policy)
                  ->Denoise(obs.data(), 1, {SchedulerKind::kDdim, 10, 0.0}, {&noise, 1}, a.data())
                  .message(),
              HasSubstr("value 3 is not finite"));
}

class InconsistentWeights : public ::testing::Test {
 protected:
  void SetUp() override {
    bytes_ = testing::ReadFile(testing::FixtureDir("tiny") + "/model.bin");
    ASSERT_FALSE(bytes_.empty());
    meta_ = testing::WeightsMetadata(bytes_);
    path_ = dir_ / "policy.bin";
  }
  absl::Status Load(const nlohmann::json& meta) {
    testing::WriteFile(path_, testing::WithWeightsMetadata(bytes_, meta));
    return Policy::Load(path_).status();
  }
  testing::TempDir dir_;
  std::string bytes_, path_;
  nlohmann::json meta_;
};

TEST_F(InconsistentWeights, MissingTensorIsNamed) {
  for (const char* name : {"unet.mid_modules.1.blocks.0.block.1.weight", "normalizer.out_std",
                           "encoder.layer3.1.conv2.weight"}) {
    nlohmann::json meta = meta_;
    auto& tensors = meta["tensors"];
    const size_t before = tensors.size();
    tensors.erase(std::remove_if(tensors.begin(), tensors.end(),
                                 [&](const nlohmann::json& t) { return t["name"] == name; }),
                  tensors.end());
    ASSERT_EQ(tensors.size(), before - 1) << name;
    absl::Status s = Load(meta);
    EXPECT_THAT(s.message(), HasSubstr(std::string("'") + name + "' is missing")) << s;
  }
}

TEST_F(InconsistentWeights, ExtraTensorIsNamed) {
  for (const char* name : {"unet.extra.weight", "encoder.fc.9.bias", "something.else"}) {
    nlohmann::json meta = meta_;
    nlohmann::json extra = meta["tensors"][0];
    extra["name"] = name;
    meta["tensors"].push_back(extra);
    absl::Status s = Load(meta);
    EXPECT_FALSE(s.ok()) << name;
    EXPECT_THAT(s.message(), HasSubstr(name));
  }
}

TEST_F(InconsistentWeights, ConfigShapeDisagreementNamesTensorAndShapes) {
  nlohmann::json meta = meta_;
  meta["unet"]["kernel_size"] = 3;
  absl::Status s = Load(meta);
  EXPECT_THAT(s.message(), HasSubstr("unet.down_modules.0.0.blocks.0.block.0.weight"));
  EXPECT_THAT(s.message(), HasSubstr("expected [32, 7, 3]"));
  meta = meta_;
  meta["layout"]["joint_dim"] = 8;
  EXPECT_THAT(Load(meta).message(), HasSubstr("global_cond_dim"));
  meta = meta_;
  meta["encoder"]["arch"] = "resnet50";
  meta["encoder"]["output_dim"] = 2048;
  meta["layout"]["embedding_dim"] = 2048;
  meta["unet"]["global_cond_dim"] = 2055;
  EXPECT_FALSE(Load(meta).ok());
  // Hostile sizes: bounded before any product of them is formed or any table sized.
  meta = meta_;
  meta["layout"]["horizon"] = 1 << 30;
  EXPECT_THAT(Load(meta).message(), HasSubstr("'layout.horizon' = 1073741824 is outside"));
  meta = meta_;
  meta["scheduler"]["num_train_timesteps"] = 1 << 30;
  EXPECT_THAT(Load(meta).message(), HasSubstr("'scheduler.num_train_timesteps'"));
  meta = meta_;
  meta["unet"]["down_dims"] = std::vector<int>(40, 8);
  EXPECT_THAT(Load(meta).message(), HasSubstr("unet.down_dims"));
  meta = meta_;
  meta["scheduler"]["eta"] = 2.0;
  EXPECT_THAT(Load(meta).message(), HasSubstr("'scheduler.eta' = 2 is outside [0, 1]"));
  meta = meta_;
  meta["scheduler"]["beta_schedule"] = "cubic";
  EXPECT_THAT(Load(meta).message(), HasSubstr("beta_schedule"));
}

// The CLI end to end: the same chunk as the library, and clear errors.
std::string RunCli(const std::string& args, int* status) {
  testing::ProgramResult result =
      testing::RunProgram(testing::BinaryPath("model/diffclone_infer") + " " + args);
  *status = result.exit_code;
  return std::move(result.output);
}

TEST(DiffcloneInfer, MatchesTheReferenceWithInjectedNoise) {
  const std::string dir = testing::FixtureDir("tiny");
  absl::StatusOr<std::unique_ptr<Policy>> policy = Policy::Load(dir + "/model.bin");
  ASSERT_TRUE(policy.ok()) << policy.status();
  const NpyArray obs = testing::LoadNpy(dir + "/ref/policy_obs.npy");
  const NpyArray noise = testing::LoadNpy(dir + "/ref/ddim_noise.npy");
  const NpyArray expected = testing::LoadNpy(dir + "/ref/ddim_actions.npy");
  const LayoutConfig& layout = (*policy)->config().layout;
  const testing::TempDir tmp_dir;
  const std::string tmp = tmp_dir / "infer";
  // Sample 0: joints from the observation, embedding and x_T as .npy files.
  ASSERT_TRUE(
      WriteNpy(tmp + "_e.npy", obs.f32.data() + layout.joint_dim, {layout.embedding_dim}).ok());
  ASSERT_TRUE(WriteNpy(tmp + "_n.npy", noise.f32.data(), {layout.horizon, layout.action_dim}).ok());
  std::string joints;
  for (int j = 0; j < layout.joint_dim; ++j) {
    char v[32];
    std::snprintf(v, sizeof(v), "%.9g", obs.f32[j]);
    if (j > 0) joints += ',';
    joints += v;
  }
  int status = 0;
  const std::string out =
      RunCli("--weights " + dir + "/model.bin --embedding " + tmp + "_e.npy --joints " + joints +
                 " --scheduler ddim --steps 10 "
                 "--initial_noise " +
                 tmp + "_n.npy",
             &status);
  ASSERT_EQ(status, 0) << out;
  const nlohmann::json json = nlohmann::json::parse(out);
  std::vector<float> actions;
  for (const auto& row : json["actions"]) {
    ASSERT_EQ(row.size(), size_t(layout.action_dim));
    for (float v : row) actions.push_back(v);
  }
  ASSERT_EQ(actions.size(), size_t(layout.horizon * layout.action_dim));
  EXPECT_LE(testing::MaxRelativeError(actions,
                                      std::span<const float>(expected.f32).first(actions.size())),
            1e-4);
  EXPECT_TRUE(json["timing_ms"].contains("denoise"));

  // An image path runs the encoder too.
  const std::string image =
      dir + "/images/" +
      std::filesystem::directory_iterator(dir + "/images")->path().filename().string();
  const std::string with_image = RunCli("--weights " + dir + "/model.bin --image " + image +
                                            " --joints " + joints + " --scheduler ddim --steps 4",
                                        &status);
  EXPECT_EQ(status, 0) << with_image;

  EXPECT_THAT(
      RunCli("--weights " + dir + "/model.bin --embedding " + tmp + "_e.npy --joints 1,2", &status),
      HasSubstr("--joints: got 2 values, the model takes 7"));
  EXPECT_NE(status, 0);
  EXPECT_THAT(RunCli("--weights /nonexistent.bin --embedding x.npy --joints 1", &status),
              HasSubstr("/nonexistent.bin"));
  EXPECT_THAT(
      RunCli("--weights " + dir + "/model.bin --embedding " + tmp + "_n.npy --joints " + joints,
             &status),
      HasSubstr("_n.npy: shape [16, 7], expected [512]"));
  EXPECT_THAT(RunCli("--weights " + dir + "/model.bin --image " + tmp + "_n.npy --joints " + joints,
                     &status),
              HasSubstr("_n.npy"));
  EXPECT_NE(status, 0);
  std::filesystem::remove(tmp + "_e.npy");
  std::filesystem::remove(tmp + "_n.npy");
}

// Step-level batching (model/denoising_sample.h): a sample's chunk is the same whether it ran
// alone, joined a running set at any step, or shared U-Net passes with rows of other schedulers
// and step counts, to float rounding: both kernel paths choose their inner kernel by the batch's
// width (model/gemm.h; the portable one by kSmallGemmColumns), so a row's sums are not
// ordered alike at every width. Measured on the tiny model: at most 1.0e-6 of the chunk's scale
// (AVX-512) and 9.1e-7 (portable: ctest runs this suite again with DIFFCLONE_GEMM=portable).
TEST(StepBatching, ASampleGetsTheSameChunkHoweverItWasBatched) {
  absl::StatusOr<std::unique_ptr<Policy>> loaded =
      Policy::Load(testing::FixtureDir("tiny") + "/model.bin");
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const Policy& policy = **loaded;
  const NpyArray obs = testing::LoadNpy(testing::FixtureDir("tiny") + "/ref/policy_obs.npy");
  const int n = policy.chunk_size(), dim = policy.config().layout.action_dim;
  const int obs_size = policy.observation_size();
  ASSERT_GE(obs.f32.size(), size_t(2 * obs_size));
  const float* first = obs.f32.data();
  const float* second = obs.f32.data() + obs_size;
  // The largest difference from the sample alone, as a fraction of the chunk's scale: of the
  // DDIM-10 sample followed, and of the rows it met (DDPM's 100 steps add up more rounding).
  double worst_target = 0, worst_other = 0;
  auto expect_same = [](std::span<const float> actual, std::span<const float> expected,
                        double bound, double* worst) {
    const double e = testing::MaxRelativeError(actual, expected);
    *worst = std::max(*worst, e);
    EXPECT_LE(e, bound);
  };
  // The sample followed: DDIM-10 with an inpainting prefix (3 hard rows, 2 soft).
  std::vector<float> prefix;
  for (int i = 0; i < 5 * dim; ++i) prefix.push_back(0.2f * std::sin(0.3f * i));
  const DenoiseOptions target_options{SchedulerKind::kDdim, 10, 0.0};
  const SampleInputs target_inputs{7, {}, {}, {prefix, 2}};
  std::vector<float> alone(n);
  ASSERT_TRUE(policy.Denoise(first, 1, target_options, {&target_inputs, 1}, alone.data()).ok());
  // The rows it meets: a long DDPM loop and a short DDIM one with eta, on another observation.
  const int train_steps = policy.num_train_timesteps();
  const std::vector<DenoiseOptions> other_options = {{SchedulerKind::kDdpm, train_steps, 0.0},
                                                     {SchedulerKind::kDdim, 4, 0.5}};
  const std::vector<SampleInputs> other_inputs = {{11, {}, {}, {}}, {12, {}, {}, {}}};
  std::vector<std::vector<float>> others_alone(2, std::vector<float>(n));
  for (int k = 0; k < 2; ++k) {
    ASSERT_TRUE(
        policy.Denoise(second, 1, other_options[k], {&other_inputs[k], 1}, others_alone[k].data())
            .ok());
  }
  const std::vector<float> two_seconds(obs.f32.begin() + obs_size, obs.f32.begin() + 2 * obs_size);
  std::vector<float> both(two_seconds);
  both.insert(both.end(), two_seconds.begin(), two_seconds.end());
  for (int join_at : {0, 1, 3, 6}) {
    SCOPED_TRACE(absl::StrCat("joins after ", join_at, " passes"));
    absl::StatusOr<std::vector<DenoisingSample>> others =
        policy.StartSamples(both.data(), other_options, other_inputs);
    ASSERT_TRUE(others.ok()) << others.status();
    std::vector<DenoisingSample*> running = {&(*others)[0], &(*others)[1]};
    std::vector<std::vector<float>> finished(2);
    auto pass = [&] {
      ASSERT_TRUE(policy.Step(running).ok());
      for (auto it = running.begin(); it != running.end();) {
        if (!(*it)->done()) {
          ++it;
          continue;
        }
        for (int k = 0; k < 2; ++k) {
          if (*it == &(*others)[k]) {
            finished[k].resize(n);
            ASSERT_TRUE(policy.FinishSample(**it, finished[k].data()).ok());
          }
        }
        it = running.erase(it);
      }
    };
    for (int i = 0; i < join_at; ++i) pass();
    absl::StatusOr<std::vector<DenoisingSample>> target =
        policy.StartSamples(first, {&target_options, 1}, {&target_inputs, 1});
    ASSERT_TRUE(target.ok()) << target.status();
    running.insert(running.begin() + running.size() / 2, &(*target)[0]);
    while (!(*target)[0].done()) pass();
    std::vector<float> joined(n);
    ASSERT_TRUE(policy.FinishSample((*target)[0], joined.data()).ok());
    expect_same(joined, alone, 1e-5, &worst_target);
    while (!running.empty()) pass();
    for (int k = 0; k < 2; ++k) expect_same(finished[k], others_alone[k], 1e-5, &worst_other);
  }
  std::printf("largest difference from alone (%s kernels): %.3g (DDIM-10), %.3g (others)\n",
              GemmUsesAvx512() ? "AVX-512" : "portable", worst_target, worst_other);
}

// A deadline's shortened rest (DenoisingSample::Shorten): the steps left respaced evenly from
// the next timestep to the schedule's last, deterministic DDIM, and the options say what the
// chunk was computed with. Shortening to the steps it has left changes nothing; a shortened
// chunk is the same denoising, coarser: nearer its full-schedule chunk than another seed's.
TEST(StepBatching, AShortenedSampleFinishesOnTheRestRespaced) {
  absl::StatusOr<std::unique_ptr<Policy>> loaded =
      Policy::Load(testing::FixtureDir("tiny") + "/model.bin");
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const Policy& policy = **loaded;
  ASSERT_EQ(policy.num_train_timesteps(), 100);
  const NpyArray obs = testing::LoadNpy(testing::FixtureDir("tiny") + "/ref/policy_obs.npy");
  const int n = policy.chunk_size();
  const Scheduler& scheduler = policy.scheduler();
  // Runs `options` from `seed`, shortened to `shorten_to` steps left after `after` steps
  // (none: shorten_to 0), recording the timesteps it denoised at.
  auto run = [&](DenoiseOptions options, uint64_t seed, int after, int shorten_to,
                 std::vector<int>* visited, DenoiseOptions* used) {
    const SampleInputs inputs{seed, {}, {}, {}};
    absl::StatusOr<std::vector<DenoisingSample>> started =
        policy.StartSamples(obs.f32.data(), {&options, 1}, {&inputs, 1});
    if (!started.ok()) {
      ADD_FAILURE() << started.status();
      return std::vector<float>(n);
    }
    DenoisingSample* row = &(*started)[0];
    while (!row->done()) {
      if (row->steps_done() == after && shorten_to > 0) {
        EXPECT_TRUE(row->Shorten(shorten_to).ok());
      }
      if (visited != nullptr) visited->push_back(row->next_timestep());
      EXPECT_LT(row->prev_timestep(scheduler), row->next_timestep());
      EXPECT_TRUE(policy.Step({&row, 1}).ok());
    }
    if (used != nullptr) *used = row->options();
    std::vector<float> chunk(n);
    EXPECT_TRUE(policy.FinishSample(*row, chunk.data()).ok());
    return chunk;
  };
  const DenoiseOptions ddim10{SchedulerKind::kDdim, 10, 0.0};
  const std::vector<float> full = run(ddim10, 7, 0, 0, nullptr, nullptr);
  // As many steps as it has left: the same chunk, to the bit.
  EXPECT_EQ(run(ddim10, 7, 4, 6, nullptr, nullptr), full);
  // After 90 and 80, three steps instead of eight: 70, 35, 0.
  std::vector<int> visited;
  DenoiseOptions used;
  const std::vector<float> shortened = run(ddim10, 7, 2, 3, &visited, &used);
  EXPECT_EQ(visited, (std::vector<int>{90, 80, 70, 35, 0}));
  EXPECT_EQ(used.kind, SchedulerKind::kDdim);
  EXPECT_EQ(used.num_inference_steps, 5);
  const double off = testing::MaxRelativeError(shortened, full);
  const double other_seed = testing::MaxRelativeError(run(ddim10, 8, 0, 0, nullptr, nullptr), full);
  EXPECT_LT(off, other_seed / 2) << "shortened " << off << ", another seed " << other_seed;
  // A DDPM sample goes on deterministically (eta 0): its noise needs every step it skips.
  visited.clear();
  const std::vector<float> ddpm = run({SchedulerKind::kDdpm, 100, 0.0}, 9, 10, 1, &visited, &used);
  EXPECT_EQ(used.kind, SchedulerKind::kDdim);
  EXPECT_EQ(used.eta, 0.0);
  EXPECT_EQ(used.num_inference_steps, 11);
  EXPECT_EQ(visited.back(), 89);  // The rest in one step, from where it was, to x0.
  for (float v : ddpm) EXPECT_TRUE(std::isfinite(v));
  // Outside [1, steps left]: refused.
  const SampleInputs inputs{1, {}, {}, {}};
  absl::StatusOr<std::vector<DenoisingSample>> s =
      policy.StartSamples(obs.f32.data(), {&ddim10, 1}, {&inputs, 1});
  ASSERT_TRUE(s.ok());
  EXPECT_EQ((*s)[0].Shorten(0).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ((*s)[0].Shorten(11).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ((*s)[0].options().num_inference_steps, 10);
}

TEST(StepBatching, MisuseIsAnError) {
  absl::StatusOr<std::unique_ptr<Policy>> loaded =
      Policy::Load(testing::FixtureDir("tiny") + "/model.bin");
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const Policy& policy = **loaded;
  const std::vector<float> obs(policy.observation_size(), 0.1f);
  const DenoiseOptions options{SchedulerKind::kDdim, 2, 0.0};
  const SampleInputs inputs{1, {}, {}, {}};
  absl::StatusOr<std::vector<DenoisingSample>> s =
      policy.StartSamples(obs.data(), {&options, 1}, {&inputs, 1});
  ASSERT_TRUE(s.ok());
  std::vector<float> chunk(policy.chunk_size());
  EXPECT_EQ(policy.FinishSample((*s)[0], chunk.data()).code(),
            absl::StatusCode::kFailedPrecondition);
  DenoisingSample* row = &(*s)[0];
  ASSERT_TRUE(policy.Step({&row, 1}).ok());
  ASSERT_TRUE(policy.Step({&row, 1}).ok());
  EXPECT_TRUE(row->done());
  EXPECT_EQ(policy.Step({&row, 1}).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(policy.FinishSample(*row, chunk.data()).ok());
  const DenoiseOptions bad{SchedulerKind::kDdim, 0, 0.0};
  absl::StatusOr<std::vector<DenoisingSample>> refused =
      policy.StartSamples(obs.data(), {&bad, 1}, {&inputs, 1});
  EXPECT_EQ(refused.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(refused.status().message(), ::testing::HasSubstr("num_inference_steps"));
}

}  // namespace
}  // namespace diffclone
