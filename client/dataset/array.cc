#include "client/dataset/array.h"

#include <bit>
#include <cmath>
#include <cstring>
#include <limits>

#include "absl/status/status.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"

namespace diffclone::dataset {
namespace {

// The readers copy little-endian bytes straight into native values.
static_assert(std::endian::native == std::endian::little, "the dataset readers assume x86/ARM");

template <typename T>
T Load(const char* p) {
  T value;
  std::memcpy(&value, p, sizeof(T));
  return value;
}

float HalfToFloat(uint16_t half) {
  const int exponent = (half >> 10) & 0x1f;
  const int mantissa = half & 0x3ff;
  float magnitude;
  if (exponent == 0) {
    magnitude = std::ldexp(static_cast<float>(mantissa), -24);  // Zero and subnormals.
  } else if (exponent == 31) {
    magnitude = mantissa != 0 ? std::numeric_limits<float>::quiet_NaN()
                              : std::numeric_limits<float>::infinity();
  } else {
    magnitude = std::ldexp(static_cast<float>(mantissa | 0x400), exponent - 25);
  }
  return (half & 0x8000) != 0 ? -magnitude : magnitude;
}

// Element i of a number array as float32, or nullopt for a kind/size pair that is not a number.
std::optional<float> NumberAt(const DType& dtype, const char* p) {
  switch (dtype.kind) {
    case 'b':
      if (dtype.itemsize == 1) return *p != 0 ? 1.0f : 0.0f;
      break;
    case 'i':
      if (dtype.itemsize == 1) return static_cast<float>(Load<int8_t>(p));
      if (dtype.itemsize == 2) return static_cast<float>(Load<int16_t>(p));
      if (dtype.itemsize == 4) return static_cast<float>(Load<int32_t>(p));
      if (dtype.itemsize == 8) return static_cast<float>(Load<int64_t>(p));
      break;
    case 'u':
      if (dtype.itemsize == 1) return static_cast<float>(Load<uint8_t>(p));
      if (dtype.itemsize == 2) return static_cast<float>(Load<uint16_t>(p));
      if (dtype.itemsize == 4) return static_cast<float>(Load<uint32_t>(p));
      if (dtype.itemsize == 8) return static_cast<float>(Load<uint64_t>(p));
      break;
    case 'f':
      if (dtype.itemsize == 2) return HalfToFloat(Load<uint16_t>(p));
      if (dtype.itemsize == 4) return Load<float>(p);
      if (dtype.itemsize == 8) return static_cast<float>(Load<double>(p));
      break;
  }
  return std::nullopt;
}

absl::Status CheckBytes(const ArrayBytes& array, int64_t* count) {
  std::optional<int64_t> n = CountElements(array.shape);
  if (!n.has_value() || array.dtype.itemsize < 0 ||
      (array.dtype.itemsize > 0 &&
       *n > std::numeric_limits<int64_t>::max() / array.dtype.itemsize) ||
      static_cast<uint64_t>(*n * array.dtype.itemsize) != array.data.size()) {
    return absl::InvalidArgumentError(absl::StrCat("a ", array.dtype.Name(), " array of shape ",
                                                   ShapeString(array.shape), " cannot have ",
                                                   array.data.size(), " data bytes"));
  }
  *count = *n;
  return absl::OkStatus();
}

}  // namespace

std::string DType::Name() const {
  if (kind == 'O') return "object";
  if (kind == 'U') return absl::StrCat(byte_order == '>' ? ">U" : "<U", itemsize / 4);
  if (byte_order == '>' && itemsize > 1) return absl::StrCat(">", std::string(1, kind), itemsize);
  switch (kind) {
    case 'b':
      return itemsize == 1 ? "bool" : absl::StrCat("b", itemsize);
    case 'i':
      return absl::StrCat("int", 8 * itemsize);
    case 'u':
      return absl::StrCat("uint", 8 * itemsize);
    case 'f':
      return absl::StrCat("float", 8 * itemsize);
  }
  return absl::StrCat(std::string(1, kind), itemsize);
}

absl::StatusOr<DType> ParseTypeString(absl::string_view text) {
  const std::string quoted = absl::StrCat("'", text, "'");
  DType dtype;
  char order = '=';
  if (!text.empty() && (text[0] == '<' || text[0] == '>' || text[0] == '|' || text[0] == '=')) {
    order = text[0];
    text.remove_prefix(1);
  }
  if (text.empty()) return absl::InvalidArgumentError(absl::StrCat("dtype ", quoted));
  dtype.kind = text[0];
  text.remove_prefix(1);
  int64_t size = -1;  // None given.
  if (!text.empty()) {
    if (text.size() > 12 || text.find_first_not_of("0123456789") != absl::string_view::npos ||
        !absl::SimpleAtoi(text, &size)) {
      return absl::InvalidArgumentError(absl::StrCat("dtype ", quoted, ": bad size"));
    }
  }
  switch (dtype.kind) {
    case 'b':
    case 'i':
    case 'u':
    case 'f': {
      const bool valid = dtype.kind == 'b'   ? size == 1
                         : dtype.kind == 'f' ? (size == 2 || size == 4 || size == 8)
                                             : (size == 1 || size == 2 || size == 4 || size == 8);
      if (!valid) {
        return absl::InvalidArgumentError(absl::StrCat("unsupported dtype ", quoted));
      }
      dtype.itemsize = size;
      break;
    }
    case 'U':
      if (size < 0) return absl::InvalidArgumentError(absl::StrCat("dtype ", quoted, ": no size"));
      dtype.itemsize = 4 * size;
      break;
    case 'O':
      dtype.itemsize = 8;  // A pointer in NumPy; the pickle stores the objects themselves.
      break;
    default:
      return absl::InvalidArgumentError(
          absl::StrCat("unsupported dtype ", quoted,
                       " (numbers, bool, unicode and object arrays are supported)"));
  }
  if (dtype.itemsize <= 1 || dtype.kind == 'O') {
    dtype.byte_order = '|';
  } else {
    dtype.byte_order = order == '>' ? '>' : '<';  // '=' and '|' mean native: little-endian.
  }
  return dtype;
}

std::optional<int64_t> CountElements(const std::vector<int64_t>& shape) {
  int64_t count = 1;
  for (int64_t d : shape) {
    if (d < 0 || __builtin_mul_overflow(count, d, &count)) return std::nullopt;
  }
  return count;
}

std::string ShapeString(const std::vector<int64_t>& shape) {
  return absl::StrCat("[", absl::StrJoin(shape, ", "), "]");
}

absl::StatusOr<std::vector<float>> ToFloats(const ArrayBytes& array) {
  if (!array.dtype.is_number()) {
    return absl::InvalidArgumentError(
        absl::StrCat("expected numbers, got a ", array.dtype.Name(), " array"));
  }
  if (array.dtype.byte_order == '>') {
    return absl::InvalidArgumentError(
        absl::StrCat("big-endian ", array.dtype.Name(), " data is not supported"));
  }
  int64_t count;
  if (absl::Status s = CheckBytes(array, &count); !s.ok()) return s;
  std::vector<float> values(count);
  const int64_t size = array.dtype.itemsize;
  for (int64_t i = 0; i < count; ++i) {
    std::optional<float> v = NumberAt(array.dtype, array.data.data() + i * size);
    if (!v.has_value()) {
      return absl::InvalidArgumentError(absl::StrCat("unsupported dtype ", array.dtype.Name()));
    }
    values[i] = *v;
  }
  if (array.fortran_order) return FortranToC(values, array.shape);
  return values;
}

absl::StatusOr<std::vector<std::string>> ToStrings(const ArrayBytes& array) {
  if (array.dtype.kind != 'U' || array.dtype.itemsize % 4 != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("expected strings, got a ", array.dtype.Name(), " array"));
  }
  if (array.dtype.byte_order == '>') {
    return absl::InvalidArgumentError("big-endian unicode data is not supported");
  }
  int64_t count;
  if (absl::Status s = CheckBytes(array, &count); !s.ok()) return s;
  const int64_t chars = array.dtype.itemsize / 4;
  std::vector<std::string> strings(count);
  for (int64_t i = 0; i < count; ++i) {
    const char* element = array.data.data() + i * array.dtype.itemsize;
    int64_t length = chars;
    while (length > 0 && Load<uint32_t>(element + 4 * (length - 1)) == 0) --length;
    for (int64_t c = 0; c < length; ++c) {
      const uint32_t code_point = Load<uint32_t>(element + 4 * c);
      if (!AppendUtf8(code_point, &strings[i])) {
        return absl::InvalidArgumentError(
            absl::StrCat("string ", i, " holds an invalid code point ", code_point));
      }
    }
  }
  if (array.fortran_order) return FortranToC(strings, array.shape);
  return strings;
}

bool AppendUtf8(uint32_t code_point, std::string* out) {
  if (code_point < 0x80) {
    out->push_back(static_cast<char>(code_point));
  } else if (code_point < 0x800) {
    out->push_back(static_cast<char>(0xc0 | (code_point >> 6)));
    out->push_back(static_cast<char>(0x80 | (code_point & 0x3f)));
  } else if (code_point < 0x10000) {
    if (code_point >= 0xd800 && code_point < 0xe000) return false;
    out->push_back(static_cast<char>(0xe0 | (code_point >> 12)));
    out->push_back(static_cast<char>(0x80 | ((code_point >> 6) & 0x3f)));
    out->push_back(static_cast<char>(0x80 | (code_point & 0x3f)));
  } else if (code_point < 0x110000) {
    out->push_back(static_cast<char>(0xf0 | (code_point >> 18)));
    out->push_back(static_cast<char>(0x80 | ((code_point >> 12) & 0x3f)));
    out->push_back(static_cast<char>(0x80 | ((code_point >> 6) & 0x3f)));
    out->push_back(static_cast<char>(0x80 | (code_point & 0x3f)));
  } else {
    return false;
  }
  return true;
}

}  // namespace diffclone::dataset
