// What a camera spec string names, resolved against the file system before any OpenCV backend
// is asked: a missing /dev/videoN or path is reported at once and by name, instead of by a
// backend's warning on stderr (or, for some, a wait).
#ifndef DIFFCLONE_CLIENT_CAMERA_CAMERA_SPEC_H_
#define DIFFCLONE_CLIENT_CAMERA_CAMERA_SPEC_H_

#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"

namespace diffclone::camera {

struct CameraSpec {
  enum class Kind { kDevice, kStream, kVideoFile, kImageFolder };
  Kind kind = Kind::kDevice;
  int device_index = -1;              // kDevice: N of /dev/videoN.
  std::string location{};             // /dev/videoN, the URL, or the file or folder path.
  std::string display{};              // location for messages, a URL's password removed.
  std::vector<std::string> images{};  // kImageFolder: its image files' paths, in name order.
};

// Parses `spec`:
//   "N" or "/dev/videoN"     V4L2 device N (all digits is always a device, never a file);
//   contains "://"           a stream URL (rtsp://, http://, ...);
//   a directory              its .jpg/.jpeg/.png/.bmp files (case-insensitive), by name;
//   any other existing file  a video file.
// INVALID_ARGUMENT for an empty spec or a directory without images, NOT_FOUND for a missing
// device or path; every message names the spec.
absl::StatusOr<CameraSpec> ResolveCameraSpec(std::string_view spec);

// `url` with the user information's password replaced by "***" ("rtsp://admin:***@cam/1"),
// for logs and errors; anything without "://" is returned unchanged.
std::string RedactUrl(std::string_view url);

}  // namespace diffclone::camera

#endif  // DIFFCLONE_CLIENT_CAMERA_CAMERA_SPEC_H_
