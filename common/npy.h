// NumPy .npy files, the project's one reader and writer of them: the parity tests' references
// and diffclone_infer's inputs (model/), the simulation's recordings (sim_client/ writes them,
// client/dataset/ reads them). It reads format versions 1.0 to 3.0 of any simple number or
// unicode dtype, in C or Fortran order: what `np.load(path, allow_pickle=False)` reads but
// structured dtypes.
#ifndef DIFFCLONE_COMMON_NPY_H_
#define DIFFCLONE_COMMON_NPY_H_

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace diffclone {

// An element type as NumPy's array-interface type string spells it ('<f4', '|u1', '<U5').
struct NpyDType {
  char byte_order = '|';  // '<' little-endian, '>' big-endian, '|' not applicable.
  char kind = 'u';        // 'b' bool, 'i' signed, 'u' unsigned, 'f' float, 'U' unicode.
  int64_t itemsize = 1;   // Bytes per element (4 per character for 'U').

  // NumPy's name for it, for errors: "float32", "bool", "<U5", ">f4".
  std::string Name() const;
  bool operator==(const NpyDType&) const = default;
};

inline constexpr NpyDType kNpyFloat32{'<', 'f', 4};
inline constexpr NpyDType kNpyInt64{'<', 'i', 8};

// '<f4', 'f4', '=i8', '|b1', '<U7'. Without a byte order, multi-byte numbers are native
// (little-endian here). Other kinds (object, complex, datetime, bytes, void) are errors that
// name them.
absl::StatusOr<NpyDType> ParseNpyDType(absl::string_view text);

struct NpyArray {
  NpyDType dtype;
  std::vector<int64_t> shape;
  // The elements in C order (a Fortran-order file is reordered when read): float32 arrays in
  // f32, int64 arrays in i64, and any other dtype's raw elements in `bytes`.
  std::vector<float> f32;
  std::vector<int64_t> i64;
  std::string bytes;

  // "float32 [3, 7]", as the Python reference prints an array's dtype and shape.
  std::string Describe() const;
};

// Errors name the file and the problem: "PATH: cannot read: ...". NotFound for a missing file.
absl::StatusOr<NpyArray> ReadNpy(const std::string& path);
// The same for a file's contents; `source` names it in errors. Bytes after the array are
// ignored, as np.load ignores them.
absl::StatusOr<NpyArray> ParseNpy(absl::string_view contents, const std::string& source);

// Writes a format 1.0 file as NumPy does (the data 64-byte aligned). `descr` is the type
// string, `data` the elements' bytes, in column-major order when `fortran_order`.
absl::Status WriteNpy(const std::string& path, absl::string_view descr, absl::string_view data,
                      const std::vector<int64_t>& shape, bool fortran_order = false);
// A C-order float32 or uint8 array of `shape` from its elements.
absl::Status WriteNpy(const std::string& path, const float* data,
                      const std::vector<int64_t>& shape);
absl::Status WriteNpy(const std::string& path, const uint8_t* data,
                      const std::vector<int64_t>& shape);

}  // namespace diffclone

#endif  // DIFFCLONE_COMMON_NPY_H_
