#include "server/request_parser.h"

#include <algorithm>
#include <cmath>
#include <random>

#include "absl/strings/str_cat.h"
#include "model/preprocess.h"

namespace diffclone::server {
namespace {

using diffclone::v1::ActRequest;
using diffclone::v1::Observation;

absl::Status Invalid(auto... parts) { return absl::InvalidArgumentError(absl::StrCat(parts...)); }

// The first non-finite value of `values`, named as field[i].
absl::Status CheckFinite(const char* field, const google::protobuf::RepeatedField<float>& values) {
  for (int i = 0; i < values.size(); ++i) {
    if (!std::isfinite(values[i])) {
      return Invalid(field, "[", i, "] is ", values[i], "; every value must be finite");
    }
  }
  return absl::OkStatus();
}

// A seed for requests that set none: unpredictable across requests and servers.
uint64_t DrawSeed() {
  thread_local std::mt19937_64 rng(std::random_device{}());
  return rng();
}

absl::Status ParseImage(const Observation& obs, const ServedModel& model,
                        const RequestLimits& limits, InferenceRequest* out) {
  const std::string& name = model.name;
  if (!model.policy->has_encoder()) {
    return Invalid("observation.image: model '", name,
                   "' has no image encoder; send observation.embedding (",
                   model.info.embedding_dim(), " floats)");
  }
  if (obs.image().empty()) {
    return Invalid(
        "observation.image is empty: send a JPEG or PNG, raw RGB8 with "
        "observation.image_width and image_height, or observation.embedding");
  }
  const uint32_t w = obs.image_width(), h = obs.image_height();
  if ((w == 0) != (h == 0)) {
    return Invalid(
        "observation.image_width and observation.image_height must both be set "
        "(raw RGB8) or both be 0 (JPEG/PNG); got ",
        w, " x ", h);
  }
  auto check_size = [&](int64_t width, int64_t height) -> absl::Status {
    if (width > limits.max_image_width || width > kMaxImageSide) {
      return Invalid(
          "observation.image: ", width, " x ", height, " is wider than the server's limit of ",
          std::min<int64_t>(limits.max_image_width, kMaxImageSide), " pixels (--max_image_width)");
    }
    if (height > limits.max_image_height || height > kMaxImageSide) {
      return Invalid("observation.image: ", width, " x ", height,
                     " is taller than the server's limit of ",
                     std::min<int64_t>(limits.max_image_height, kMaxImageSide),
                     " pixels (--max_image_height)");
    }
    if (width * height > limits.max_image_pixels) {
      return Invalid("observation.image: ", width, " x ", height, " is ", width * height,
                     " pixels, over the server's limit of ", limits.max_image_pixels,
                     " (--max_image_pixels)");
    }
    // The encoder resizes the short side to `resize`: a sliver of an image would become too
    // long a strip to crop. Refused here so it cannot fail a whole batch later.
    const EncoderConfig& encoder = model.policy->config().encoder;
    const Size2 resized =
        TorchvisionResizeSize(static_cast<int>(width), static_cast<int>(height), encoder.resize);
    if (resized.width > kMaxImageSide || resized.height > kMaxImageSide ||
        resized.width < encoder.crop || resized.height < encoder.crop) {
      return Invalid("observation.image: ", width, " x ", height,
                     " is too elongated for the encoder (its short side becomes ", encoder.resize,
                     " pixels, the long one ", std::max(resized.width, resized.height), ")");
    }
    return absl::OkStatus();
  };
  if (w > 0) {
    if (absl::Status s = check_size(w, h); !s.ok()) return s;
    const uint64_t expected = uint64_t(w) * h * 3;
    if (obs.image().size() != expected) {
      return Invalid("observation.image: raw RGB8 of ", w, " x ", h, " needs ", expected,
                     " bytes, got ", obs.image().size());
    }
    out->raw_width = static_cast<int>(w);
    out->raw_height = static_cast<int>(h);
  } else {
    // The header only: decoding is compute, done on the batcher's threads.
    absl::StatusOr<ImageHeader> header = ProbeImage(obs.image());
    if (!header.ok()) return Invalid("observation.image: ", header.status().message());
    if (absl::Status s = check_size(header->width, header->height); !s.ok()) return s;
  }
  out->image = obs.image();
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<std::shared_ptr<InferenceRequest>> ParseActRequest(const ActRequest& request,
                                                                  const ServedModel& model,
                                                                  const RequestLimits& limits) {
  const Policy& policy = *model.policy;
  const LayoutConfig& layout = policy.config().layout;
  auto out = std::make_shared<InferenceRequest>();
  const Observation& obs = request.observation();

  if (obs.joint_positions_size() != layout.joint_dim) {
    return Invalid("observation.joint_positions: got ", obs.joint_positions_size(),
                   " values, model '", model.name, "' takes ", layout.joint_dim);
  }
  if (absl::Status s = CheckFinite("observation.joint_positions", obs.joint_positions()); !s.ok()) {
    return s;
  }
  out->joints.assign(obs.joint_positions().begin(), obs.joint_positions().end());

  if (obs.embedding_size() > 0) {
    if (!obs.image().empty()) {
      return Invalid("observation: send observation.image or observation.embedding, not both");
    }
    if (obs.embedding_size() != layout.embedding_dim) {
      return Invalid("observation.embedding: got ", obs.embedding_size(), " values, model '",
                     model.name, "' takes ", layout.embedding_dim);
    }
    if (absl::Status s = CheckFinite("observation.embedding", obs.embedding()); !s.ok()) return s;
    out->embedding.assign(obs.embedding().begin(), obs.embedding().end());
  } else if (absl::Status s = ParseImage(obs, model, limits, out.get()); !s.ok()) {
    return s;
  }

  const uint32_t samples = request.num_samples() == 0 ? 1 : request.num_samples();
  if (samples > uint32_t(limits.max_samples)) {
    return Invalid("num_samples: ", samples, " is over the server's limit of ", limits.max_samples,
                   " (--max_samples)");
  }
  out->num_samples = static_cast<int>(samples);

  out->options = policy.default_options();
  if (policy.is_deterministic()) {
    // bc_mlp and vinn sample nothing: the sampling settings are ignored (so a client set up
    // for a diffusion model works unchanged), but injected noise would be silently dropped
    // data, so it is refused. Samples are identical; the seed is only echoed.
    if (request.initial_noise_size() > 0) {
      return Invalid("initial_noise: model '", model.name, "' is a ", PolicyKindName(policy.kind()),
                     " policy, which is deterministic and draws no noise; leave initial_noise "
                     "empty");
    }
    out->seed = request.has_seed() ? request.seed() : 0;
    return out;
  }
  switch (request.scheduler()) {
    case diffclone::v1::SCHEDULER_UNSPECIFIED:
      break;
    case diffclone::v1::SCHEDULER_DDPM:
      out->options.kind = SchedulerKind::kDdpm;
      break;
    case diffclone::v1::SCHEDULER_DDIM:
      out->options.kind = SchedulerKind::kDdim;
      break;
    default:
      return Invalid("scheduler: unknown value ", int(request.scheduler()),
                     " (SCHEDULER_DDPM = 1, SCHEDULER_DDIM = 2)");
  }
  if (request.num_inference_steps() != 0) {
    const int max_steps = policy.config().scheduler.num_train_timesteps;
    if (request.num_inference_steps() > uint32_t(max_steps)) {
      return Invalid("num_inference_steps: ", request.num_inference_steps(), " is over model '",
                     model.name, "''s ", max_steps, " training timesteps");
    }
    out->options.num_inference_steps = static_cast<int>(request.num_inference_steps());
  }
  if (limits.max_steps > 0 && out->options.num_inference_steps > limits.max_steps) {
    if (request.num_inference_steps() != 0) {
      return Invalid("num_inference_steps: ", request.num_inference_steps(),
                     " is over the server's limit of ", limits.max_steps, " (--max_steps)");
    }
    return Invalid("num_inference_steps: unset, so model '", model.name, "''s default of ",
                   out->options.num_inference_steps,
                   " applies, which is over the server's limit of ", limits.max_steps,
                   " (--max_steps); set num_inference_steps to at most ", limits.max_steps);
  }
  if (request.has_eta()) out->options.eta = request.eta();
  if (absl::Status s = policy.ValidateOptions(out->options); !s.ok()) {
    return absl::InvalidArgumentError(s.message());
  }
  if (out->options.kind == SchedulerKind::kDdpm) out->options.eta = 0;  // Batches by settings.

  out->seed = request.has_seed() ? request.seed() : DrawSeed();
  if (request.initial_noise_size() > 0) {
    const int64_t expected = int64_t(samples) * policy.chunk_size();
    if (request.initial_noise_size() != expected) {
      return Invalid("initial_noise: got ", request.initial_noise_size(), " values, expected ",
                     expected, " (num_samples ", samples, " x horizon ", layout.horizon,
                     " x action_dim ", layout.action_dim, ")");
    }
    if (absl::Status s = CheckFinite("initial_noise", request.initial_noise()); !s.ok()) return s;
    out->initial_noise.assign(request.initial_noise().begin(), request.initial_noise().end());
  }
  return out;
}

}  // namespace diffclone::server
