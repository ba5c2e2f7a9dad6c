#include "common/small_file.h"

#include <cerrno>
#include <optional>
#include <system_error>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "common/file.h"

namespace diffclone {

absl::Status SmallFileError(absl::string_view what, const std::string& path,
                            absl::string_view why) {
  return absl::InvalidArgumentError(absl::StrCat(what, " '", path, "': ", why));
}

absl::StatusOr<std::string> ReadSmallFile(absl::string_view what, const std::string& path,
                                          absl::string_view kind, size_t max_bytes) {
  std::string text;
  const std::optional<ReadFileFailure> failure = ReadFileUpTo(path, max_bytes, &text);
  if (!failure.has_value()) return text;
  const std::string reason = std::generic_category().message(failure->error);
  using Stage = ReadFileFailure::Stage;
  switch (failure->stage) {
    case Stage::kOpen:
      if (failure->error == ENOENT) return SmallFileError(what, path, "no such file");
      if (failure->error == EACCES) {
        return SmallFileError(what, path, "permission denied (cannot read it)");
      }
      return SmallFileError(what, path, absl::StrCat("cannot open: ", reason));
    case Stage::kStat:
      return SmallFileError(what, path, reason);
    case Stage::kDirectory:
      return SmallFileError(what, path, absl::StrCat("is a directory, not a ", kind));
    case Stage::kTooLarge:
      if (failure->size >= 0) {
        return SmallFileError(what, path,
                              absl::StrCat("is ", failure->size, " bytes: not a ", kind));
      }
      return SmallFileError(what, path, absl::StrCat("too large for a ", kind));
    case Stage::kRead:
      break;
  }
  return SmallFileError(what, path, absl::StrCat("cannot read: ", reason));
}

}  // namespace diffclone
