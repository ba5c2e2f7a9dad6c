// diffclone_infer: one observation through a policy weights file, the action chunk as JSON.
#include <chrono>
#include <cstdio>
#include <iostream>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "common/file.h"
#include "common/npy.h"
#include "common/status_macros.h"
#include "model/policy.h"

ABSL_FLAG(std::string, weights, "", "Policy weights file (.bin, made by model/python/export.py).");
ABSL_FLAG(std::string, image, "", "Camera image (JPEG or PNG). Either this or --embedding.");
ABSL_FLAG(std::string, embedding, "",
          "Precomputed image embedding: .npy float32, embedding_dim values (C order).");
ABSL_FLAG(std::string, joints, "",
          "Joint positions in radians, comma-separated (joint_dim values).");
ABSL_FLAG(std::string, scheduler, "", "ddpm or ddim (default: the model's).");
ABSL_FLAG(int, steps, 0, "Denoising steps (default: the model's).");
ABSL_FLAG(std::optional<double>, eta, std::nullopt,
          "DDIM eta in [0, 1] (0 = deterministic; default: the model's).");
ABSL_FLAG(uint64_t, seed, 0, "Seed of the sampling noise.");
ABSL_FLAG(int, threads, 0, "Threads for the encoder and denoising maths (0: one per CPU).");
ABSL_FLAG(std::string, initial_noise, "",
          "Inject x_T: .npy float32 of shape (horizon, action_dim), e.g. (16, 7).");
ABSL_FLAG(std::string, step_noise, "",
          "Inject the per-step noise: .npy float32 of shape (steps, horizon, action_dim).");

namespace {

using Clock = std::chrono::steady_clock;

double MsSince(Clock::time_point start) {
  return std::chrono::duration<double, std::milli>(Clock::now() - start).count();
}

int Fail(const std::string& message) {
  std::cerr << "diffclone_infer: " << message << "\n";
  return 1;
}

absl::StatusOr<std::vector<float>> ReadNpyValues(const std::string& flag, const std::string& path,
                                                 const diffclone::Shape& expected) {
  DC_ASSIGN_OR_RETURN(diffclone::NpyArray array, diffclone::ReadNpy(path));
  if (array.dtype != diffclone::kNpyFloat32) {
    return absl::InvalidArgumentError(
        absl::StrCat("--", flag, " ", path, ": must be float32, not ", array.dtype.Name()));
  }
  // A 1-D embedding may also come as (1, N): only the element count must match for it.
  const bool same = expected.size() == 1 ? diffclone::NumElements(array.shape) == expected[0]
                                         : array.shape == expected;
  if (!same) {
    return absl::InvalidArgumentError(
        absl::StrCat("--", flag, " ", path, ": shape ", diffclone::ShapeString(array.shape),
                     ", expected ", diffclone::ShapeString(expected)));
  }
  return std::move(array.f32);
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "Runs one observation through a DiffClone policy and prints the action chunk as JSON:\n"
      "  diffclone_infer --weights W (--image IMG | --embedding E.npy) --joints j1,...,j7\n"
      "      [--scheduler ddpm|ddim] [--steps N] [--eta X] [--seed S] [--initial_noise N.npy]\n"
      "Output: {\"actions\": [[action_dim floats] x horizon], \"timing_ms\": {...}, ...}");
  absl::ParseCommandLine(argc, argv);
  const Clock::time_point start = Clock::now();

  const std::string weights_path = absl::GetFlag(FLAGS_weights);
  if (weights_path.empty()) return Fail("--weights is required");
  const std::string image_path = absl::GetFlag(FLAGS_image);
  const std::string embedding_path = absl::GetFlag(FLAGS_embedding);
  if (image_path.empty() == embedding_path.empty()) {
    return Fail("give exactly one of --image and --embedding");
  }

  absl::StatusOr<std::unique_ptr<diffclone::Policy>> loaded = diffclone::Policy::Load(
      weights_path,
      diffclone::PolicyOptions{.num_threads = absl::GetFlag(FLAGS_threads) > 0
                                                  ? absl::GetFlag(FLAGS_threads)
                                                  : int(std::thread::hardware_concurrency())});
  if (!loaded.ok()) return Fail(std::string(loaded.status().message()));
  const diffclone::Policy& policy = **loaded;
  const diffclone::ModelConfig& config = policy.config();
  const diffclone::LayoutConfig& layout = config.layout;
  const double load_ms = MsSince(start);
  if (layout.n_obs_steps != 1) {
    return Fail(absl::StrCat(weights_path, ": the model stacks ", layout.n_obs_steps,
                             " observations; this tool sends one"));
  }

  std::vector<float> joints;
  for (absl::string_view part :
       absl::StrSplit(absl::GetFlag(FLAGS_joints), ',', absl::SkipEmpty())) {
    float v;
    if (!absl::SimpleAtof(part, &v) || !std::isfinite(v)) {
      return Fail(absl::StrCat("--joints: '", part, "' is not a finite number"));
    }
    joints.push_back(v);
  }
  if (static_cast<int>(joints.size()) != layout.joint_dim) {
    return Fail(absl::StrCat("--joints: got ", joints.size(), " values, the model takes ",
                             layout.joint_dim));
  }

  diffclone::DenoiseOptions options = policy.default_options();
  const std::string scheduler = absl::GetFlag(FLAGS_scheduler);
  if (scheduler == "ddim") {
    options.kind = diffclone::SchedulerKind::kDdim;
  } else if (scheduler == "ddpm") {
    options.kind = diffclone::SchedulerKind::kDdpm;
  } else if (!scheduler.empty()) {
    return Fail(absl::StrCat("--scheduler: '", scheduler, "' is not ddpm or ddim"));
  }
  if (absl::GetFlag(FLAGS_steps) != 0) options.num_inference_steps = absl::GetFlag(FLAGS_steps);
  if (absl::GetFlag(FLAGS_eta).has_value()) options.eta = *absl::GetFlag(FLAGS_eta);
  if (absl::Status s = policy.ValidateOptions(options); !s.ok()) {
    return Fail(absl::StrCat("--steps/--eta: ", s.message()));
  }

  // Observation = concat(joints, embedding), the order the model was trained with.
  std::vector<float> observation(joints);
  observation.resize(policy.observation_size());
  double decode_ms = 0, encode_ms = 0;
  if (!embedding_path.empty()) {
    absl::StatusOr<std::vector<float>> e =
        ReadNpyValues("embedding", embedding_path, {layout.embedding_dim});
    if (!e.ok()) return Fail(std::string(e.status().message()));
    std::copy(e->begin(), e->end(), observation.begin() + layout.joint_dim);
  } else {
    absl::StatusOr<std::string> bytes = diffclone::ReadWholeFile(image_path);
    if (!bytes.ok()) return Fail(absl::StrCat("--image ", bytes.status().message()));
    Clock::time_point t0 = Clock::now();
    absl::StatusOr<diffclone::RgbImage> image = diffclone::DecodeImage(*bytes);
    if (!image.ok())
      return Fail(absl::StrCat("--image ", image_path, ": ", image.status().message()));
    decode_ms = MsSince(t0);
    t0 = Clock::now();
    const diffclone::RgbImageView view(*image);
    if (absl::Status s = policy.Encode({&view, 1}, observation.data() + layout.joint_dim);
        !s.ok()) {
      return Fail(absl::StrCat("--image ", image_path, ": ", s.message()));
    }
    encode_ms = MsSince(t0);
  }

  std::vector<float> initial_noise, step_noise;
  if (const std::string path = absl::GetFlag(FLAGS_initial_noise); !path.empty()) {
    absl::StatusOr<std::vector<float>> v =
        ReadNpyValues("initial_noise", path, {layout.horizon, layout.action_dim});
    if (!v.ok()) return Fail(std::string(v.status().message()));
    initial_noise = *std::move(v);
  }
  if (const std::string path = absl::GetFlag(FLAGS_step_noise); !path.empty()) {
    absl::StatusOr<std::vector<float>> v = ReadNpyValues(
        "step_noise", path, {options.num_inference_steps, layout.horizon, layout.action_dim});
    if (!v.ok()) return Fail(std::string(v.status().message()));
    step_noise = *std::move(v);
  }
  const diffclone::SampleInputs noise{absl::GetFlag(FLAGS_seed), initial_noise, step_noise, {}};
  std::vector<float> actions(policy.chunk_size());
  const Clock::time_point t0 = Clock::now();
  if (absl::Status s = policy.Denoise(observation.data(), 1, options, {&noise, 1}, actions.data());
      !s.ok()) {
    return Fail(std::string(s.message()));
  }
  const double denoise_ms = MsSince(t0);

  nlohmann::json out;
  nlohmann::json rows = nlohmann::json::array();
  for (int t = 0; t < layout.horizon; ++t) {
    rows.push_back(std::vector<float>(actions.begin() + t * layout.action_dim,
                                      actions.begin() + (t + 1) * layout.action_dim));
  }
  out["actions"] = std::move(rows);
  out["horizon"] = layout.horizon;
  out["action_dim"] = layout.action_dim;
  out["execute_steps"] = layout.execute_steps;
  out["model"] = config.name;
  out["policy_kind"] = diffclone::PolicyKindName(policy.kind());
  out["encoder_precision"] = policy.encoder_precision();
  out["unet_precision"] = policy.unet_precision();
  if (policy.is_deterministic()) {  // bc_mlp, vinn: --scheduler, --steps, --seed do nothing.
    out["scheduler"] = "none";
    out["steps"] = 0;
  } else {
    out["scheduler"] = options.kind == diffclone::SchedulerKind::kDdim ? "ddim" : "ddpm";
    out["steps"] = options.num_inference_steps;
  }
  out["seed"] = absl::GetFlag(FLAGS_seed);
  out["timing_ms"] = {{"load", load_ms},
                      {"decode", decode_ms},
                      {"encode", encode_ms},
                      {"denoise", denoise_ms},
                      {"total", MsSince(start)}};
  std::cout << out.dump() << "\n";
  return 0;
}
