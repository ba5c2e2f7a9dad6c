#include "common/file.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <limits>
#include <system_error>

#include "absl/strings/str_cat.h"

namespace diffclone {
namespace {

using Stage = ReadFileFailure::Stage;

// "PATH: cannot VERB: REASON", with the code a caller can act on.
absl::Status FileError(const std::string& path, absl::string_view verb, int error) {
  const std::string message =
      absl::StrCat(path, ": cannot ", verb, ": ", std::generic_category().message(error));
  switch (error) {
    case ENOENT:
    case ENOTDIR:
      return absl::NotFoundError(message);
    case EACCES:
    case EPERM:
    case EROFS:
      return absl::PermissionDeniedError(message);
    case ENOSPC:
    case EDQUOT:
      return absl::ResourceExhaustedError(message);
    default:
      return absl::InvalidArgumentError(message);
  }
}

// Closes the descriptor on every return path.
class Fd {
 public:
  explicit Fd(int fd) : fd_(fd) {}
  ~Fd() {
    if (fd_ >= 0) ::close(fd_);
  }
  Fd(const Fd&) = delete;
  Fd& operator=(const Fd&) = delete;
  int get() const { return fd_; }
  // close(2) reports write errors a full disk may hold back until then.
  int Close() {
    const int rc = ::close(fd_);
    fd_ = -1;
    return rc;
  }

 private:
  int fd_;
};

}  // namespace

std::optional<ReadFileFailure> ReadFileUpTo(const std::string& path, size_t max_bytes,
                                            std::string* out) {
  out->clear();
  Fd fd(::open(path.c_str(), O_RDONLY | O_CLOEXEC));
  if (fd.get() < 0) return ReadFileFailure{Stage::kOpen, errno};
  struct stat info;
  if (::fstat(fd.get(), &info) != 0) return ReadFileFailure{Stage::kStat, errno};
  if (S_ISDIR(info.st_mode)) return ReadFileFailure{Stage::kDirectory, EISDIR};
  if (info.st_size > 0 && static_cast<uint64_t>(info.st_size) > max_bytes) {
    return ReadFileFailure{Stage::kTooLarge, 0, info.st_size};
  }
  if (S_ISREG(info.st_mode)) out->reserve(static_cast<size_t>(info.st_size));
  char buffer[1 << 16];
  while (true) {
    const ssize_t n = ::read(fd.get(), buffer, sizeof(buffer));
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) return ReadFileFailure{Stage::kRead, errno};
    if (n == 0) return std::nullopt;
    out->append(buffer, static_cast<size_t>(n));
    if (out->size() > max_bytes) return ReadFileFailure{Stage::kTooLarge};
  }
}

absl::StatusOr<std::string> ReadWholeFile(const std::string& path) {
  std::string contents;
  const std::optional<ReadFileFailure> failure =
      ReadFileUpTo(path, std::numeric_limits<size_t>::max(), &contents);
  if (!failure.has_value()) return contents;
  return FileError(path, "read", failure->error);
}

absl::Status WriteWholeFile(const std::string& path, absl::string_view contents) {
  auto error = [&](int e) { return FileError(path, "write", e); };
  Fd fd(::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644));
  if (fd.get() < 0) return error(errno);
  while (!contents.empty()) {
    const ssize_t n = ::write(fd.get(), contents.data(), contents.size());
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) return error(errno);
    contents.remove_prefix(static_cast<size_t>(n));
  }
  if (fd.Close() != 0) return error(errno);
  return absl::OkStatus();
}

}  // namespace diffclone
