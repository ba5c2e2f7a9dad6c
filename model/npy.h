// NumPy .npy files (format 1.0/2.0, little-endian float32 / int64, C order): the CLI's inputs
// and the parity tests' references.
#ifndef DIFFCLONE_MODEL_NPY_H_
#define DIFFCLONE_MODEL_NPY_H_

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "model/tensor.h"

namespace diffclone {

struct NpyArray {
  Shape shape;
  std::vector<float> f32;    // Filled for '<f4' arrays.
  std::vector<int64_t> i64;  // Filled for '<i8' arrays.
  bool is_int() const { return !i64.empty() || (f32.empty() && NumElements(shape) == 0); }
};

// Errors name the file and what is wrong (dtype, Fortran order, truncation, ...).
absl::StatusOr<NpyArray> ReadNpy(const std::string& path);
absl::Status WriteNpy(const std::string& path, const float* data, const Shape& shape);

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_NPY_H_
