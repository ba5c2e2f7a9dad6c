// Reading the small files an operator hands the server and its clients (certificates, keys,
// token files) whole, with the errors a person can act on. Shared by server/ and client/, so
// both sides refuse the same wrong files with the same words; it depends on absl only.
#ifndef DIFFCLONE_COMMON_SMALL_FILE_H_
#define DIFFCLONE_COMMON_SMALL_FILE_H_

#include <cstddef>
#include <string>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace diffclone {

// The whole of `path`, at most `max_bytes` of it. `what` names the option and its flag
// (e.g. "cert_file (--tls_cert)"), `kind` what the file should be ("PEM file"). Errors are
// INVALID_ARGUMENT "WHAT 'PATH': WHY": no such file, permission denied, a directory, over
// `max_bytes` (checked before reading, and again while reading for files whose size stat
// does not know, such as pipes or /dev/zero), or a read error.
absl::StatusOr<std::string> ReadSmallFile(absl::string_view what, const std::string& path,
                                          absl::string_view kind, size_t max_bytes);

// The error ReadSmallFile returns, for a caller's own checks of the contents.
absl::Status SmallFileError(absl::string_view what, const std::string& path, absl::string_view why);

}  // namespace diffclone

#endif  // DIFFCLONE_COMMON_SMALL_FILE_H_
