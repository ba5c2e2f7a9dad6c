#include "client/robot/session_log.h"

#include <cstdio>
#include <filesystem>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace diffclone::robot {

absl::StatusOr<std::unique_ptr<SessionLog>> SessionLog::Create(const std::string& dir,
                                                               bool frames) {
  std::error_code error;
  std::filesystem::create_directories(frames ? dir + "/frames" : dir, error);
  if (error) {
    return absl::PermissionDeniedError(
        absl::StrCat(dir, ": cannot create the session directory: ", error.message()));
  }
  auto log = std::unique_ptr<SessionLog>(new SessionLog());
  log->dir_ = dir;
  log->frames_ = frames;
  log->out_.open(log->path(), std::ios::out | std::ios::trunc);
  if (!log->out_) {
    return absl::PermissionDeniedError(absl::StrCat(log->path(), ": cannot open for writing"));
  }
  return log;
}

void SessionLog::Write(const std::string& type, nlohmann::json fields) {
  if (!status_.ok()) return;
  fields["type"] = type;
  out_ << fields.dump() << '\n';
  out_.flush();
  if (!out_) status_ = absl::DataLossError(absl::StrCat(path(), ": write failed"));
}

void SessionLog::SaveFrame(int64_t tick, std::string_view jpeg) {
  if (!frames_ || !status_.ok()) return;
  const std::string path = absl::StrFormat("%s/frames/%08d.jpg", dir_, tick);
  std::FILE* f = std::fopen(path.c_str(), "wb");
  if (f == nullptr || std::fwrite(jpeg.data(), 1, jpeg.size(), f) != jpeg.size()) {
    status_ = absl::DataLossError(absl::StrCat(path, ": cannot write the frame"));
  }
  if (f != nullptr) std::fclose(f);
}

}  // namespace diffclone::robot
