// The visual encoder against PyTorch (tests/fixtures.md): ResNet-18 and its Deltas variant
// (tiny), ResNet-50 (full), and the narrow ResNets with the spatial softmax head (tiny:
// ResNet-18 width 16, ResNet-50 width 12). Each image is checked twice: C++ decode +
// preprocess + encoder (the whole path), and the encoder alone on the reference's own [0, 1]
// input (ref/pre_*.npy), which isolates the encoder's error from any preprocessing difference.
#include "model/resnet.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <limits>
#include <mutex>
#include <span>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "model/gemm.h"
#include "model/model_config.h"
#include "model/preprocess.h"
#include "model/weights_file.h"
#include "tests/test_util.h"

namespace diffclone {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;

constexpr double kBound = 1e-3;

struct Loaded {
  std::unique_ptr<WeightsFile> weights;
  EncoderConfig config;
  std::unique_ptr<ResNetEncoder> encoder;
};

// Opens `file` and builds its encoder; fails the test (fatally) on error.
void LoadEncoder(const std::string& file, Loaded* out,
                 const ResNetEncoder::Options& options = ResNetEncoder::Options()) {
  absl::StatusOr<std::unique_ptr<WeightsFile>> weights = WeightsFile::Open(file);
  ASSERT_TRUE(weights.ok()) << weights.status();
  absl::StatusOr<ModelConfig> config = ParseModelConfig((*weights)->metadata());
  ASSERT_TRUE(config.ok()) << config.status();
  absl::StatusOr<std::unique_ptr<ResNetEncoder>> encoder =
      ResNetEncoder::Load(**weights, config->encoder, options);
  ASSERT_TRUE(encoder.ok()) << encoder.status();
  out->weights = *std::move(weights);
  out->config = config->encoder;
  out->encoder = *std::move(encoder);
}

std::vector<fs::path> FixtureImages(const std::string& dir) {
  std::vector<fs::path> files;
  if (fs::is_directory(dir + "/images")) {
    for (const auto& entry : fs::directory_iterator(dir + "/images")) {
      files.push_back(entry.path());
    }
  }
  std::sort(files.begin(), files.end());
  return files;
}

// A small persistent thread pool behind ParallelFor: the caller runs tasks too.
class TestPool {
 public:
  explicit TestPool(int threads) : threads_(threads) {
    for (int i = 1; i < threads; ++i) workers_.emplace_back([this] { Loop(); });
  }
  ~TestPool() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      stop_ = true;
    }
    wake_.notify_all();
    for (std::thread& t : workers_) t.join();
  }
  ParallelFor parallel() {
    ParallelFor p;
    p.num_threads = threads_;
    p.run = [this](int n, const std::function<void(int)>& fn) { Run(n, fn); };
    return p;
  }

 private:
  void Run(int n, const std::function<void(int)>& fn) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      fn_ = &fn;
      n_ = n;
      next_ = 0;
      pending_ = n;
      ++generation_;
    }
    wake_.notify_all();
    Work();
    std::unique_lock<std::mutex> lock(mu_);
    done_.wait(lock, [this] { return pending_ == 0; });
  }
  // Takes tasks of the current job until none is left.
  void Work() {
    while (true) {
      const std::function<void(int)>* fn;
      int i;
      {
        std::lock_guard<std::mutex> lock(mu_);
        if (next_ >= n_) return;
        i = next_++;
        fn = fn_;
      }
      (*fn)(i);
      std::lock_guard<std::mutex> lock(mu_);
      if (--pending_ == 0) done_.notify_all();
    }
  }
  void Loop() {
    int64_t seen = 0;
    while (true) {
      {
        std::unique_lock<std::mutex> lock(mu_);
        wake_.wait(lock, [&] { return stop_ || generation_ != seen; });
        if (stop_) return;
        seen = generation_;
      }
      Work();
    }
  }

  const int threads_;
  std::vector<std::thread> workers_;
  std::mutex mu_;
  std::condition_variable wake_, done_;
  const std::function<void(int)>* fn_ = nullptr;
  int n_ = 0, next_ = 0, pending_ = 0;
  int64_t generation_ = 0;
  bool stop_ = false;
};

// Runs every fixture image of `size` through `encoder_file`, comparing with
// ref/<ref_prefix>features_<name>.npy: within `bound_full` for the whole C++ path, within
// `bound_encoder` for the encoder on the reference's preprocessing.
void CheckParity(const std::string& size, const std::string& encoder_file,
                 const std::string& ref_prefix, double bound_full = kBound,
                 double bound_encoder = kBound,
                 const ResNetEncoder::Options& options = ResNetEncoder::Options()) {
  const std::string dir = testing::FixtureDir(size);
  Loaded m;
  ASSERT_NO_FATAL_FAILURE(LoadEncoder(dir + "/" + encoder_file, &m, options));
  const int crop = m.config.crop;
  const int dim = m.encoder->output_dim();
  const std::vector<fs::path> images = FixtureImages(dir);
  ASSERT_GE(images.size(), 4u) << "expected several fixture images in " << dir << "/images";

  ResNetEncoder::Workspace ws;
  double worst_full = 0, worst_encoder = 0;
  std::vector<float> batch_input, batch_expected;
  for (const fs::path& path : images) {
    const std::string name = path.stem().string();
    const NpyArray expected =
        testing::LoadNpy(dir + "/ref/" + ref_prefix + "features_" + name + ".npy");
    ASSERT_EQ(expected.shape, (Shape{dim})) << name;

    // (a) The whole C++ path: decode, preprocess, encode.
    absl::StatusOr<RgbImage> image = DecodeImage(testing::ReadFile(path.string()));
    ASSERT_TRUE(image.ok()) << path << ": " << image.status();
    std::vector<float> input(3 * crop * crop);
    ASSERT_TRUE(Preprocess(*image, m.config, input.data()).ok());
    std::vector<float> features(dim);
    m.encoder->Forward(input.data(), 1, crop, crop, features.data(), &ws);
    const double err_full = testing::MaxRelativeError(features, expected.f32);

    // (b) The encoder alone, on the reference's preprocessing, normalized here.
    NpyArray pre = testing::LoadNpy(dir + "/ref/pre_" + name + ".npy");
    ASSERT_EQ(pre.shape, (Shape{3, crop, crop})) << name;
    NormalizeChw(m.config, crop, crop, pre.f32.data());
    std::vector<float> features_ref_input(dim);
    m.encoder->Forward(pre.f32.data(), 1, crop, crop, features_ref_input.data());
    const double err_encoder = testing::MaxRelativeError(features_ref_input, expected.f32);

    std::printf("  %-8s %-24s rel error: full path %.3g, encoder on ref input %.3g\n",
                m.encoder->arch().c_str(), path.filename().c_str(), err_full, err_encoder);
    EXPECT_LE(err_full, bound_full) << name;
    EXPECT_LE(err_encoder, bound_encoder) << name;
    worst_full = std::max(worst_full, err_full);
    worst_encoder = std::max(worst_encoder, err_encoder);
    batch_input.insert(batch_input.end(), pre.f32.begin(), pre.f32.end());
    batch_expected.insert(batch_expected.end(), features_ref_input.begin(),
                          features_ref_input.end());
  }
  ::testing::Test::RecordProperty("max_rel_error_full_path", std::to_string(worst_full));
  ::testing::Test::RecordProperty("max_rel_error_encoder", std::to_string(worst_encoder));

  // The whole set as one batch, split over threads, equals the images one at a time.
  const int batch = static_cast<int>(images.size());
  std::vector<float> batched(static_cast<size_t>(batch) * dim);
  TestPool pool(3);
  const ParallelFor parallel = pool.parallel();
  m.encoder->Forward(batch_input.data(), batch, crop, crop, batched.data(), &ws, &parallel);
  const double err_batch = testing::MaxRelativeError(batched, batch_expected);
  std::printf("  batch of %d on 3 threads vs one at a time: rel error %.3g\n", batch, err_batch);
  // Not bitwise: oneDNN picks its kernels (Winograd tile sizes, blockings) per batch size.
  EXPECT_LE(err_batch, options.bf16 || options.int8 ? 1e-2 : 5e-5);
}

TEST(ResNetTest, ResNet18MatchesPyTorch) { CheckParity("tiny", "model.bin", ""); }

TEST(ResNetTest, ResNet18DeltasHeadMatchesPyTorch) {
  CheckParity("tiny", "model_deltas.bin", "deltas_");
}

TEST(ResNetFull, ResNet50MatchesPyTorch) { CheckParity("full", "model.bin", ""); }

// Narrow ResNet-18 (width 16) with the spatial softmax head (16 keypoints, temperature 0.6
// folded at export): keypoint coordinates [x_0, y_0, ...] in [-1, 1].
TEST(ResNetTest, NarrowResNet18SpatialSoftmaxMatchesPyTorch) {
  CheckParity("tiny", "model_spatial.bin", "spatial_", kBound, 1e-4);
}

// Narrow ResNet-50 (width 12: not a multiple of oneDNN's 16-channel blocks) with the head.
TEST(ResNetTest, NarrowResNet50SpatialSoftmaxMatchesPyTorch) {
  CheckParity("tiny", "model_spatial_r50.bin", "spatial_r50_", kBound, 1e-4);
}

// The bf16 speed mode on the narrow spatial model: reported, bounded loosely (the head runs in
// f32 on the bf16 network's feature map, but a peaked softmax moves its expected coordinates
// by up to ~0.13 of the [-1, 1] range; a broken path is off by ~1).
TEST(ResNetTest, NarrowSpatialSoftmaxBf16SpeedModeIsClose) {
  CheckParity("tiny", "model_spatial.bin", "spatial_", 0.25, 0.25,
              ResNetEncoder::Options{.bf16 = true});
}

TEST(ResNetTest, SpatialSoftmaxOnSmallAndNonSquareInputs) {
  Loaded m;
  ASSERT_NO_FATAL_FAILURE(LoadEncoder(testing::FixtureDir("tiny") + "/model_spatial.bin", &m));
  EXPECT_EQ(m.encoder->width(), 16);
  EXPECT_EQ(m.encoder->head(), "spatial_softmax");
  const int dim = m.encoder->output_dim();
  ASSERT_EQ(dim, 32);
  for (auto [h, w] : {std::pair{1, 1}, std::pair{17, 45}, std::pair{64, 31}, std::pair{96, 160}}) {
    std::vector<float> input(2 * 3 * h * w);
    for (size_t i = 0; i < input.size(); ++i) input[i] = float((i * 7919) % 101) / 50.0f - 1.0f;
    std::vector<float> batched(2 * dim);
    m.encoder->Forward(input.data(), 2, h, w, batched.data());
    std::vector<float> single(dim);
    m.encoder->Forward(input.data() + 3 * h * w, 1, h, w, single.data());
    const std::span<const float> second(batched.data() + dim, dim);
    EXPECT_LE(testing::MaxRelativeError(second, single), 1e-5) << h << "x" << w;
    for (float v : batched) ASSERT_TRUE(std::isfinite(v) && v >= -1 && v <= 1) << h << "x" << w;
    if (h <= 32 && w <= 32) {
      // A 1x1 final map: every keypoint sits at linspace(-1, 1, 1) = -1 in both coordinates.
      for (float v : batched) EXPECT_EQ(v, -1.0f) << h << "x" << w;
    }
  }
}

TEST(ResNetTest, SpatialSoftmaxLoadChecksWidthAndHead) {
  const std::string file = testing::FixtureDir("tiny") + "/model_spatial.bin";
  auto load = [&](const std::function<void(EncoderConfig&)>& edit) -> absl::Status {
    absl::StatusOr<std::unique_ptr<WeightsFile>> weights = WeightsFile::Open(file);
    if (!weights.ok()) return weights.status();
    absl::StatusOr<ModelConfig> config = ParseModelConfig((*weights)->metadata());
    if (!config.ok()) return config.status();
    EncoderConfig enc = config->encoder;
    edit(enc);
    return ResNetEncoder::Load(**weights, enc).status();
  };
  ASSERT_TRUE(load([](EncoderConfig&) {}).ok());
  // torchvision's width 64 does not fit a width-16 file: named at conv1, with the width.
  absl::Status wide = load([](EncoderConfig& c) { c.width = 64; });
  EXPECT_FALSE(wide.ok());
  EXPECT_THAT(wide.message(), HasSubstr("encoder.conv1.weight"));
  EXPECT_THAT(wide.message(), HasSubstr("encoder.width = 64"));
  EXPECT_FALSE(load([](EncoderConfig& c) { c.width = 0; }).ok());
  // More keypoints than the file has.
  absl::Status keypoints = load([](EncoderConfig& c) { c.output_dim = 64; });
  EXPECT_FALSE(keypoints.ok());
  EXPECT_THAT(keypoints.message(), HasSubstr("encoder.spatial_softmax.keypoints.weight"));
  absl::Status odd = load([](EncoderConfig& c) { c.output_dim = 31; });
  EXPECT_FALSE(odd.ok());
  EXPECT_THAT(odd.message(), HasSubstr("output_dim"));
  // Read as pooled features, the keypoint tensors are left unused.
  absl::Status pooled = load([](EncoderConfig& c) {
    c.head = "none";
    c.output_dim = 128;
  });
  EXPECT_FALSE(pooled.ok());
  EXPECT_THAT(pooled.message(), HasSubstr("encoder.spatial_softmax.keypoints"));
  // A spatial head on a file without one names the missing tensor.
  absl::StatusOr<std::unique_ptr<WeightsFile>> plain =
      WeightsFile::Open(testing::FixtureDir("tiny") + "/model.bin");
  ASSERT_TRUE(plain.ok()) << plain.status();
  EncoderConfig spatial;
  spatial.arch = "resnet18";
  spatial.head = "spatial_softmax";
  spatial.output_dim = 32;
  absl::Status missing = ResNetEncoder::Load(**plain, spatial).status();
  EXPECT_FALSE(missing.ok());
  EXPECT_THAT(missing.message(), HasSubstr("encoder.spatial_softmax.keypoints.weight"));
}

TEST(ResNetTest, WidthMetadataIsOptionalAndChecked) {
  const std::string bytes = testing::ReadFile(testing::FixtureDir("tiny") + "/model_spatial.bin");
  nlohmann::json meta = testing::WeightsMetadata(bytes);
  ASSERT_EQ(meta["encoder"]["width"], 16);
  absl::StatusOr<ModelConfig> config = ParseModelConfig(meta);
  ASSERT_TRUE(config.ok()) << config.status();
  EXPECT_EQ(config->encoder.width, 16);
  EXPECT_EQ(config->encoder.head, "spatial_softmax");
  // Files from before the field mean torchvision's 64.
  meta["encoder"].erase("width");
  config = ParseModelConfig(meta);
  ASSERT_TRUE(config.ok()) << config.status();
  EXPECT_EQ(config->encoder.width, 64);
  for (const nlohmann::json& bad :
       {nlohmann::json(0), nlohmann::json(2048), nlohmann::json("16"), nlohmann::json(16.5)}) {
    meta["encoder"]["width"] = bad;
    config = ParseModelConfig(meta);
    EXPECT_FALSE(config.ok()) << bad;
    EXPECT_THAT(config.status().message(), HasSubstr("encoder.width")) << bad;
  }
  meta["encoder"]["width"] = 16;
  meta["encoder"]["output_dim"] = 31;
  meta["layout"]["embedding_dim"] = 31;
  meta["unet"]["global_cond_dim"] = 38;
  config = ParseModelConfig(meta);
  EXPECT_FALSE(config.ok());
  EXPECT_THAT(config.status().message(), HasSubstr("must be even"));
}

// The bf16 speed mode (oneDNN builds; fp32 otherwise) is not a parity mode: its error against
// PyTorch's fp32 features is reported and bounded loosely, to catch a broken path.
TEST(ResNetFull, ResNet50Bf16SpeedModeIsClose) {
  const std::string dir = testing::FixtureDir("full");
  Loaded m;
  ASSERT_NO_FATAL_FAILURE(
      LoadEncoder(dir + "/model.bin", &m, ResNetEncoder::Options{.bf16 = true}));
  const int crop = m.config.crop;
  double worst = 0;
  for (const fs::path& path : FixtureImages(dir)) {
    const std::string name = path.stem().string();
    const NpyArray expected = testing::LoadNpy(dir + "/ref/features_" + name + ".npy");
    NpyArray pre = testing::LoadNpy(dir + "/ref/pre_" + name + ".npy");
    NormalizeChw(m.config, crop, crop, pre.f32.data());
    std::vector<float> features(m.encoder->output_dim());
    m.encoder->Forward(pre.f32.data(), 1, crop, crop, features.data());
    worst = std::max(worst, testing::MaxRelativeError(features, expected.f32));
  }
  std::printf("  resnet50 bf16 vs PyTorch fp32: max rel error %.3g\n", worst);
  ::testing::Test::RecordProperty("max_rel_error_bf16", std::to_string(worst));
  EXPECT_LE(worst, 0.1);
}

// The int8 encoder (export.py --dtype int8 --calibration: s8 weights per output channel, u8
// activations in the ranges calibrated on the fixture's source photos, the stem in bf16 where
// the CPU has it) is a speed mode: its error against PyTorch's fp32 features is reported and
// bounded loosely, to catch a broken path (a wrong scale or a lost residual is off by ~1). The
// same file with Options::int8 off runs the dequantized weights in f32: the weights' share.
ResNetEncoder::Options Int8Options() {
  return ResNetEncoder::Options{.bf16 = CpuHasAvx512Bf16() && ResNetEncoder::HasBf16Mode(),
                                .int8 = true};
}

// Measured (relative to the features' largest value): ResNet-18 3-5% (weights alone 2-3%);
// the random ResNet-50 10-19% (weights alone 5-14%: sixteen blocks of random weights amplify
// a per-channel rounding that trained ones absorb; the closed-loop judgement is on a trained
// model, docs/benchmarks.md "int8").
// (Without avx512_vnni oneDNN's u8 x s8 kernels saturate their int16 pair sums on full-range
// codes, which is why the policy runs such CPUs on the dequantized weights.)
TEST(ResNetTest, ResNet18Int8IsClose) {
  CheckParity("tiny", "model_int8.bin", "", 0.06, 0.06);
  if (!ResNetEncoder::HasInt8Mode()) GTEST_SKIP() << "built without oneDNN";
  if (!CpuHasAvx512Vnni()) GTEST_SKIP() << "no avx512_vnni";
  CheckParity("tiny", "model_int8.bin", "", 0.1, 0.1, Int8Options());
}

TEST(ResNetFull, ResNet50Int8IsClose) {
  CheckParity("full", "model_int8.bin", "", 0.25, 0.25);
  if (!ResNetEncoder::HasInt8Mode()) GTEST_SKIP() << "built without oneDNN";
  if (!CpuHasAvx512Vnni()) GTEST_SKIP() << "no avx512_vnni";
  CheckParity("full", "model_int8.bin", "", 0.3, 0.3, Int8Options());
}

// An int8 encoder's calibrated ranges are checked when it is built, each refusal naming the
// tensor; the int8 mode needs an int8 file.
TEST(ResNetTest, Int8EncoderRangesAreCheckedAtLoad) {
  const std::string dir = testing::FixtureDir("tiny");
  const std::string bytes = testing::ReadFile(dir + "/model_int8.bin");
  const nlohmann::json meta = testing::WeightsMetadata(bytes);
  testing::TempDir tmp;
  auto load = [&](const std::string& file_bytes, const ResNetEncoder::Options& options) {
    absl::StatusOr<std::unique_ptr<WeightsFile>> weights =
        WeightsFile::Open(tmp.Write("case.bin", file_bytes));
    if (!weights.ok()) return weights.status();
    absl::StatusOr<ModelConfig> config = ParseModelConfig((*weights)->metadata());
    if (!config.ok()) return config.status();
    return ResNetEncoder::Load(**weights, config->encoder, options).status();
  };
  const ResNetEncoder::Options int8 = Int8Options();
  if (ResNetEncoder::HasInt8Mode()) {
    ASSERT_TRUE(load(bytes, int8).ok());
  }
  ASSERT_TRUE(load(bytes, ResNetEncoder::Options()).ok());

  const std::string name = "encoder.layer1.0.conv1.output_max";
  size_t entry = meta["tensors"].size();
  for (size_t i = 0; i < meta["tensors"].size(); ++i) {
    if (meta["tensors"][i]["name"] == name) entry = i;
  }
  ASSERT_LT(entry, meta["tensors"].size()) << name << " not in the fixture";
  // Both modes refuse: a file whose ranges are wrong is wrong however it runs.
  for (const ResNetEncoder::Options& options : {ResNetEncoder::Options(), int8}) {
    if (options.int8 && !ResNetEncoder::HasInt8Mode()) continue;
    nlohmann::json without = meta;
    without["tensors"].erase(entry);
    absl::Status missing = load(testing::WithWeightsMetadata(bytes, without), options);
    EXPECT_THAT(std::string(missing.message()),
                ::testing::AllOf(HasSubstr(name), HasSubstr("is missing")));
    uint64_t data_offset = 0;
    std::memcpy(&data_offset, bytes.data() + 32, 8);
    const size_t at = data_offset + meta["tensors"][entry]["offset"].get<size_t>();
    // (The reader refuses the non-finite ones, the encoder the others.)
    for (float bad : {0.0f, -1.0f, std::numeric_limits<float>::quiet_NaN(),
                      std::numeric_limits<float>::infinity()}) {
      std::string patched = bytes;
      std::memcpy(patched.data() + at, &bad, 4);
      absl::Status refused = load(testing::WithWeightsMetadata(patched, meta), options);
      EXPECT_THAT(std::string(refused.message()),
                  ::testing::AllOf(HasSubstr(name), HasSubstr("finite")))
          << bad;
    }
  }
  // An encoder conv's scales must be per output channel: layer1.0.conv1 is [c, c, 3, 3], so
  // scales along axis 1 fit the reader's shape check; and none may be so small that the int8
  // sums' unit underflows.
  const std::string conv = "encoder.layer1.0.conv1.weight";
  size_t conv_entry = meta["tensors"].size(), scale_entry = conv_entry;
  for (size_t i = 0; i < meta["tensors"].size(); ++i) {
    if (meta["tensors"][i]["name"] == conv) conv_entry = i;
    if (meta["tensors"][i]["name"] == conv + ".scale") scale_entry = i;
  }
  ASSERT_LT(conv_entry, meta["tensors"].size());
  ASSERT_LT(scale_entry, meta["tensors"].size());
  ASSERT_EQ(meta["tensors"][conv_entry]["shape"][0], meta["tensors"][conv_entry]["shape"][1]);
  nlohmann::json other_axis = meta;
  other_axis["tensors"][conv_entry]["scale_axis"] = 1;
  EXPECT_THAT(
      std::string(load(testing::WithWeightsMetadata(bytes, other_axis), ResNetEncoder::Options())
                      .message()),
      ::testing::AllOf(HasSubstr(conv), HasSubstr("along axis 0")));
  {
    uint64_t data_offset = 0;
    std::memcpy(&data_offset, bytes.data() + 32, 8);
    std::string patched = bytes;
    const float tiny = 1e-30f;
    std::memcpy(
        patched.data() + data_offset + meta["tensors"][scale_entry]["offset"].get<size_t>() + 4,
        &tiny, 4);
    EXPECT_THAT(
        std::string(
            load(testing::WithWeightsMetadata(patched, meta), ResNetEncoder::Options()).message()),
        HasSubstr(conv + ".scale[1]"));
  }
  const absl::Status not_int8 =
      load(testing::ReadFile(dir + "/model_bf16.bin"), ResNetEncoder::Options{.int8 = true});
  EXPECT_EQ(not_int8.code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_THAT(not_int8.message(), HasSubstr(ResNetEncoder::HasInt8Mode() ? "not int8" : "oneDNN"));
}

// Server workers call Forward concurrently on one encoder, each with its own workspace; the
// first calls also race to build the per-shape primitives.
TEST(ResNetTest, ConcurrentForwardCallsAgree) {
  Loaded m;
  ASSERT_NO_FATAL_FAILURE(LoadEncoder(testing::FixtureDir("tiny") + "/model.bin", &m));
  const int h = 48, w = 40, dim = m.encoder->output_dim();
  std::vector<float> input(2 * 3 * h * w);
  for (size_t i = 0; i < input.size(); ++i) input[i] = float((i * 7919) % 101) / 50.0f - 1.0f;
  std::vector<std::vector<float>> results(4, std::vector<float>(2 * dim));
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t) {
    threads.emplace_back([&, t] {
      ResNetEncoder::Workspace ws;
      for (int rep = 0; rep < 3; ++rep) {
        m.encoder->Forward(input.data(), 2, h, w, results[t].data(), &ws);
      }
    });
  }
  for (std::thread& t : threads) t.join();
  std::vector<float> expected(2 * dim);
  m.encoder->Forward(input.data(), 2, h, w, expected.data());
  for (int t = 0; t < 4; ++t) EXPECT_EQ(results[t], expected) << "thread " << t;
}

TEST(ResNetTest, NonSquareAndSmallInputsRun) {
  Loaded m;
  ASSERT_NO_FATAL_FAILURE(LoadEncoder(testing::FixtureDir("tiny") + "/model.bin", &m));
  for (auto [h, w] : {std::pair{1, 1}, std::pair{17, 45}, std::pair{64, 31}}) {
    std::vector<float> input(2 * 3 * h * w);
    for (size_t i = 0; i < input.size(); ++i) input[i] = float((i * 7919) % 101) / 50.0f - 1.0f;
    std::vector<float> batched(2 * m.encoder->output_dim());
    m.encoder->Forward(input.data(), 2, h, w, batched.data());
    // Each image of the batch equals itself run alone.
    std::vector<float> single(m.encoder->output_dim());
    m.encoder->Forward(input.data() + 3 * h * w, 1, h, w, single.data());
    const std::span<const float> second(batched.data() + m.encoder->output_dim(),
                                        m.encoder->output_dim());
    EXPECT_LE(testing::MaxRelativeError(second, single), 1e-5) << h << "x" << w;
    for (float v : batched) ASSERT_TRUE(std::isfinite(v) && v >= 0) << h << "x" << w;
  }
}

TEST(ResNetTest, LoadRejectsConfigsThatDisagreeWithTheWeights) {
  const std::string file = testing::FixtureDir("tiny") + "/model.bin";
  auto load = [&](const std::function<void(EncoderConfig&)>& edit) -> absl::Status {
    absl::StatusOr<std::unique_ptr<WeightsFile>> weights = WeightsFile::Open(file);
    if (!weights.ok()) return weights.status();
    absl::StatusOr<ModelConfig> config = ParseModelConfig((*weights)->metadata());
    if (!config.ok()) return config.status();
    EncoderConfig enc = config->encoder;
    edit(enc);
    return ResNetEncoder::Load(**weights, enc).status();
  };
  ASSERT_TRUE(load([](EncoderConfig&) {}).ok());
  // ResNet-34 needs layer1.2, which a ResNet-18 file lacks.
  absl::Status deeper = load([](EncoderConfig& c) { c.arch = "resnet34"; });
  EXPECT_FALSE(deeper.ok());
  EXPECT_THAT(deeper.message(), HasSubstr("encoder.layer1.2"));
  // ResNet-50's 1x1 conv1 does not fit the file's 3x3.
  absl::Status wider = load([](EncoderConfig& c) {
    c.arch = "resnet50";
    c.output_dim = 2048;
  });
  EXPECT_FALSE(wider.ok());
  EXPECT_THAT(wider.message(), HasSubstr("encoder.layer1.0.conv1"));
  absl::Status dim = load([](EncoderConfig& c) { c.output_dim = 2048; });
  EXPECT_FALSE(dim.ok());
  EXPECT_THAT(dim.message(), HasSubstr("output_dim"));
  absl::Status head = load([](EncoderConfig& c) { c.head = "deltas_mlp"; });
  EXPECT_FALSE(head.ok());
  EXPECT_THAT(head.message(), HasSubstr("encoder.fc.0"));
  EXPECT_FALSE(load([](EncoderConfig& c) { c.arch = "vit"; }).ok());

  // A Deltas file read without its head leaves encoder.fc.* unused.
  absl::StatusOr<std::unique_ptr<WeightsFile>> deltas =
      WeightsFile::Open(testing::FixtureDir("tiny") + "/model_deltas.bin");
  ASSERT_TRUE(deltas.ok()) << deltas.status();
  EncoderConfig no_head;
  no_head.arch = "resnet18";
  no_head.output_dim = 512;
  absl::Status unused = ResNetEncoder::Load(**deltas, no_head).status();
  EXPECT_FALSE(unused.ok());
  EXPECT_THAT(unused.message(), HasSubstr("encoder.fc"));
}

}  // namespace
}  // namespace diffclone
