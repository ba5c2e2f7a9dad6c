#include "client/dataset/dataset.h"

#include <filesystem>
#include <system_error>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace diffclone::dataset {

absl::StatusOr<Dataset> LoadDataset(const std::string& path) {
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
  // Most likely TOTO's pickle, which the C++ side does not read: unpickling safely takes a
  // Python unpickler restricted to NumPy's globals (model/python/train/numpy_pickle.py).
  const std::string converted = fs::path(path).replace_extension().string() + "_sim";
  return absl::InvalidArgumentError(absl::StrCat(
      path,
      ": not a dataset directory or its dataset.json. To replay a TOTO pickle, convert it "
      "first (from the source tree): /usr/bin/python3 model/python/train/toto_to_sim.py ",
      path, " --out ", converted, ", then replay ", converted));
}

}  // namespace diffclone::dataset
