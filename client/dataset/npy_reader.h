// A small NumPy .npy reader (format versions 1.0 to 3.0) for the simulation's recordings: any
// of DType's element types, C or Fortran order, what `np.load(path, allow_pickle=False)` reads.
#ifndef DIFFCLONE_CLIENT_DATASET_NPY_READER_H_
#define DIFFCLONE_CLIENT_DATASET_NPY_READER_H_

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "client/dataset/array.h"

namespace diffclone::dataset {

struct NpyArray {
  DType dtype;
  std::vector<int64_t> shape;
  bool fortran_order = false;
  std::string data;  // CountElements(shape) * dtype.itemsize bytes.

  ArrayBytes bytes() const { return {dtype, shape, fortran_order, data}; }
};

// Errors name the file and the problem: "PATH: cannot read: ...".
absl::StatusOr<NpyArray> ReadNpyFile(const std::string& path);
// The same for a file's contents; `source` names it in errors.
absl::StatusOr<NpyArray> ParseNpy(absl::string_view contents, const std::string& source);

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_NPY_READER_H_
