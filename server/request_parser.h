// ActRequest (the wire) -> InferenceRequest (the batcher's), with every check a request can
// fail. Errors are INVALID_ARGUMENT (or NOT_FOUND for the model) and name the field, so a
// robot's developer can fix the client from the message alone.
#ifndef DIFFCLONE_SERVER_REQUEST_PARSER_H_
#define DIFFCLONE_SERVER_REQUEST_PARSER_H_

#include <cstdint>
#include <memory>

#include "absl/status/statusor.h"
#include "common/image_limits.h"
#include "diffclone/v1/policy.pb.h"
#include "server/inference_request.h"
#include "server/model_registry.h"

namespace diffclone::server {

// What one request (and one client) may ask of the server (docs/api.md, "Limits"). Each has
// a diffclone_server flag of the same name.
struct RequestLimits {
  int max_samples = 64;                               // num_samples per request.
  int64_t max_image_pixels = kDefaultMaxImagePixels;  // width * height of any image.
  int max_image_width = kDefaultMaxImageSide;         // Of any image, raw or encoded (header).
  int max_image_height = kDefaultMaxImageSide;
  // num_inference_steps per request, the model's default included when the request sets
  // none; 0: each model's num_train_timesteps (which bounds it anyway).
  int max_steps = 0;
  // Open Control streams per client: the authenticated client's name, or its address
  // without the port when there is no authentication. 0: no limit. Used by PolicyService.
  int max_streams_per_client = 64;
};

// Checks `request` against `model` and `limits` and copies what the batcher needs. Unset
// seeds are drawn here (reported back in every response). The caller sets arrival, deadline
// and sink.
absl::StatusOr<std::shared_ptr<InferenceRequest>> ParseActRequest(
    const diffclone::v1::ActRequest& request, const ServedModel& model,
    const RequestLimits& limits);

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_REQUEST_PARSER_H_
