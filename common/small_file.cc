#include "common/small_file.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <system_error>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace diffclone {

absl::Status SmallFileError(absl::string_view what, const std::string& path,
                            absl::string_view why) {
  return absl::InvalidArgumentError(absl::StrCat(what, " '", path, "': ", why));
}

absl::StatusOr<std::string> ReadSmallFile(absl::string_view what, const std::string& path,
                                          absl::string_view kind, size_t max_bytes) {
  auto error = [&](absl::string_view why) { return SmallFileError(what, path, why); };
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) {
    const int e = errno;
    if (e == ENOENT) return error("no such file");
    if (e == EACCES) return error("permission denied (cannot read it)");
    return error(absl::StrCat("cannot open: ", std::generic_category().message(e)));
  }
  std::string text;
  absl::Status status;
  struct stat info;
  if (::fstat(fd, &info) != 0) {
    status = error(std::generic_category().message(errno));
  } else if (S_ISDIR(info.st_mode)) {
    status = error(absl::StrCat("is a directory, not a ", kind));
  } else if (info.st_size > 0 && size_t(info.st_size) > max_bytes) {
    status = error(absl::StrCat("is ", info.st_size, " bytes: not a ", kind));
  } else {
    char buffer[1 << 14];
    while (true) {
      const ssize_t n = ::read(fd, buffer, sizeof(buffer));
      if (n < 0 && errno == EINTR) continue;
      if (n < 0) {
        status = error(absl::StrCat("cannot read: ", std::generic_category().message(errno)));
        break;
      }
      if (n == 0) break;
      text.append(buffer, size_t(n));
      if (text.size() > max_bytes) {
        status = error(absl::StrCat("too large for a ", kind));
        break;
      }
    }
  }
  ::close(fd);
  if (!status.ok()) return status;
  return text;
}

}  // namespace diffclone
