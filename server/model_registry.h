// The models a server serves: each weights file loaded once, named by its task, with its own
// batcher. The first file given is the default model (requests with an empty `model`).
#ifndef DIFFCLONE_SERVER_MODEL_REGISTRY_H_
#define DIFFCLONE_SERVER_MODEL_REGISTRY_H_

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "model/policy.h"
#include "server/batcher.h"
#include "server/server_metrics.h"

namespace diffclone::server {

struct ServedModel {
  std::string name;  // The task in the weights file (its file name when the task is empty).
  std::string path;
  std::unique_ptr<Policy> policy;
  std::unique_ptr<ModelBatcher> batcher;
  bool is_default = false;    // The first file given.
  std::string weights_dtype;  // "f32", "bf16", "f16", or "mixed".
  uint64_t unet_parameters = 0;
  int max_batch_size = 0;  // Its batcher's.
};

class ModelRegistry {
 public:
  // Loads every file (errors name the file); two files with the same name are an error.
  static absl::StatusOr<std::unique_ptr<ModelRegistry>> Load(const std::vector<std::string>& paths,
                                                             const PolicyOptions& policy_options,
                                                             const BatcherOptions& batcher_options,
                                                             ServerMetrics* metrics);

  // `name` empty: the default model. NOT_FOUND names the loaded models.
  absl::StatusOr<const ServedModel*> Resolve(const std::string& name) const;
  const std::vector<std::unique_ptr<ServedModel>>& models() const { return models_; }

  absl::Status Warmup();  // Every model's batcher, in turn.
  void Stop();            // Every batcher: queued requests fail with UNAVAILABLE.

 private:
  std::vector<std::unique_ptr<ServedModel>> models_;
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_MODEL_REGISTRY_H_
