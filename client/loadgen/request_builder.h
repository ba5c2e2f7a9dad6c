// The ActRequest a load run sends on every call, built from the command line's choices and
// the model's shape (GetModelInfo), so a run needs no data files: joint positions default to
// zeros and, without an image, the observation is a zero image embedding.
//
// Error messages name the diffclone_loadgen flag at fault.
#ifndef DIFFCLONE_CLIENT_LOADGEN_REQUEST_BUILDER_H_
#define DIFFCLONE_CLIENT_LOADGEN_REQUEST_BUILDER_H_

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "diffclone/v1/policy.pb.h"

namespace diffclone::loadgen {

struct RequestSpec {
  std::string model;  // Empty: the server's default model.
  // Encoded JPEG or PNG bytes. Empty: send a zero embedding instead.
  std::string image;
  // True when the user asked for the zero embedding explicitly (then `image` must be empty).
  bool embedding_zeros = false;
  std::optional<std::vector<float>> joints;  // Unset: joint_dim zeros.
  uint32_t num_inference_steps = 0;          // 0: the model's default.
  v1::Scheduler scheduler = v1::SCHEDULER_UNSPECIFIED;
  uint32_t num_samples = 0;      // 0: one.
  std::optional<uint64_t> seed;  // Unset: the server draws one.
  // Deadlines and priorities (ActRequest fields 12-15; 0 leaves each to the server).
  uint32_t min_inference_steps = 0;  // --min_steps: at most the request's steps.
  uint32_t latency_budget_ms = 0;    // --latency_budget_ms
  uint32_t priority = 0;             // --priority: 0..kMaxPriority.
  uint32_t queue_timeout_ms = 0;     // --queue_timeout_ms
};

// The highest ActRequest.priority.
inline constexpr uint32_t kMaxPriority = 9;

absl::StatusOr<v1::ActRequest> BuildActRequest(const RequestSpec& spec, const v1::ModelInfo& model);

// "0.1,-0.2,0.3": finite floats separated by commas (spaces allowed).
absl::StatusOr<std::vector<float>> ParseJoints(absl::string_view text);

// "" (the model's default), "ddpm" or "ddim", case-insensitive.
absl::StatusOr<v1::Scheduler> ParseScheduler(absl::string_view text);

// Whether the bytes start like a JPEG (FF D8 FF) or PNG (89 'PNG' CR LF 1A LF) file.
bool IsJpegOrPng(absl::string_view bytes);

}  // namespace diffclone::loadgen

#endif  // DIFFCLONE_CLIENT_LOADGEN_REQUEST_BUILDER_H_
