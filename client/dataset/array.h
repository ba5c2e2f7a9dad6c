// NumPy element types and raw n-d array bytes, shared by the .npy reader and the pickle reader,
// and their conversion to what a Trajectory holds (float values, UTF-8 strings).
#ifndef DIFFCLONE_CLIENT_DATASET_ARRAY_H_
#define DIFFCLONE_CLIENT_DATASET_ARRAY_H_

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace diffclone::dataset {

// An element type as NumPy's array-interface type string spells it ('<f4', '|b1', '<U5').
struct DType {
  char byte_order = '|';  // '<' little-endian, '>' big-endian, '|' not applicable.
  char kind = 'u';        // 'b' bool, 'i' signed, 'u' unsigned, 'f' float, 'U' unicode, 'O' object.
  int64_t itemsize = 1;   // Bytes per element (4 per character for 'U').

  bool is_number() const { return kind == 'b' || kind == 'i' || kind == 'u' || kind == 'f'; }
  // NumPy's name for it, for errors: "float32", "bool", "<U5", ">f4", "object".
  std::string Name() const;
  bool operator==(const DType&) const = default;
};

// '<f4', 'f4', '=i8', '|b1', '<U7', '|O', 'O8'. Without a byte order, multi-byte numbers are
// native (little-endian here). Kinds outside DType's list are errors that name them.
absl::StatusOr<DType> ParseTypeString(absl::string_view text);

// The element count of a shape, or nullopt if a dimension is negative or the product overflows.
std::optional<int64_t> CountElements(const std::vector<int64_t>& shape);
// "[3, 7]", as the Python reference prints shapes.
std::string ShapeString(const std::vector<int64_t>& shape);

// An array's bytes, not owned: CountElements(shape) * dtype.itemsize of them, in C order or, with
// fortran_order, column-major.
struct ArrayBytes {
  DType dtype;
  std::vector<int64_t> shape;
  bool fortran_order = false;
  absl::string_view data;
};

// The values in C order as float32, as `np.asarray(a, np.float32)` rounds them. Numbers only;
// big-endian data is an error.
absl::StatusOr<std::vector<float>> ToFloats(const ArrayBytes& array);
// A 'U' array's strings in C order, as UTF-8 without NumPy's trailing NUL padding.
absl::StatusOr<std::vector<std::string>> ToStrings(const ArrayBytes& array);

// Reorders column-major values into row-major order for `shape` (values.size() elements).
template <typename T>
std::vector<T> FortranToC(const std::vector<T>& values, const std::vector<int64_t>& shape) {
  std::vector<T> out(values.size());
  // Walk the row-major index with an odometer (last dimension fastest), tracking the
  // column-major offset of the same element.
  const size_t rank = shape.size();
  std::vector<int64_t> index(rank, 0), stride(rank);
  int64_t step = 1;
  for (size_t d = 0; d < rank; ++d) {
    stride[d] = step;
    step *= shape[d];
  }
  int64_t from = 0;
  for (size_t to = 0; to < out.size(); ++to) {
    out[to] = values[from];
    for (size_t d = rank; d-- > 0;) {
      if (++index[d] < shape[d]) {
        from += stride[d];
        break;
      }
      from -= (shape[d] - 1) * stride[d];
      index[d] = 0;
    }
  }
  return out;
}

// One Unicode code point as UTF-8; false for surrogates and values above U+10FFFF.
bool AppendUtf8(uint32_t code_point, std::string* out);

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_ARRAY_H_
