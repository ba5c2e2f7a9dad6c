// The configuration a weights file carries (docs/weights-format.md, "Metadata"), as C++ structs.
#ifndef DIFFCLONE_MODEL_MODEL_CONFIG_H_
#define DIFFCLONE_MODEL_MODEL_CONFIG_H_

#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "absl/status/statusor.h"

namespace diffclone {

struct LayoutConfig {
  int joint_dim = 7;
  int embedding_dim = 2048;
  int horizon = 16;
  int action_dim = 7;
  int execute_steps = 8;
  int image_size = 224;
  int n_obs_steps = 1;
  int obs_dim() const { return joint_dim + embedding_dim; }
};

struct EncoderConfig {
  std::string arch = "resnet50";  // resnet18 | resnet34 | resnet50 | none
  std::string head = "none";      // none | deltas_mlp
  int output_dim = 2048;
  int resize = 256;  // Short side after Resize.
  int crop = 224;    // CenterCrop size.
  float mean[3] = {0.485f, 0.456f, 0.406f};
  float std[3] = {0.229f, 0.224f, 0.225f};
};

struct UnetConfig {
  int input_dim = 7;
  int global_cond_dim = 2055;
  int diffusion_step_embed_dim = 256;
  std::vector<int> down_dims = {256, 512, 1024};
  int kernel_size = 5;
  int n_groups = 8;
  bool cond_predict_scale = true;  // FiLM scale and bias; false: bias only.
};

enum class SchedulerKind { kDdpm, kDdim };

struct SchedulerConfig {
  int num_train_timesteps = 100;
  std::string beta_schedule = "squaredcos_cap_v2";  // linear | scaled_linear | squaredcos_cap_v2
  double beta_start = 0.0001;
  double beta_end = 0.02;
  bool clip_sample = true;
  double clip_sample_range = 1.0;
  std::string prediction_type = "epsilon";    // epsilon | sample
  std::string variance_type = "fixed_small";  // the only one DiffClone uses
  std::string timestep_spacing = "leading";   // leading | trailing | linspace
  int steps_offset = 0;
  bool set_alpha_to_one = true;  // DDIM's final alpha-bar.
  // Defaults for requests that do not choose.
  SchedulerKind default_kind = SchedulerKind::kDdpm;
  int num_inference_steps = 50;
  double eta = 0.0;
};

struct NormalizerConfig {
  std::string type = "mean_std";  // mean_std | min_max
};

struct ModelConfig {
  std::string task;
  std::string name;
  std::string version;
  LayoutConfig layout;
  EncoderConfig encoder;
  UnetConfig unet;
  NormalizerConfig normalizer;
  SchedulerConfig scheduler;
};

// Reads and cross-checks the metadata; errors name the field.
absl::StatusOr<ModelConfig> ParseModelConfig(const nlohmann::json& metadata);

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_MODEL_CONFIG_H_
