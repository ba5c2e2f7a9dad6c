#include "client/camera/camera_spec.h"

#include <algorithm>
#include <filesystem>
#include <string>
#include <system_error>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"

namespace diffclone::camera {

namespace fs = std::filesystem;

namespace {

bool AllDigits(std::string_view s) {
  return !s.empty() && std::all_of(s.begin(), s.end(), absl::ascii_isdigit);
}

bool IsImageFile(const fs::path& path) {
  const std::string ext = absl::AsciiStrToLower(path.extension().string());
  return ext == ".jpg" || ext == ".jpeg" || ext == ".png" || ext == ".bmp";
}

absl::StatusOr<CameraSpec> Device(const std::string& spec, std::string_view digits) {
  CameraSpec out;
  out.kind = CameraSpec::Kind::kDevice;
  if (digits.size() > 6 ||
      !absl::SimpleAtoi(absl::string_view(digits.data(), digits.size()), &out.device_index)) {
    return absl::InvalidArgumentError(absl::StrCat("camera '", spec, "': bad device number"));
  }
  out.location = absl::StrCat("/dev/video", out.device_index);
  out.display = out.location;
  std::error_code ec;
  if (!fs::exists(out.location, ec)) {
    return absl::NotFoundError(absl::StrCat("camera '", spec, "': no such device ", out.location));
  }
  return out;
}

absl::StatusOr<CameraSpec> Folder(const std::string& spec, const fs::path& dir) {
  CameraSpec out;
  out.kind = CameraSpec::Kind::kImageFolder;
  out.location = out.display = dir.string();
  std::error_code ec;
  std::vector<fs::path> images;
  for (fs::directory_iterator it(dir, ec), end; !ec && it != end; it.increment(ec)) {
    std::error_code type_ec;  // A dangling link is neither; skip it.
    if (it->is_regular_file(type_ec) && IsImageFile(it->path())) images.push_back(it->path());
  }
  if (ec) {
    return absl::UnavailableError(
        absl::StrCat("camera '", spec, "': cannot list the directory: ", ec.message()));
  }
  if (images.empty()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "camera '", spec, "': not a directory of images (no .jpg, .jpeg, .png or .bmp files)"));
  }
  // Name order: recorded frames are numbered with leading zeros (NNNNNN.jpg).
  std::sort(images.begin(), images.end(),
            [](const fs::path& a, const fs::path& b) { return a.filename() < b.filename(); });
  for (const fs::path& p : images) out.images.push_back(p.string());
  return out;
}

}  // namespace

std::string RedactUrl(std::string_view url) {
  const size_t scheme_end = url.find("://");
  if (scheme_end == std::string_view::npos) return std::string(url);
  const size_t start = scheme_end + 3;
  const size_t authority_end = std::min(url.find_first_of("/?#", start), url.size());
  const std::string_view authority = url.substr(start, authority_end - start);
  const size_t at = authority.rfind('@');
  if (at == std::string_view::npos) return std::string(url);
  const size_t colon = authority.substr(0, at).find(':');
  if (colon == std::string_view::npos) return std::string(url);
  return std::string(url.substr(0, start + colon + 1)) + "***" +
         std::string(url.substr(start + at));
}

absl::StatusOr<CameraSpec> ResolveCameraSpec(std::string_view spec_view) {
  if (spec_view.empty()) return absl::InvalidArgumentError("empty camera spec");
  const std::string spec(spec_view);  // Debian's abseil has its own string_view.
  if (AllDigits(spec)) return Device(spec, spec);
  if (constexpr std::string_view kDev = "/dev/video";
      spec.starts_with(kDev) && AllDigits(spec.substr(kDev.size()))) {
    return Device(spec, std::string_view(spec).substr(kDev.size()));
  }
  if (absl::StrContains(spec, "://")) {
    CameraSpec out;
    out.kind = CameraSpec::Kind::kStream;
    out.location = spec;
    out.display = RedactUrl(spec);
    return out;
  }
  const fs::path path{spec};
  std::error_code ec;
  const fs::file_status status = fs::status(path, ec);
  if (ec && ec != std::errc::no_such_file_or_directory && ec != std::errc::not_a_directory) {
    return absl::UnavailableError(absl::StrCat("camera '", spec, "': ", ec.message()));
  }
  if (!fs::exists(status)) {
    return absl::NotFoundError(absl::StrCat("camera '", spec, "': no such file or directory"));
  }
  if (fs::is_directory(status)) return Folder(spec, path);
  CameraSpec out;
  out.kind = CameraSpec::Kind::kVideoFile;
  out.location = out.display = path.string();
  return out;
}

}  // namespace diffclone::camera
