// What one request, and one client, may ask of the server (docs/api.md, "Limits").
#ifndef DIFFCLONE_SERVER_REQUEST_LIMITS_H_
#define DIFFCLONE_SERVER_REQUEST_LIMITS_H_

#include <cstdint>

#include "common/image_limits.h"

namespace diffclone::server {

// ActRequest.priority's highest level (0 is the lowest and the default).
inline constexpr uint32_t kMaxPriority = 9;

// Each has a diffclone_server flag of the same name.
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

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_REQUEST_LIMITS_H_
