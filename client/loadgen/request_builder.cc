#include "client/loadgen/request_builder.h"

#include <cmath>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"

namespace diffclone::loadgen {

absl::StatusOr<v1::ActRequest> BuildActRequest(const RequestSpec& spec,
                                               const v1::ModelInfo& model) {
  const std::string model_name = model.name().empty() ? std::string("(default)") : model.name();
  if (!spec.image.empty() && spec.embedding_zeros) {
    return absl::InvalidArgumentError("--image and --embedding_zeros exclude each other");
  }
  v1::ActRequest request;
  request.set_model(spec.model);
  v1::Observation* obs = request.mutable_observation();

  if (spec.joints.has_value()) {
    if (spec.joints->size() != model.joint_dim()) {
      return absl::InvalidArgumentError(absl::StrCat("--joints: ", spec.joints->size(),
                                                     " values, but model ", model_name,
                                                     " has joint_dim ", model.joint_dim()));
    }
    obs->mutable_joint_positions()->Add(spec.joints->begin(), spec.joints->end());
  } else {
    obs->mutable_joint_positions()->Resize(static_cast<int>(model.joint_dim()), 0.0f);
  }

  if (!spec.image.empty()) {
    if (!model.has_encoder()) {
      return absl::InvalidArgumentError(absl::StrCat(
          "--image: model ", model_name, " has no image encoder and takes only embeddings"));
    }
    if (!IsJpegOrPng(spec.image)) {
      return absl::InvalidArgumentError("--image: not a JPEG or PNG file");
    }
    obs->set_image(spec.image);
  } else {
    if (model.embedding_dim() == 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("model ", model_name, " reports embedding_dim 0: pass --image"));
    }
    obs->mutable_embedding()->Resize(static_cast<int>(model.embedding_dim()), 0.0f);
  }

  if (spec.priority > kMaxPriority) {
    return absl::InvalidArgumentError(
        absl::StrCat("--priority: ", spec.priority, " is not between 0 and ", kMaxPriority));
  }
  // The request's steps: its own, else the model's default (0 for the baselines, which have
  // none and ignore both).
  const uint32_t steps =
      spec.num_inference_steps > 0 ? spec.num_inference_steps : model.default_num_inference_steps();
  if (steps > 0 && spec.min_inference_steps > steps) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--min_steps: ", spec.min_inference_steps, " is more than the request's ", steps,
        " denoising steps (",
        spec.num_inference_steps > 0 ? "--steps" : absl::StrCat("model ", model_name, "'s default"),
        ")"));
  }
  request.set_min_inference_steps(spec.min_inference_steps);
  request.set_latency_budget_ms(spec.latency_budget_ms);
  request.set_priority(spec.priority);
  request.set_queue_timeout_ms(spec.queue_timeout_ms);
  request.set_num_samples(spec.num_samples);
  request.set_num_inference_steps(spec.num_inference_steps);
  request.set_scheduler(spec.scheduler);
  if (spec.seed.has_value()) request.set_seed(*spec.seed);
  return request;
}

absl::StatusOr<std::vector<float>> ParseJoints(absl::string_view text) {
  std::vector<float> values;
  if (absl::StripAsciiWhitespace(text).empty()) {
    return absl::InvalidArgumentError("--joints: empty list");
  }
  for (absl::string_view part : absl::StrSplit(text, ',')) {
    part = absl::StripAsciiWhitespace(part);
    float v = 0;
    if (!absl::SimpleAtof(part, &v) || !std::isfinite(v)) {
      return absl::InvalidArgumentError(
          absl::StrCat("--joints: '", part, "' is not a finite number"));
    }
    values.push_back(v);
  }
  return values;
}

absl::StatusOr<v1::Scheduler> ParseScheduler(absl::string_view text) {
  const std::string name = absl::AsciiStrToLower(absl::StripAsciiWhitespace(text));
  if (name.empty()) return v1::SCHEDULER_UNSPECIFIED;
  if (name == "ddpm") return v1::SCHEDULER_DDPM;
  if (name == "ddim") return v1::SCHEDULER_DDIM;
  return absl::InvalidArgumentError(
      absl::StrCat("--scheduler: '", text, "' is neither ddpm nor ddim"));
}

bool IsJpegOrPng(absl::string_view bytes) {
  return absl::StartsWith(bytes, "\xFF\xD8\xFF") || absl::StartsWith(bytes, "\x89PNG\r\n\x1A\n");
}

}  // namespace diffclone::loadgen
