// Whole-file reads with errors in the Python reference's form ("PATH: cannot read: REASON").
#ifndef DIFFCLONE_CLIENT_DATASET_READ_FILE_H_
#define DIFFCLONE_CLIENT_DATASET_READ_FILE_H_

#include <string>

#include "absl/status/statusor.h"

namespace diffclone::dataset {

// NotFound for a missing file, PermissionDenied for an unreadable one, InvalidArgument otherwise
// (a directory, an I/O error).
absl::StatusOr<std::string> ReadWholeFile(const std::string& path);

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_READ_FILE_H_
