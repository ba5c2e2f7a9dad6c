// model_bench: the inference core's speed on a weights file (scripts/bench.sh runs it next to
// PyTorch on the same weights and prints both with the ratios), and DecodeImage on given JPEG
// and PNG files (--decode_images, no weights needed with --only decode), and with --only peak
// the machine's arithmetic peak per precision (no weights). Prints figures, asserts nothing.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <iostream>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include <immintrin.h>
#include <nlohmann/json.hpp>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_split.h"
#include "common/file.h"
#include "model/noise.h"
#include "model/parallel.h"
#include "model/policy.h"
#include "model/preprocess.h"

ABSL_FLAG(std::string, weights, "", "Weights file (.bin) to measure.");
ABSL_FLAG(double, min_seconds, 1.0, "Minimum time spent on each measurement.");
ABSL_FLAG(int, min_iters, 3, "Minimum repetitions of each measurement.");
ABSL_FLAG(std::string, only, "",
          "Comma-separated subset: encoder,unet,chunk,decode (default all), or peak (the "
          "machine's arithmetic peak per precision, never in the default).");
ABSL_FLAG(std::string, decode_images, "",
          "Comma-separated JPEG/PNG files to time DecodeImage on (the decode rows).");
ABSL_FLAG(bool, json, false, "Print one JSON object instead of a table.");
ABSL_FLAG(int, threads, 0,
          "Threads for the encoder rows and the U-Net/chunk maths (0: all CPUs, as "
          "torch_bench.py's default).");
ABSL_FLAG(bool, bf16, false, "Also measure the encoder's bf16 speed mode.");
ABSL_FLAG(std::string, unet_batches, "1,8,16,32", "Batch sizes of the U-Net step rows.");

namespace {

using Clock = std::chrono::steady_clock;

// Median wall time of fn in milliseconds after one warm-up call.
template <typename Fn>
double MedianMs(Fn&& fn) {
  fn();
  std::vector<double> times;
  const Clock::time_point start = Clock::now();
  while (static_cast<int>(times.size()) < absl::GetFlag(FLAGS_min_iters) ||
         std::chrono::duration<double>(Clock::now() - start).count() <
             absl::GetFlag(FLAGS_min_seconds)) {
    const Clock::time_point t0 = Clock::now();
    fn();
    times.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
  }
  std::nth_element(times.begin(), times.begin() + times.size() / 2, times.end());
  return times[times.size() / 2];
}

// The arithmetic peak the roofline figures are counted against: register-only loops of 24
// independent accumulators on every thread at once (the instructions the kernels use: FMA for
// f32, VDPBF16PS for bf16, VPDPBUSD for int8; asm, because GCC 12 keeps an intrinsic
// VPDPBUSD's accumulators in memory), GFLOP/s at 2 per multiply-add.
constexpr int kPeakChains = 24;
constexpr long kPeakIterations = 20'000'000;

// One instruction on an accumulator, as asm so that it is neither folded nor spilled.
__attribute__((target("avx512f"), always_inline)) inline __m512 Fma(__m512 acc, __m512 x) {
  asm("vfmadd231ps %1, %1, %0" : "+v"(acc) : "v"(x));
  return acc;
}
__attribute__((target("avx512f,avx512bf16"), always_inline)) inline __m512 Dpbf16(__m512 acc,
                                                                                  __m512 x) {
  asm("vdpbf16ps %1, %1, %0" : "+v"(acc) : "v"(x));
  return acc;
}
__attribute__((target("avx512f,avx512vnni"), always_inline)) inline __m512i Dpbusd(__m512i acc,
                                                                                   __m512i x) {
  asm("vpdpbusd %1, %1, %0" : "+v"(acc) : "v"(x));
  return acc;
}

// kPeakIterations of Step on kPeakChains accumulators of type V (Step's own target applies
// where it is inlined; only called where the CPU has its instruction).
template <class V, V (*Step)(V, V)>
__attribute__((target("avx512f,avx512bf16,avx512vnni"))) void PeakLoop() {
  V acc[kPeakChains] = {};
  V x = {};
  for (long i = 0; i < kPeakIterations; ++i) {
#pragma GCC unroll 24
    for (int c = 0; c < kPeakChains; ++c) acc[c] = Step(acc[c], x);
    asm volatile("" : "+v"(x));
  }
  for (int c = 0; c < kPeakChains; ++c) asm volatile("" : : "v"(acc[c]));
}

// GFLOP/s of `loop` run on `threads` threads at once, `macs` multiply-adds per instruction.
double PeakGflops(void (*loop)(), int threads, double macs) {
  const Clock::time_point t0 = Clock::now();
  std::vector<std::thread> running;
  for (int t = 0; t < threads; ++t) running.emplace_back(loop);
  for (std::thread& t : running) t.join();
  const double seconds = std::chrono::duration<double>(Clock::now() - t0).count();
  return 2.0 * macs * kPeakChains * double(kPeakIterations) * threads / seconds * 1e-9;
}

// Multiply-adds of one U-Net step for one sample as the original computes it (every FiLM
// Linear included), from the weight shapes and the horizon each module runs at.
double UnetMacsPerSample(const diffclone::WeightsFile& weights, const diffclone::ModelConfig& c) {
  const int levels = static_cast<int>(c.unet.down_dims.size());
  const int horizon = c.layout.horizon;
  double macs = 0;
  for (const diffclone::TensorInfo& t : weights.tensors()) {
    if (!absl::StartsWith(t.name, "unet.") || !absl::EndsWith(t.name, "weight")) continue;
    const double numel = static_cast<double>(diffclone::NumElements(t.shape));
    if (t.shape.size() == 2) {  // Linear: once per step.
      macs += numel;
      continue;
    }
    if (t.shape.size() != 3) continue;  // GroupNorm.
    std::vector<std::string> parts = absl::StrSplit(t.name, '.');
    int level = 0;
    const std::string& where = parts[1];
    int t_len = horizon;
    if (where == "down_modules" || where == "up_modules") absl::SimpleAtoi(parts[2], &level);
    if (where == "down_modules") {
      t_len = horizon >> level;
      if (parts[3] == "2") t_len /= 2;  // Downsample: output length.
    } else if (where == "mid_modules") {
      t_len = horizon >> (levels - 1);
    } else if (where == "up_modules") {
      t_len = horizon >> (levels - 1 - level);  // ConvTranspose: per input position.
    }
    macs += numel * t_len;
  }
  return macs;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "Measures the encoder, one U-Net step and whole action chunks on a weights file, image\n"
      "decoding on given files, and the machine's peak:\n"
      "  model_bench --weights full.bin [--only encoder,unet,chunk] [--json]\n"
      "  model_bench --only decode --decode_images frame.jpg,frame.png\n"
      "  model_bench --only peak    (the machine's arithmetic peak per precision)");
  absl::ParseCommandLine(argc, argv);
  const std::string only = absl::GetFlag(FLAGS_only);
  auto wanted = [&](const char* what) { return only.empty() || absl::StrContains(only, what); };
  nlohmann::json rows = nlohmann::json::array();
  auto report = [&](const std::string& name, int batch, double ms, double gflop) {
    nlohmann::json row = {{"name", name}, {"batch", batch}, {"ms", ms}};
    if (gflop > 0) row["gflops"] = gflop / (ms * 1e-3);
    rows.push_back(row);
    if (!absl::GetFlag(FLAGS_json)) {
      std::printf("%-28s B=%-3d %10.2f ms", name.c_str(), batch, ms);
      if (gflop > 0) std::printf("  %7.1f GFLOP/s", gflop / (ms * 1e-3));
      std::printf("\n");
      std::fflush(stdout);
    }
  };

  // Decoding first: it needs no weights.
  if (wanted("decode")) {
    for (absl::string_view path :
         absl::StrSplit(absl::GetFlag(FLAGS_decode_images), ',', absl::SkipEmpty())) {
      absl::StatusOr<std::string> bytes = diffclone::ReadWholeFile(std::string(path));
      if (!bytes.ok()) {
        std::cerr << "model_bench: " << bytes.status().message() << "\n";
        return 1;
      }
      absl::StatusOr<diffclone::RgbImage> image = diffclone::DecodeImage(*bytes);
      if (!image.ok()) {
        std::cerr << "model_bench: " << path << ": " << image.status().message() << "\n";
        return 1;
      }
      const std::string name = std::string(path.substr(path.find_last_of('/') + 1));
      const double ms = MedianMs([&] {
        absl::StatusOr<diffclone::RgbImage> decoded = diffclone::DecodeImage(*bytes);
        if (!decoded.ok()) std::cerr << decoded.status() << "\n";
      });
      report("decode " + name + " " + std::to_string(image->width) + "x" +
                 std::to_string(image->height),
             1, ms, 0);
    }
    if (only == "decode") {
      if (absl::GetFlag(FLAGS_json)) std::cout << rows.dump(1) << "\n";
      return 0;
    }
  }
  if (absl::StrContains(only, "peak")) {  // Only when asked: it needs no weights.
    const int threads = absl::GetFlag(FLAGS_threads) > 0
                            ? absl::GetFlag(FLAGS_threads)
                            : std::max(1, int(std::thread::hardware_concurrency()));
    struct Peak {
      const char* name;
      bool supported;
      void (*loop)();
      double macs;  // Per instruction.
    };
    for (const Peak& p :
         {Peak{"peak f32 (FMA)", __builtin_cpu_supports("avx512f") != 0, PeakLoop<__m512, Fma>, 16},
          Peak{"peak bf16 (VDPBF16PS)", __builtin_cpu_supports("avx512bf16") != 0,
               PeakLoop<__m512, Dpbf16>, 32},
          Peak{"peak int8 (VPDPBUSD)", __builtin_cpu_supports("avx512vnni") != 0,
               PeakLoop<__m512i, Dpbusd>, 64}}) {
      if (!p.supported) continue;
      const double gflops = PeakGflops(p.loop, threads, p.macs);
      nlohmann::json row = {{"name", p.name}, {"threads", threads}, {"gflops", gflops}};
      rows.push_back(row);
      if (!absl::GetFlag(FLAGS_json))
        std::printf("%-28s T=%-3d %7.1f GFLOP/s\n", p.name, threads, gflops);
    }
    if (only == "peak") {
      if (absl::GetFlag(FLAGS_json)) std::cout << rows.dump(1) << "\n";
      return 0;
    }
  }
  diffclone::PolicyOptions options;
  options.num_threads = absl::GetFlag(FLAGS_threads) > 0
                            ? absl::GetFlag(FLAGS_threads)
                            : std::max(1, int(std::thread::hardware_concurrency()));
  absl::StatusOr<std::unique_ptr<diffclone::Policy>> loaded =
      diffclone::Policy::Load(absl::GetFlag(FLAGS_weights), options);
  if (!loaded.ok()) {
    std::cerr << "model_bench: " << loaded.status().message() << "\n";
    return 1;
  }
  const diffclone::Policy& policy = **loaded;
  const diffclone::ModelConfig& config = policy.config();
  diffclone::GaussianNoise rng(1);
  // Which precision each part runs in (weights/activations for the U-Net), for the record
  // (in --json, on every row).
  if (!absl::GetFlag(FLAGS_json)) {
    std::printf("precision: encoder %s, U-Net %s (weights/activations)\n",
                policy.encoder_precision(), policy.unet_precision().c_str());
  }
  if (wanted("encoder") && policy.has_encoder()) {
    const int crop = config.encoder.crop;
    int threads = absl::GetFlag(FLAGS_threads);
    if (threads <= 0) threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
    diffclone::ThreadPool pool(threads);
    const diffclone::ParallelFor parallel = pool.AsParallelFor();
    std::vector<std::pair<std::string, const diffclone::ResNetEncoder*>> encoders = {
        {"", policy.encoder()}};
    std::unique_ptr<diffclone::ResNetEncoder> bf16;
    if (absl::GetFlag(FLAGS_bf16)) {
      absl::StatusOr<std::unique_ptr<diffclone::ResNetEncoder>> e = diffclone::ResNetEncoder::Load(
          policy.weights(), config.encoder, diffclone::ResNetEncoder::Options{.bf16 = true});
      if (!e.ok()) {
        std::cerr << "model_bench: " << e.status().message() << "\n";
        return 1;
      }
      bf16 = *std::move(e);
      encoders.emplace_back(" bf16", bf16.get());
    }
    for (const auto& [suffix, encoder] : encoders) {
      for (int batch : {1, 8}) {
        std::vector<float> images(int64_t{batch} * 3 * crop * crop),
            features(int64_t{batch} * config.layout.embedding_dim);
        rng.Fill(images.data(), images.size());
        diffclone::ResNetEncoder::Workspace ws;
        const double ms = MedianMs([&] {
          encoder->Forward(images.data(), batch, crop, crop, features.data(), &ws, &parallel);
        });
        report(
            config.encoder.arch + " " + std::to_string(crop) + "x" + std::to_string(crop) + suffix,
            batch, ms, 2e-9 * encoder->MacsPerImage(crop, crop) * batch);
      }
    }
  }
  const int obs_size = policy.observation_size();
  const int n = policy.chunk_size();
  // BC and VINN files have no U-Net: their head is the whole "chunk" (docs/baselines.md).
  if (wanted("unet") && !policy.is_deterministic()) {
    const double macs = UnetMacsPerSample(policy.weights(), config);
    std::vector<int> batches;
    for (absl::string_view part :
         absl::StrSplit(absl::GetFlag(FLAGS_unet_batches), ',', absl::SkipEmpty())) {
      int b;
      if (!absl::SimpleAtoi(part, &b) || b < 1 || b > 4096) {
        std::cerr << "model_bench: --unet_batches: '" << part << "' is not a batch size\n";
        return 1;
      }
      batches.push_back(b);
    }
    for (int batch : batches) {
      std::vector<float> cond(int64_t{batch} * obs_size), x(int64_t{batch} * n), eps(x.size());
      rng.Fill(cond.data(), cond.size());
      rng.Fill(x.data(), x.size());
      const diffclone::ConditionalUnet1D::CondCache cache =
          policy.unet().PrecomputeCond(cond.data(), batch, policy.parallel());
      diffclone::ConditionalUnet1D::Workspace ws;
      const double ms = MedianMs([&] {
        policy.unet().Forward(x.data(), batch, config.layout.horizon, 37, cache, eps.data(), &ws,
                              policy.parallel());
      });
      report("unet step", batch, ms, 2e-9 * macs * batch);
    }
  }
  if (wanted("chunk")) {
    std::vector<std::tuple<diffclone::SchedulerKind, int, std::string>> samplers = {
        {diffclone::SchedulerKind::kDdpm, 50, "chunk ddpm-50"},
        {diffclone::SchedulerKind::kDdim, 10, "chunk ddim-10"}};
    if (policy.is_deterministic()) {
      samplers = {{diffclone::SchedulerKind::kDdpm, 1,
                   policy.kind() == diffclone::PolicyKind::kBcMlp ? "chunk bc_mlp" : "chunk vinn"}};
    }
    for (const auto& [kind, steps, name] : samplers) {
      for (int batch : {1, 16}) {
        std::vector<float> obs(int64_t{batch} * obs_size), actions(int64_t{batch} * n);
        rng.Fill(obs.data(), obs.size());
        std::vector<diffclone::SampleInputs> noise(batch);
        for (int b = 0; b < batch; ++b) noise[b].seed = b;
        const double ms = MedianMs([&] {
          absl::Status s =
              policy.Denoise(obs.data(), batch, {kind, steps, 0.0}, noise, actions.data());
          if (!s.ok()) std::cerr << s << "\n";
        });
        report(name, batch, ms, 0);
      }
    }
  }
  for (nlohmann::json& row : rows) {
    row["encoder_precision"] = policy.encoder_precision();
    row["unet_precision"] = policy.unet_precision();
  }
  if (absl::GetFlag(FLAGS_json)) std::cout << rows.dump(1) << "\n";
  return 0;
}
