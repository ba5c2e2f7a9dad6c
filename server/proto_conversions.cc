#include "server/proto_conversions.h"

#include <algorithm>
#include <cmath>
#include <random>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"
#include "model/preprocess.h"

namespace diffclone::server {
namespace {

using diffclone::v1::ActRequest;
using diffclone::v1::ActResponse;
using diffclone::v1::Observation;

diffclone::v1::Scheduler SchedulerToProto(const DenoiseOptions& options) {
  if (options.num_inference_steps == 0) return diffclone::v1::SCHEDULER_UNSPECIFIED;  // None ran.
  return options.kind == SchedulerKind::kDdim ? diffclone::v1::SCHEDULER_DDIM
                                              : diffclone::v1::SCHEDULER_DDPM;
}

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
                   model.policy->config().layout.embedding_dim, " floats)");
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
    DC_RETURN_IF_ERROR(check_size(w, h));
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
    DC_RETURN_IF_ERROR(check_size(header->width, header->height));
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
  DC_RETURN_IF_ERROR(CheckFinite("observation.joint_positions", obs.joint_positions()));
  out->joints.assign(obs.joint_positions().begin(), obs.joint_positions().end());

  if (obs.embedding_size() > 0) {
    if (!obs.image().empty()) {
      return Invalid("observation: send observation.image or observation.embedding, not both");
    }
    if (obs.embedding_size() != layout.embedding_dim) {
      return Invalid("observation.embedding: got ", obs.embedding_size(), " values, model '",
                     model.name, "' takes ", layout.embedding_dim);
    }
    DC_RETURN_IF_ERROR(CheckFinite("observation.embedding", obs.embedding()));
    out->embedding.assign(obs.embedding().begin(), obs.embedding().end());
  } else {
    DC_RETURN_IF_ERROR(ParseImage(obs, model, limits, out.get()));
  }

  const uint32_t samples = request.num_samples() == 0 ? 1 : request.num_samples();
  if (samples > uint32_t(limits.max_samples)) {
    return Invalid("num_samples: ", samples, " is over the server's limit of ", limits.max_samples,
                   " (--max_samples)");
  }
  out->num_samples = static_cast<int>(samples);

  SamplingRequest sampling;
  switch (request.scheduler()) {
    case diffclone::v1::SCHEDULER_UNSPECIFIED:
      break;
    case diffclone::v1::SCHEDULER_DDPM:
      sampling.kind = SchedulerKind::kDdpm;
      break;
    case diffclone::v1::SCHEDULER_DDIM:
      sampling.kind = SchedulerKind::kDdim;
      break;
    default:
      return Invalid("scheduler: unknown value ", int(request.scheduler()),
                     " (SCHEDULER_DDPM = 1, SCHEDULER_DDIM = 2)");
  }
  if (request.num_inference_steps() != 0)
    sampling.num_inference_steps = request.num_inference_steps();
  if (request.has_eta()) sampling.eta = request.eta();
  if (request.has_seed()) sampling.seed = request.seed();
  sampling.has_initial_noise = request.initial_noise_size() > 0;
  absl::StatusOr<Sampling> resolved = policy.ResolveSampling(sampling, model.name, DrawSeed);
  if (!resolved.ok()) return absl::InvalidArgumentError(resolved.status().message());
  out->options = resolved->options;
  out->seed = resolved->seed;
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
  if (request.initial_noise_size() > 0) {
    const int64_t expected = int64_t(samples) * policy.chunk_size();
    if (request.initial_noise_size() != expected) {
      return Invalid("initial_noise: got ", request.initial_noise_size(), " values, expected ",
                     expected, " (num_samples ", samples, " x horizon ", layout.horizon,
                     " x action_dim ", layout.action_dim, ")");
    }
    DC_RETURN_IF_ERROR(CheckFinite("initial_noise", request.initial_noise()));
    out->initial_noise.assign(request.initial_noise().begin(), request.initial_noise().end());
  }
  if (request.prefix_actions_size() > 0 || request.soft_overlap_steps() > 0) {
    if (request.soft_overlap_steps() > uint32_t(layout.horizon)) {
      return Invalid("soft_overlap_steps: ", request.soft_overlap_steps(),
                     " is over the horizon of ", layout.horizon);
    }
    out->prefix_actions.assign(request.prefix_actions().begin(), request.prefix_actions().end());
    out->prefix_soft_rows = static_cast<int>(request.soft_overlap_steps());
    DC_RETURN_IF_ERROR(policy.CheckPrefix({out->prefix_actions, out->prefix_soft_rows}));
  }
  // Deadlines and priorities. The deterministic kinds have no steps to shorten: they ignore
  // min_inference_steps, as they ignore num_inference_steps.
  if (request.min_inference_steps() > 0 && !policy.is_deterministic()) {
    if (request.min_inference_steps() > uint32_t(out->options.num_inference_steps)) {
      return Invalid("min_inference_steps: ", request.min_inference_steps(),
                     " is over the request's ", out->options.num_inference_steps,
                     " steps (num_inference_steps, or the model's default)");
    }
    out->min_inference_steps = static_cast<int>(request.min_inference_steps());
  }
  if (request.priority() > kMaxPriority) {
    return Invalid("priority: ", request.priority(), " is outside [0, ", kMaxPriority, "]");
  }
  out->priority = static_cast<int>(request.priority());
  if (request.latency_budget_ms() > 0) {
    out->deadline = std::min(out->deadline,
                             out->arrival + std::chrono::milliseconds(request.latency_budget_ms()));
  }
  if (request.queue_timeout_ms() > 0) {
    out->start_by = out->arrival + std::chrono::milliseconds(request.queue_timeout_ms());
  }
  return out;
}

void FillActResponse(const ServedModel& model, const SampleResult& result, int64_t timestamp_ns,
                     uint64_t request_index, ActResponse* out) {
  const ModelConfig& config = model.policy->config();
  out->mutable_actions()->Assign(result.actions.begin(), result.actions.end());
  out->set_horizon(config.layout.horizon);
  out->set_action_dim(config.layout.action_dim);
  out->set_execute_steps(config.layout.execute_steps);
  out->set_model(model.name);
  out->set_model_version(config.version);
  out->set_sample_index(result.sample_index);
  out->set_seed(result.seed);
  out->set_scheduler(SchedulerToProto(result.options));
  out->set_num_inference_steps(result.options.num_inference_steps);
  out->set_batch_size(result.batch_size);
  diffclone::v1::Timings* t = out->mutable_timings();
  t->set_queue_ms(result.queue_ms);
  t->set_decode_ms(result.decode_ms);
  t->set_encode_ms(result.encode_ms);
  t->set_denoise_ms(result.denoise_ms);
  t->set_total_ms(result.total_ms);
  out->set_observation_timestamp_ns(timestamp_ns);
  out->set_request_index(request_index);
}

diffclone::v1::ModelInfo ModelInfoProto(const ServedModel& m) {
  const Policy& policy = *m.policy;
  const ModelConfig& c = policy.config();
  diffclone::v1::ModelInfo info;
  info.set_name(m.name);
  info.set_version(c.version);
  info.set_task(c.task);
  info.set_is_default(m.is_default);
  info.set_joint_dim(c.layout.joint_dim);
  info.set_embedding_dim(c.layout.embedding_dim);
  info.set_has_encoder(policy.has_encoder());
  info.set_encoder(policy.has_encoder() ? c.encoder.arch : "none");
  info.set_image_crop(policy.has_encoder() ? c.encoder.crop : 0);
  info.set_n_obs_steps(c.layout.n_obs_steps);
  info.set_horizon(c.layout.horizon);
  info.set_action_dim(c.layout.action_dim);
  info.set_execute_steps(c.layout.execute_steps);
  // The deterministic kinds: no scheduler, 0 steps (a request's settings are ignored).
  const DenoiseOptions defaults = policy.default_options();
  info.set_default_scheduler(SchedulerToProto(defaults));
  info.set_default_num_inference_steps(defaults.num_inference_steps);
  info.set_default_eta(static_cast<float>(defaults.eta));
  info.set_num_train_timesteps(policy.num_train_timesteps());
  info.set_policy_kind(PolicyKindName(c.policy.kind));
  if (c.policy.kind == PolicyKind::kBcMlp) {
    for (int d : c.policy.hidden_dims) info.add_bc_hidden_dims(d);
  } else if (c.policy.kind == PolicyKind::kVinn) {
    info.set_vinn_k(c.policy.k);
    info.set_vinn_keys(c.policy.num_keys);
  }
  info.set_weights_dtype(m.weights_dtype);
  info.set_unet_parameters(m.unet_parameters);
  info.set_max_batch_size(m.max_batch_size);
  info.set_encoder_precision(policy.encoder_precision());
  info.set_unet_precision(policy.unet_precision());
  info.set_supports_prefix_actions(policy.supports_prefix());
  info.set_batching(BatchingModeName(m.batcher->batching()));
  return info;
}

}  // namespace diffclone::server
