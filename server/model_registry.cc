#include "server/model_registry.h"

#include <filesystem>
#include <set>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"

namespace diffclone::server {
namespace {

std::string WeightsDtype(const WeightsFile& weights) {
  std::set<std::string> dtypes;
  for (const TensorInfo& t : weights.tensors()) dtypes.insert(DTypeName(t.dtype));
  if (dtypes.size() == 1) return *dtypes.begin();
  // Half files keep small tensors (norms, biases) in f32: name the half type when there is one.
  for (const char* half : {"bf16", "f16"}) {
    if (dtypes.count(half)) return dtypes.size() == 2 && dtypes.count("f32") ? half : "mixed";
  }
  return "mixed";
}

uint64_t UnetParameters(const WeightsFile& weights) {
  uint64_t n = 0;
  for (const TensorInfo& t : weights.tensors()) {
    if (t.name.rfind("unet.", 0) == 0) n += uint64_t(NumElements(t.shape));
  }
  return n;
}

diffclone::v1::ModelInfo MakeInfo(const ServedModel& m, bool is_default, int max_batch_size) {
  const ModelConfig& c = m.policy->config();
  diffclone::v1::ModelInfo info;
  info.set_name(m.name);
  info.set_version(c.version);
  info.set_task(c.task);
  info.set_is_default(is_default);
  info.set_joint_dim(c.layout.joint_dim);
  info.set_embedding_dim(c.layout.embedding_dim);
  info.set_has_encoder(m.policy->has_encoder());
  info.set_encoder(m.policy->has_encoder() ? c.encoder.arch : "none");
  info.set_image_crop(m.policy->has_encoder() ? c.encoder.crop : 0);
  info.set_n_obs_steps(c.layout.n_obs_steps);
  info.set_horizon(c.layout.horizon);
  info.set_action_dim(c.layout.action_dim);
  info.set_execute_steps(c.layout.execute_steps);
  if (m.policy->is_deterministic()) {
    // No sampling: scheduler, steps, eta and seed of a request are ignored.
    info.set_default_scheduler(diffclone::v1::SCHEDULER_UNSPECIFIED);
    info.set_default_num_inference_steps(0);
    info.set_default_eta(0);
    info.set_num_train_timesteps(0);
  } else {
    info.set_default_scheduler(SchedulerToProto(c.scheduler.default_kind));
    info.set_default_num_inference_steps(c.scheduler.num_inference_steps);
    info.set_default_eta(static_cast<float>(c.scheduler.eta));
    info.set_num_train_timesteps(c.scheduler.num_train_timesteps);
  }
  info.set_policy_kind(PolicyKindName(c.policy.kind));
  if (c.policy.kind == PolicyKind::kBcMlp) {
    for (int d : c.policy.hidden_dims) info.add_bc_hidden_dims(d);
  } else if (c.policy.kind == PolicyKind::kVinn) {
    info.set_vinn_k(c.policy.k);
    info.set_vinn_keys(c.policy.num_keys);
  }
  info.set_weights_dtype(WeightsDtype(m.policy->weights()));
  info.set_unet_parameters(UnetParameters(m.policy->weights()));
  info.set_max_batch_size(max_batch_size);
  info.set_encoder_precision(m.policy->encoder_precision());
  return info;
}

}  // namespace

diffclone::v1::Scheduler SchedulerToProto(SchedulerKind kind) {
  return kind == SchedulerKind::kDdim ? diffclone::v1::SCHEDULER_DDIM
                                      : diffclone::v1::SCHEDULER_DDPM;
}

absl::StatusOr<std::unique_ptr<ModelRegistry>> ModelRegistry::Load(
    const std::vector<std::string>& paths, const PolicyOptions& policy_options,
    const BatcherOptions& batcher_options, ServerMetrics* metrics) {
  if (paths.empty()) return absl::InvalidArgumentError("no weights file given (--weights)");
  auto registry = std::unique_ptr<ModelRegistry>(new ModelRegistry());
  for (const std::string& path : paths) {
    absl::StatusOr<std::unique_ptr<Policy>> policy = Policy::Load(path, policy_options);
    if (!policy.ok()) return policy.status();
    const ModelConfig& config = (*policy)->config();
    if (config.layout.n_obs_steps != 1) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ": the model stacks ", config.layout.n_obs_steps,
                       " observations; this server conditions on the latest one only"));
    }
    auto model = std::make_unique<ServedModel>();
    model->name = config.task.empty() ? std::filesystem::path(path).stem().string() : config.task;
    model->path = path;
    for (const auto& other : registry->models_) {
      if (other->name == model->name) {
        return absl::InvalidArgumentError(
            absl::StrCat(path, ": its model name '", model->name, "' is taken by ", other->path,
                         " (models are named by their task; export one with another --task)"));
      }
    }
    model->policy = *std::move(policy);
    model->info = MakeInfo(*model, registry->models_.empty(), batcher_options.max_batch_size);
    model->batcher =
        std::make_unique<ModelBatcher>(model->policy.get(), model->name, batcher_options, metrics);
    metrics->AddModel(model->name, config.version, config.task, model->info.weights_dtype());
    registry->models_.push_back(std::move(model));
  }
  return registry;
}

absl::StatusOr<const ServedModel*> ModelRegistry::Resolve(const std::string& name) const {
  if (name.empty()) return models_.front().get();
  for (const auto& m : models_) {
    if (m->name == name) return m.get();
  }
  std::vector<std::string> names;
  for (const auto& m : models_) names.push_back(m->name);
  return absl::NotFoundError(absl::StrCat("model: no model named '", name,
                                          "' (loaded: ", absl::StrJoin(names, ", "), ")"));
}

absl::Status ModelRegistry::Warmup() {
  for (const auto& m : models_) {
    if (absl::Status s = m->batcher->Warmup(); !s.ok()) {
      return absl::InternalError(absl::StrCat(m->path, ": warm-up failed: ", s.message()));
    }
  }
  return absl::OkStatus();
}

void ModelRegistry::Stop() {
  for (const auto& m : models_) m->batcher->Stop();
}

}  // namespace diffclone::server
