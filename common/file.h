// Whole-file reads and writes for every part of the project (model inputs, datasets, images,
// test fixtures), with errors that name the file and say why in the system's words. The one
// read loop also serves ReadSmallFile (common/small_file.h), which words its errors for flags.
#ifndef DIFFCLONE_COMMON_FILE_H_
#define DIFFCLONE_COMMON_FILE_H_

#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace diffclone {

// The whole of `path`. Errors are "PATH: cannot read: REASON": NotFound for a missing file,
// PermissionDenied for an unreadable one, InvalidArgument otherwise (a directory, an I/O error).
absl::StatusOr<std::string> ReadWholeFile(const std::string& path);

// Creates or truncates `path` and writes `contents`. Errors are "PATH: cannot write: REASON":
// NotFound for a missing folder, PermissionDenied, ResourceExhausted for a full disk.
absl::Status WriteWholeFile(const std::string& path, absl::string_view contents);

// Why ReadFileUpTo failed, for readers that word their own errors.
struct ReadFileFailure {
  enum class Stage { kOpen, kStat, kDirectory, kTooLarge, kRead };
  Stage stage;
  int error = 0;  // errno for kOpen, kStat and kRead.
  int64_t size =
      -1;  // kTooLarge: the size fstat gave, or -1 if the limit was passed while reading.
};

// Reads `path` whole into *out, at most `max_bytes` of it: checked against fstat's size before
// reading and again while reading, for files whose size stat does not know (pipes, /dev/zero).
// A directory fails before any read. nullopt on success.
std::optional<ReadFileFailure> ReadFileUpTo(const std::string& path, size_t max_bytes,
                                            std::string* out);

}  // namespace diffclone

#endif  // DIFFCLONE_COMMON_FILE_H_
