#include "model/model_config.h"

#include <algorithm>
#include <cmath>
#include <utility>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

using nlohmann::json;

constexpr size_t kMaxUnetLevels = 16;
// The U-Net caches the time terms of every training timestep (ConditionalUnet1D).
constexpr int kMaxTrainTimesteps = 4096;
// 16x torchvision's: layer4 then has 8192 (BasicBlock) or 32768 (Bottleneck) channels.
constexpr int kMaxEncoderWidth = 1024;
// VINN's stored training samples (2^24 x 64 f32 keys are 4 GiB) and neighbours per chunk.
constexpr int kMaxVinnKeys = 1 << 24;
constexpr int kMaxVinnK = 4096;

// Reads optional metadata fields with a type check; errors name the dotted path.
class FieldReader {
 public:
  FieldReader(const json& object, std::string path) : object_(object), path_(std::move(path)) {}

  // Every size a file can set is bounded, so no product of them overflows and no table it
  // sizes can be absurd (the file is untrusted input).
  absl::Status Int(const char* key, int* out, int min_value = 0, int max_value = 1 << 16) {
    const json* v = Find(key);
    if (v == nullptr) return absl::OkStatus();
    if (!v->is_number_integer()) return Bad(key, "an integer");
    const int64_t x = v->get<int64_t>();
    if (x < min_value || x > max_value) {
      return absl::InvalidArgumentError(absl::StrCat("metadata field '", path_, key, "' = ", x,
                                                     " is outside [", min_value, ", ", max_value,
                                                     "]"));
    }
    *out = static_cast<int>(x);
    return absl::OkStatus();
  }
  absl::Status Double(const char* key, double* out) {
    const json* v = Find(key);
    if (v == nullptr) return absl::OkStatus();
    if (!v->is_number()) return Bad(key, "a number");
    *out = v->get<double>();
    return absl::OkStatus();
  }
  absl::Status Bool(const char* key, bool* out) {
    const json* v = Find(key);
    if (v == nullptr) return absl::OkStatus();
    if (!v->is_boolean()) return Bad(key, "true or false");
    *out = v->get<bool>();
    return absl::OkStatus();
  }
  absl::Status String(const char* key, std::string* out) {
    const json* v = Find(key);
    if (v == nullptr) return absl::OkStatus();
    if (!v->is_string()) return Bad(key, "a string");
    *out = v->get<std::string>();
    return absl::OkStatus();
  }
  absl::Status IntList(const char* key, std::vector<int>* out, bool allow_empty = false) {
    const char* what = allow_empty ? "a list of 0 to 16 integers in [1, 65536]"
                                   : "a list of 1 to 16 integers in [1, 65536]";
    const json* v = Find(key);
    if (v == nullptr) return absl::OkStatus();
    if (!v->is_array() || (v->empty() && !allow_empty)) return Bad(key, what);
    out->clear();
    for (const json& e : *v) {
      if (!e.is_number_integer() || e.get<int64_t>() < 1 || e.get<int64_t>() > (1 << 16) ||
          out->size() >= kMaxUnetLevels) {
        return Bad(key, what);
      }
      out->push_back(static_cast<int>(e.get<int64_t>()));
    }
    return absl::OkStatus();
  }
  // Three numbers that a float holds (|x| <= 1e6, so the conversion is defined and the image
  // normalization stays finite), each above 0 when `positive`.
  absl::Status Floats3(const char* key, float out[3], bool positive = false) {
    const char* what =
        positive ? "a list of 3 numbers in (0, 1e6]" : "a list of 3 numbers in [-1e6, 1e6]";
    const json* v = Find(key);
    if (v == nullptr) return absl::OkStatus();
    if (!v->is_array() || v->size() != 3) return Bad(key, what);
    for (int i = 0; i < 3; ++i) {
      if (!(*v)[i].is_number()) return Bad(key, what);
      const double x = (*v)[i].get<double>();
      if (!(std::abs(x) <= 1e6) || (positive && !(x > 0))) return Bad(key, what);
      out[i] = static_cast<float>(x);
    }
    return absl::OkStatus();
  }
  absl::Status OneOf(const char* key, const std::string& value,
                     std::initializer_list<const char*> allowed) {
    return OneOf(key, value, std::vector<const char*>(allowed));
  }
  absl::Status OneOf(const char* key, const std::string& value,
                     const std::vector<const char*>& allowed) {
    for (const char* a : allowed) {
      if (value == a) return absl::OkStatus();
    }
    std::string list;
    for (const char* a : allowed) absl::StrAppend(&list, list.empty() ? "" : ", ", a);
    return absl::InvalidArgumentError(
        absl::StrCat("metadata field '", path_, key, "' = '", value, "' is not one of: ", list));
  }

 private:
  const json* Find(const char* key) const {
    auto it = object_.find(key);
    return it == object_.end() || it->is_null() ? nullptr : &*it;
  }
  absl::Status Bad(const char* key, const char* what) const {
    return absl::InvalidArgumentError(
        absl::StrCat("metadata field '", path_, key, "' must be ", what));
  }

  const json& object_;
  std::string path_;
};

absl::StatusOr<const json*> Section(const json& metadata, const char* key, bool required) {
  auto it = metadata.find(key);
  if (it == metadata.end()) {
    if (required) {
      return absl::InvalidArgumentError(absl::StrCat("metadata section '", key, "' is missing"));
    }
    static const json kEmpty = json::object();
    return &kEmpty;
  }
  if (!it->is_object()) {
    return absl::InvalidArgumentError(
        absl::StrCat("metadata section '", key, "' is not an object"));
  }
  return &*it;
}

// The baselines' files have no U-Net or scheduler: a section for them means the file and its
// policy.kind disagree.
absl::Status CheckAbsent(const json& metadata, const char* key, const std::string& kind) {
  if (metadata.contains(key) && !metadata[key].is_null()) {
    return absl::InvalidArgumentError(absl::StrCat("metadata section '", key,
                                                   "' belongs to diffusion policies, but "
                                                   "policy.kind is '",
                                                   kind, "'"));
  }
  return absl::OkStatus();
}

absl::Status ParsePolicy(const json& metadata, PolicyConfig* p) {
  DC_ASSIGN_OR_RETURN(const json* section, Section(metadata, "policy", false));
  FieldReader r(*section, "policy.");
  std::string kind = "diffusion";
  DC_RETURN_IF_ERROR(r.String("kind", &kind));
  DC_RETURN_IF_ERROR(r.OneOf("kind", kind, {"diffusion", "bc_mlp", "vinn"}));
  p->kind = kind == "bc_mlp" ? PolicyKind::kBcMlp
            : kind == "vinn" ? PolicyKind::kVinn
                             : PolicyKind::kDiffusion;
  // Each kind's own fields only: another kind's is a sign of a confused exporter.
  std::vector<std::string> allowed = {"kind"};
  if (p->kind == PolicyKind::kBcMlp) allowed.push_back("hidden_dims");
  if (p->kind == PolicyKind::kVinn) allowed.insert(allowed.end(), {"k", "num_keys"});
  for (const auto& [key, value] : section->items()) {
    if (std::find(allowed.begin(), allowed.end(), key) == allowed.end()) {
      return absl::InvalidArgumentError(absl::StrCat(
          "metadata field 'policy.", key, "' is not a field of policy.kind '", kind, "'"));
    }
  }
  if (p->kind == PolicyKind::kBcMlp) {
    DC_RETURN_IF_ERROR(r.IntList("hidden_dims", &p->hidden_dims, /*allow_empty=*/true));
  } else if (p->kind == PolicyKind::kVinn) {
    if (!section->contains("num_keys") || !section->contains("k")) {
      return absl::InvalidArgumentError(
          "metadata fields 'policy.k' and 'policy.num_keys' are required for policy.kind 'vinn'");
    }
    DC_RETURN_IF_ERROR(r.Int("num_keys", &p->num_keys, 1, kMaxVinnKeys));
    DC_RETURN_IF_ERROR(r.Int("k", &p->k, 1, kMaxVinnK));
    if (p->k > p->num_keys) {
      return absl::InvalidArgumentError(absl::StrCat("metadata field 'policy.k' = ", p->k,
                                                     " exceeds policy.num_keys = ", p->num_keys));
    }
  }
  return absl::OkStatus();
}

absl::Status ParseNormalizer(const json& metadata, NormalizerConfig* out) {
  DC_ASSIGN_OR_RETURN(const json* norm, Section(metadata, "normalizer", false));
  FieldReader n(*norm, "normalizer.");
  DC_RETURN_IF_ERROR(n.String("type", &out->type));
  return n.OneOf("type", out->type, {"mean_std", "min_max"});
}

// The checks every kind shares: the encoder's output is the layout's embedding.
absl::Status CheckLayoutAndEncoder(const ModelConfig& c) {
  if (c.encoder.head == "spatial_softmax" && c.encoder.output_dim % 2 != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("encoder.output_dim = ", c.encoder.output_dim,
                     " must be even for the spatial_softmax head (x and y per keypoint)"));
  }
  if (c.encoder.arch != "none" && c.encoder.output_dim != c.layout.embedding_dim) {
    return absl::InvalidArgumentError(
        absl::StrCat("encoder.output_dim = ", c.encoder.output_dim,
                     " but layout.embedding_dim = ", c.layout.embedding_dim));
  }
  if (c.layout.execute_steps > c.layout.horizon) {
    return absl::InvalidArgumentError(absl::StrCat(
        "layout.execute_steps = ", c.layout.execute_steps, " exceeds horizon ", c.layout.horizon));
  }
  if (c.encoder.crop > c.encoder.resize) {
    return absl::InvalidArgumentError(absl::StrCat("encoder.crop = ", c.encoder.crop,
                                                   " exceeds encoder.resize = ", c.encoder.resize));
  }
  return absl::OkStatus();
}

// bc_mlp and vinn: no U-Net, no scheduler; one observation step.
absl::StatusOr<ModelConfig> ParseBaselineTail(const json& metadata, ModelConfig c) {
  const std::string kind = PolicyKindName(c.policy.kind);
  DC_RETURN_IF_ERROR(CheckAbsent(metadata, "unet", kind));
  DC_RETURN_IF_ERROR(CheckAbsent(metadata, "scheduler", kind));
  if (c.layout.n_obs_steps != 1) {
    return absl::InvalidArgumentError(absl::StrCat("layout.n_obs_steps = ", c.layout.n_obs_steps,
                                                   ": policy.kind '", kind,
                                                   "' conditions on one observation"));
  }
  if (c.policy.kind == PolicyKind::kVinn) {
    // Raw embeddings are compared and raw chunks averaged: there is nothing to normalize.
    if (metadata.contains("normalizer") && !metadata["normalizer"].is_null()) {
      return absl::InvalidArgumentError(
          "metadata section 'normalizer' is not used by policy.kind 'vinn' (it stores raw "
          "embeddings and raw action chunks)");
    }
    if (c.layout.embedding_dim < 1) {
      return absl::InvalidArgumentError(
          "layout.embedding_dim = 0: policy.kind 'vinn' searches embeddings");
    }
    if (c.layout.actions != LayoutConfig::Actions::kAbsolute) {
      return absl::InvalidArgumentError(
          "layout.actions other than 'absolute': policy.kind 'vinn' returns its stored chunks "
          "as they are");
    }
  } else {
    DC_RETURN_IF_ERROR(ParseNormalizer(metadata, &c.normalizer));
  }
  DC_RETURN_IF_ERROR(CheckLayoutAndEncoder(c));
  return c;
}

}  // namespace

const char* PolicyKindName(PolicyKind kind) {
  switch (kind) {
    case PolicyKind::kBcMlp:
      return "bc_mlp";
    case PolicyKind::kVinn:
      return "vinn";
    case PolicyKind::kDiffusion:
      break;
  }
  return "diffusion";
}

namespace {

// layout.actions, as the file spells each.
constexpr std::pair<LayoutConfig::Actions, const char*> kActionNames[] = {
    {LayoutConfig::Actions::kAbsolute, "absolute"},
    {LayoutConfig::Actions::kRelative, "relative"},
    {LayoutConfig::Actions::kIncrements, "increments"},
    {LayoutConfig::Actions::kDct, "dct"},
    {LayoutConfig::Actions::kDctRelative, "dct_relative"},
};

}  // namespace

const char* LayoutConfig::Name(Actions a) {
  for (const auto& [actions, name] : kActionNames) {
    if (actions == a) return name;
  }
  return "?";
}

absl::StatusOr<ModelConfig> ParseModelConfig(const json& metadata) {
  ModelConfig c;
  FieldReader top(metadata, "");
  DC_RETURN_IF_ERROR(top.String("task", &c.task));
  DC_RETURN_IF_ERROR(top.String("name", &c.name));
  DC_RETURN_IF_ERROR(top.String("version", &c.version));
  if (c.name.empty()) c.name = c.task;

  DC_ASSIGN_OR_RETURN(const json* layout, Section(metadata, "layout", true));
  FieldReader l(*layout, "layout.");
  DC_RETURN_IF_ERROR(l.Int("joint_dim", &c.layout.joint_dim, 1, 1024));
  DC_RETURN_IF_ERROR(l.Int("embedding_dim", &c.layout.embedding_dim, 0));
  DC_RETURN_IF_ERROR(l.Int("horizon", &c.layout.horizon, 1, 4096));
  DC_RETURN_IF_ERROR(l.Int("action_dim", &c.layout.action_dim, 1, 1024));
  DC_RETURN_IF_ERROR(l.Int("execute_steps", &c.layout.execute_steps, 1));
  DC_RETURN_IF_ERROR(l.Int("image_size", &c.layout.image_size, 1));
  DC_RETURN_IF_ERROR(l.Int("n_obs_steps", &c.layout.n_obs_steps, 1, 64));
  std::string actions = "absolute";
  DC_RETURN_IF_ERROR(l.String("actions", &actions));
  std::vector<const char*> action_names;
  for (const auto& [a, name] : kActionNames) {
    action_names.push_back(name);
    if (actions == name) c.layout.actions = a;
  }
  DC_RETURN_IF_ERROR(l.OneOf("actions", actions, action_names));
  if (LayoutConfig::RelativeToJoints(c.layout.actions) &&
      c.layout.action_dim > c.layout.joint_dim) {
    return absl::InvalidArgumentError(absl::StrCat("layout.actions = '", actions,
                                                   "' adds the observed joints to the actions, "
                                                   "but action_dim ",
                                                   c.layout.action_dim, " > joint_dim ",
                                                   c.layout.joint_dim));
  }

  DC_ASSIGN_OR_RETURN(const json* encoder, Section(metadata, "encoder", true));
  FieldReader e(*encoder, "encoder.");
  DC_RETURN_IF_ERROR(e.String("arch", &c.encoder.arch));
  DC_RETURN_IF_ERROR(e.OneOf("arch", c.encoder.arch, {"resnet18", "resnet34", "resnet50", "none"}));
  DC_RETURN_IF_ERROR(e.String("head", &c.encoder.head));
  DC_RETURN_IF_ERROR(e.OneOf("head", c.encoder.head, {"none", "deltas_mlp", "spatial_softmax"}));
  // Optional: files written before narrow ResNets have torchvision's 64.
  DC_RETURN_IF_ERROR(e.Int("width", &c.encoder.width, 1, kMaxEncoderWidth));
  DC_RETURN_IF_ERROR(e.Int("output_dim", &c.encoder.output_dim, 0));
  DC_RETURN_IF_ERROR(e.Int("resize", &c.encoder.resize, 1));
  DC_RETURN_IF_ERROR(e.Int("crop", &c.encoder.crop, 1));
  DC_RETURN_IF_ERROR(e.Floats3("mean", c.encoder.mean));
  DC_RETURN_IF_ERROR(e.Floats3("std", c.encoder.std, /*positive=*/true));

  DC_RETURN_IF_ERROR(ParsePolicy(metadata, &c.policy));
  if (c.policy.kind != PolicyKind::kDiffusion) {
    return ParseBaselineTail(metadata, std::move(c));
  }

  DC_ASSIGN_OR_RETURN(const json* unet, Section(metadata, "unet", true));
  FieldReader u(*unet, "unet.");
  DC_RETURN_IF_ERROR(u.Int("input_dim", &c.unet.input_dim, 1, 1024));
  DC_RETURN_IF_ERROR(u.Int("global_cond_dim", &c.unet.global_cond_dim, 0, 1 << 24));
  DC_RETURN_IF_ERROR(u.Int("diffusion_step_embed_dim", &c.unet.diffusion_step_embed_dim, 4));
  DC_RETURN_IF_ERROR(u.IntList("down_dims", &c.unet.down_dims));
  DC_RETURN_IF_ERROR(u.Int("kernel_size", &c.unet.kernel_size, 1, 63));
  DC_RETURN_IF_ERROR(u.Int("n_groups", &c.unet.n_groups, 1));
  DC_RETURN_IF_ERROR(u.Bool("cond_predict_scale", &c.unet.cond_predict_scale));

  DC_RETURN_IF_ERROR(ParseNormalizer(metadata, &c.normalizer));

  DC_ASSIGN_OR_RETURN(const json* sched, Section(metadata, "scheduler", true));
  FieldReader s(*sched, "scheduler.");
  SchedulerConfig& sc = c.scheduler;
  DC_RETURN_IF_ERROR(s.Int("num_train_timesteps", &sc.num_train_timesteps, 1, kMaxTrainTimesteps));
  DC_RETURN_IF_ERROR(s.String("beta_schedule", &sc.beta_schedule));
  DC_RETURN_IF_ERROR(s.Double("beta_start", &sc.beta_start));
  DC_RETURN_IF_ERROR(s.Double("beta_end", &sc.beta_end));
  DC_RETURN_IF_ERROR(s.Bool("clip_sample", &sc.clip_sample));
  DC_RETURN_IF_ERROR(s.Double("clip_sample_range", &sc.clip_sample_range));
  DC_RETURN_IF_ERROR(s.String("prediction_type", &sc.prediction_type));
  DC_RETURN_IF_ERROR(s.String("variance_type", &sc.variance_type));
  DC_RETURN_IF_ERROR(s.String("timestep_spacing", &sc.timestep_spacing));
  DC_RETURN_IF_ERROR(s.Int("steps_offset", &sc.steps_offset, 0));
  DC_RETURN_IF_ERROR(s.Bool("set_alpha_to_one", &sc.set_alpha_to_one));
  std::string kind = "ddpm";
  DC_RETURN_IF_ERROR(s.String("default", &kind));
  DC_RETURN_IF_ERROR(s.OneOf("default", kind, {"ddpm", "ddim"}));
  sc.default_kind = kind == "ddim" ? SchedulerKind::kDdim : SchedulerKind::kDdpm;
  DC_RETURN_IF_ERROR(s.Int("num_inference_steps", &sc.num_inference_steps, 1, kMaxTrainTimesteps));
  DC_RETURN_IF_ERROR(s.Double("eta", &sc.eta));
  if (!(sc.eta >= 0 && sc.eta <= 1)) {
    return absl::InvalidArgumentError(
        absl::StrCat("metadata field 'scheduler.eta' = ", sc.eta, " is outside [0, 1]"));
  }
  if (c.unet.diffusion_step_embed_dim % 2 != 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "metadata field 'unet.diffusion_step_embed_dim' = ", c.unet.diffusion_step_embed_dim,
        " must be even (sin and cos halves)"));
  }

  // Cross-checks: the pieces must fit together before any tensor is read.
  const int per_step = c.layout.obs_dim();
  if (c.unet.global_cond_dim != c.layout.n_obs_steps * per_step) {
    return absl::InvalidArgumentError(absl::StrCat(
        "unet.global_cond_dim = ", c.unet.global_cond_dim, " but layout gives n_obs_steps (",
        c.layout.n_obs_steps, ") x (joint_dim ", c.layout.joint_dim, " + embedding_dim ",
        c.layout.embedding_dim, ") = ", c.layout.n_obs_steps * per_step));
  }
  if (c.unet.input_dim != c.layout.action_dim) {
    return absl::InvalidArgumentError(absl::StrCat(
        "unet.input_dim = ", c.unet.input_dim, " but layout.action_dim = ", c.layout.action_dim));
  }
  DC_RETURN_IF_ERROR(CheckLayoutAndEncoder(c));
  const int levels = static_cast<int>(c.unet.down_dims.size());
  const int divisor = 1 << (levels - 1);
  if (c.layout.horizon % divisor != 0) {
    return absl::InvalidArgumentError(absl::StrCat("layout.horizon = ", c.layout.horizon,
                                                   " must be divisible by ", divisor, " for ",
                                                   levels, " U-Net levels"));
  }
  for (int g : c.unet.down_dims) {
    if (g % c.unet.n_groups != 0) {
      return absl::InvalidArgumentError(absl::StrCat(
          "unet.down_dims entry ", g, " is not divisible by unet.n_groups = ", c.unet.n_groups));
    }
  }
  if (c.scheduler.num_inference_steps > c.scheduler.num_train_timesteps) {
    return absl::InvalidArgumentError(
        absl::StrCat("scheduler.num_inference_steps = ", c.scheduler.num_inference_steps,
                     " exceeds num_train_timesteps = ", c.scheduler.num_train_timesteps));
  }
  return c;
}

}  // namespace diffclone
