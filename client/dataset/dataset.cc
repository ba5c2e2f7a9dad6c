#include "client/dataset/dataset.h"

#include <filesystem>
#include <system_error>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace diffclone::dataset {

absl::StatusOr<Dataset> LoadDataset(const std::string& path, const LoadOptions& options) {
  namespace fs = std::filesystem;
  std::error_code error;
  const fs::file_status status = fs::status(path, error);
  if (status.type() == fs::file_type::not_found) {
    return absl::NotFoundError(absl::StrCat(path, ": no such file or directory"));
  }
  if (error) return absl::InvalidArgumentError(absl::StrCat(path, ": ", error.message()));
  if (fs::is_directory(status)) return LoadSimDataset(path);
  if (fs::path(path).filename() == "dataset.json") {
    const std::string parent = fs::path(path).parent_path().string();
    return LoadSimDataset(parent.empty() ? "." : parent);
  }
  return LoadTotoPickle(path, options);
}

}  // namespace diffclone::dataset
