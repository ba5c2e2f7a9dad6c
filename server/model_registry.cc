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
  // int8 files: the U-Net's weights in int8, the encoder's in bf16, small tensors in f32.
  if (dtypes.count("i8")) return "int8";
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

}  // namespace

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
    model->is_default = registry->models_.empty();
    model->weights_dtype = WeightsDtype(model->policy->weights());
    model->unet_parameters = UnetParameters(model->policy->weights());
    model->max_batch_size = batcher_options.max_batch_size;
    model->batcher =
        std::make_unique<ModelBatcher>(model->policy.get(), model->name, batcher_options, metrics);
    metrics->AddModel(model->name, config.version, config.task, model->weights_dtype);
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
