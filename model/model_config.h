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
  // layout.actions: what the policy's unnormalized output rows are (the Normalizer turns them
  // into joint targets).
  enum class Actions {
    kAbsolute,    // "absolute" (the default): the targets.
    kRelative,    // "relative": targets minus the latest observation's joint positions.
    kIncrements,  // "increments": row 0 the target, row r > 0 target[r] - target[r - 1].
    // "dct": the chunk's orthonormal DCT-II along its rows, per action dimension (row k the
    // k-th coefficient), each coefficient normalized by its own statistics, so an error in a
    // fast one is as small as the data's fast motion (docs/training.md).
    kDct,
    // "dct_relative": the same of the targets minus the latest observation's joint positions:
    // the offset coefficient is then the chunk's mean distance from the arm, not its place
    // in the workspace, and its error shrinks with its range (docs/training.md).
    kDctRelative
  };
  // Whether the actions are relative to the latest observation's joints (the server adds
  // them back), and whether the model's rows are DCT-II coefficients.
  static bool RelativeToJoints(Actions a) {
    return a == Actions::kRelative || a == Actions::kDctRelative;
  }
  static bool Dct(Actions a) { return a == Actions::kDct || a == Actions::kDctRelative; }
  static const char* Name(Actions a);  // As layout.actions spells it.
  Actions actions = Actions::kAbsolute;
  int obs_dim() const { return joint_dim + embedding_dim; }
};

struct EncoderConfig {
  std::string arch = "resnet50";  // resnet18 | resnet34 | resnet50 | none
  // Base width w: conv1 has w channels, the stages w, 2w, 4w, 8w planes (torchvision's: 64).
  int width = 64;
  // none (average pool) | deltas_mlp (pool, then fc) | spatial_softmax (keypoints of the last
  // feature map: output_dim = 2 * keypoints, [x_0, y_0, x_1, y_1, ...]).
  std::string head = "none";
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

// What turns an observation into a chunk (metadata "policy", docs/baselines.md).
enum class PolicyKind {
  kDiffusion,  // The ConditionalUnet1D and a scheduler: every file without a "policy" section.
  kBcMlp,      // TOTO's BC baseline: an MLP on the normalized observation.
  kVinn,       // VINN: kernel-weighted k nearest neighbours in embedding space.
};

// "diffusion" | "bc_mlp" | "vinn": the metadata's and ModelInfo's spelling.
const char* PolicyKindName(PolicyKind kind);

struct PolicyConfig {
  PolicyKind kind = PolicyKind::kDiffusion;
  // bc_mlp: the hidden layers' widths, a ReLU after each (empty: one Linear layer).
  std::vector<int> hidden_dims;
  // vinn: neighbours averaged, and training samples stored (rows of vinn.keys, vinn.values).
  int k = 5;
  int num_keys = 0;
};

struct ModelConfig {
  std::string task;
  std::string name;
  std::string version;
  LayoutConfig layout;
  EncoderConfig encoder;
  PolicyConfig policy;
  // Diffusion only: the other kinds have no "unet" or "scheduler" section (these keep their
  // defaults and are unused).
  UnetConfig unet;
  NormalizerConfig normalizer;  // Not used by vinn, which stores raw keys and chunks.
  SchedulerConfig scheduler;
};

// Reads and cross-checks the metadata; errors name the field.
absl::StatusOr<ModelConfig> ParseModelConfig(const nlohmann::json& metadata);

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_MODEL_CONFIG_H_
