// The image limits every part shares: the model's preprocessing, the server's request checks,
// the robot client's camera and codecs. One place, so a frame one part accepts is never one
// another refuses.
#ifndef DIFFCLONE_COMMON_IMAGE_LIMITS_H_
#define DIFFCLONE_COMMON_IMAGE_LIMITS_H_

#include <cstdint>

namespace diffclone {

// The largest side anything accepts, whatever a caller's limits: it bounds the arithmetic on
// sizes (and what a hostile header can make a decoder allocate) before any other check.
inline constexpr int kMaxImageSide = 1 << 15;

// The largest image accepted by default: each side at most kDefaultMaxImageSide and width *
// height at most kDefaultMaxImagePixels. DecodeImage's default, and the defaults of
// diffclone_server's --max_image_width, --max_image_height and --max_image_pixels.
inline constexpr int kDefaultMaxImageSide = 4096;
inline constexpr int64_t kDefaultMaxImagePixels =
    int64_t{kDefaultMaxImageSide} * kDefaultMaxImageSide;

}  // namespace diffclone

#endif  // DIFFCLONE_COMMON_IMAGE_LIMITS_H_
