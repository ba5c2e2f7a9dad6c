#include "common/npy.h"

#include <bit>
#include <cstring>
#include <optional>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "common/file.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

// Elements are copied straight from the file's little-endian bytes into native values.
static_assert(std::endian::native == std::endian::little, "the .npy reader assumes x86/ARM");

absl::Status Bad(const std::string& source, absl::string_view what) {
  return absl::InvalidArgumentError(absl::StrCat(source, ": cannot read: ", what));
}

std::string ShapeText(const std::vector<int64_t>& shape) {
  return absl::StrCat("[", absl::StrJoin(shape, ", "), "]");
}

// The element count of a shape, or nullopt if a dimension is negative or the product overflows.
std::optional<int64_t> CountElements(const std::vector<int64_t>& shape) {
  int64_t count = 1;
  for (int64_t d : shape) {
    if (d < 0 || __builtin_mul_overflow(count, d, &count)) return std::nullopt;
  }
  return count;
}

// Column-major elements of `shape`, `size` bytes each, in row-major order.
std::string FortranToC(absl::string_view data, const std::vector<int64_t>& shape, size_t size) {
  std::string out(data.size(), '\0');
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
  for (size_t to = 0; to < data.size() / size; ++to) {
    std::memcpy(out.data() + to * size, data.data() + from * size, size);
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

// The header is a Python dict literal, e.g. {'descr': '<f4', 'fortran_order': False,
// 'shape': (3, 7), }. This reads exactly the forms NumPy writes (and Python 2's 3L integers).
class HeaderParser {
 public:
  explicit HeaderParser(absl::string_view text) : text_(text) {}

  absl::Status Parse(NpyArray* array, bool* fortran_order) {
    bool have_descr = false, have_order = false, have_shape = false;
    if (!Eat('{')) return Error("the header is not a dict");
    while (!Eat('}')) {
      std::optional<std::string> key = String();
      if (!key.has_value() || !Eat(':')) return Error("the header is not a dict of 'key': value");
      if (*key == "descr") {
        std::optional<std::string> descr = String();
        if (!descr.has_value()) return Error("'descr' is not a type string (a structured dtype?)");
        absl::StatusOr<NpyDType> dtype = ParseNpyDType(*descr);
        if (!dtype.ok()) return Error(dtype.status().message());
        array->dtype = *dtype;
        have_descr = true;
      } else if (*key == "fortran_order") {
        if (Word("True")) {
          *fortran_order = true;
        } else if (Word("False")) {
          *fortran_order = false;
        } else {
          return Error("'fortran_order' is not True or False");
        }
        have_order = true;
      } else if (*key == "shape") {
        DC_RETURN_IF_ERROR(Shape(&array->shape));
        have_shape = true;
      } else {
        return Error(absl::StrCat("unexpected header key '", *key, "'"));
      }
      if (!Eat(',') && !Peek('}')) return Error("the header is not a dict");
    }
    SkipSpace();
    if (pos_ != text_.size()) return Error("text after the header dict");
    if (!have_descr || !have_order || !have_shape) {
      return Error("the header lacks 'descr', 'fortran_order' or 'shape'");
    }
    return absl::OkStatus();
  }

 private:
  absl::Status Error(absl::string_view what) const {
    return absl::InvalidArgumentError(absl::StrCat(what, " (header offset ", pos_, ")"));
  }
  void SkipSpace() {
    while (pos_ < text_.size() && (text_[pos_] == ' ' || text_[pos_] == '\t' ||
                                   text_[pos_] == '\n' || text_[pos_] == '\r')) {
      ++pos_;
    }
  }
  bool Peek(char c) {
    SkipSpace();
    return pos_ < text_.size() && text_[pos_] == c;
  }
  bool Eat(char c) {
    if (!Peek(c)) return false;
    ++pos_;
    return true;
  }
  bool Word(absl::string_view word) {
    SkipSpace();
    if (text_.substr(pos_, word.size()) != word) return false;
    pos_ += word.size();
    return true;
  }
  // A quoted string without escapes (NumPy's keys and type strings have none).
  std::optional<std::string> String() {
    SkipSpace();
    if (pos_ >= text_.size() || (text_[pos_] != '\'' && text_[pos_] != '"')) return std::nullopt;
    const char quote = text_[pos_];
    const size_t end = text_.find(quote, pos_ + 1);
    if (end == absl::string_view::npos) return std::nullopt;
    std::string value(text_.substr(pos_ + 1, end - pos_ - 1));
    if (value.find('\\') != std::string::npos) return std::nullopt;
    pos_ = end + 1;
    return value;
  }
  absl::Status Shape(std::vector<int64_t>* shape) {
    shape->clear();
    if (!Eat('(')) return Error("'shape' is not a tuple");
    while (!Eat(')')) {
      SkipSpace();
      const size_t start = pos_;
      while (pos_ < text_.size() && text_[pos_] >= '0' && text_[pos_] <= '9') ++pos_;
      int64_t dim;
      if (pos_ == start || pos_ - start > 18 ||
          !absl::SimpleAtoi(text_.substr(start, pos_ - start), &dim)) {
        return Error("'shape' is not a tuple of non-negative integers");
      }
      if (pos_ < text_.size() && text_[pos_] == 'L') ++pos_;
      shape->push_back(dim);
      if (!Eat(',') && !Peek(')')) return Error("'shape' is not a tuple of integers");
    }
    return absl::OkStatus();
  }

  absl::string_view text_;
  size_t pos_ = 0;
};

// The header's length and where it starts, after the magic and the version.
absl::Status ReadPreamble(absl::string_view contents, const std::string& source,
                          size_t* header_length, size_t* header_start) {
  constexpr absl::string_view kMagic("\x93NUMPY", 6);
  if (contents.size() < 10 || contents.substr(0, 6) != kMagic) {
    return Bad(source, "not a .npy file (no \\x93NUMPY magic)");
  }
  const int major = static_cast<unsigned char>(contents[6]);
  if (major != 1 && major != 2 && major != 3) {
    return Bad(source, absl::StrCat(".npy format version ", major, " is not supported"));
  }
  // Version 1.0 has a 2-byte little-endian length; 2.0 and 3.0 (UTF-8 headers) a 4-byte one.
  const int length_bytes = major == 1 ? 2 : 4;
  if (contents.size() < size_t(8 + length_bytes)) return Bad(source, "truncated header");
  *header_length = 0;
  for (int i = 0; i < length_bytes; ++i) {
    *header_length |= size_t{static_cast<unsigned char>(contents[8 + i])} << (8 * i);
  }
  *header_start = 8 + length_bytes;
  if (contents.size() - *header_start < *header_length) {
    return Bad(source, absl::StrCat("truncated header: ", *header_length, " bytes announced, ",
                                    contents.size() - *header_start, " present"));
  }
  return absl::OkStatus();
}

template <typename T>
std::vector<T> Elements(absl::string_view data) {
  std::vector<T> values(data.size() / sizeof(T));
  // An empty array's data may be null, which memcpy must not be given even for 0 bytes.
  if (!values.empty()) std::memcpy(values.data(), data.data(), values.size() * sizeof(T));
  return values;
}

}  // namespace

std::string NpyDType::Name() const {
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

absl::StatusOr<NpyDType> ParseNpyDType(absl::string_view text) {
  const std::string quoted = absl::StrCat("'", text, "'");
  NpyDType dtype;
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
      if (!valid) return absl::InvalidArgumentError(absl::StrCat("unsupported dtype ", quoted));
      dtype.itemsize = size;
      break;
    }
    case 'U':
      if (size < 0) return absl::InvalidArgumentError(absl::StrCat("dtype ", quoted, ": no size"));
      dtype.itemsize = 4 * size;
      break;
    case 'O':
      return absl::InvalidArgumentError("object arrays cannot be loaded (allow_pickle=False)");
    default:
      return absl::InvalidArgumentError(absl::StrCat(
          "unsupported dtype ", quoted, " (numbers, bool and unicode arrays are supported)"));
  }
  // '=' and '|' mean native: little-endian.
  dtype.byte_order = dtype.itemsize <= 1 ? '|' : order == '>' ? '>' : '<';
  return dtype;
}

std::string NpyArray::Describe() const { return absl::StrCat(dtype.Name(), " ", ShapeText(shape)); }

absl::StatusOr<NpyArray> ParseNpy(absl::string_view contents, const std::string& source) {
  size_t header_length = 0, header_start = 0;
  DC_RETURN_IF_ERROR(ReadPreamble(contents, source, &header_length, &header_start));
  NpyArray array;
  bool fortran_order = false;
  HeaderParser parser(contents.substr(header_start, header_length));
  if (absl::Status s = parser.Parse(&array, &fortran_order); !s.ok()) {
    return Bad(source, s.message());
  }

  const std::optional<int64_t> count = CountElements(array.shape);
  const size_t itemsize = static_cast<size_t>(array.dtype.itemsize);
  const size_t data_start = header_start + header_length;
  const size_t available = contents.size() - data_start;
  if (!count.has_value() ||
      (itemsize > 0 && static_cast<uint64_t>(*count) > available / itemsize)) {
    return Bad(source, absl::StrCat("truncated data: ", array.Describe(), " needs more than the ",
                                    available, " bytes after the header"));
  }
  absl::string_view data = contents.substr(data_start, *count * itemsize);
  std::string reordered;
  if (fortran_order && itemsize > 0) {
    reordered = FortranToC(data, array.shape, itemsize);
    data = reordered;
  }
  if (array.dtype == kNpyFloat32) {
    array.f32 = Elements<float>(data);
  } else if (array.dtype == kNpyInt64) {
    array.i64 = Elements<int64_t>(data);
  } else {
    array.bytes = std::string(data);
  }
  return array;
}

absl::StatusOr<NpyArray> ReadNpy(const std::string& path) {
  DC_ASSIGN_OR_RETURN(const std::string contents, ReadWholeFile(path));
  return ParseNpy(contents, path);
}

absl::Status WriteNpy(const std::string& path, absl::string_view descr, absl::string_view data,
                      const std::vector<int64_t>& shape, bool fortran_order) {
  DC_ASSIGN_OR_RETURN(const NpyDType dtype, ParseNpyDType(descr));
  const std::optional<int64_t> count = CountElements(shape);
  int64_t bytes;
  if (!count.has_value() || __builtin_mul_overflow(*count, dtype.itemsize, &bytes) ||
      static_cast<uint64_t>(bytes) != data.size()) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": cannot write ", data.size(), " bytes as ", dtype.Name(), " ", ShapeText(shape)));
  }
  // Python's repr of the shape tuple: (), (3,), (2, 3).
  std::string dims = absl::StrJoin(shape, ", ");
  if (shape.size() == 1) dims += ",";
  std::string header =
      absl::StrCat("{'descr': '", descr, "', 'fortran_order': ", fortran_order ? "True" : "False",
                   ", 'shape': (", dims, "), }");
  // Magic (6) + version (2) + length (2) + header + '\n', padded to a multiple of 64.
  header.append((64 - (10 + header.size() + 1) % 64) % 64, ' ');
  header += '\n';
  if (header.size() > 0xffff) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": a .npy 1.0 header cannot hold ", ShapeText(shape)));
  }
  std::string file("\x93NUMPY\x01\x00", 8);
  file += static_cast<char>(header.size() & 0xff);
  file += static_cast<char>(header.size() >> 8);
  file += header;
  file.append(data.data(), data.size());
  return WriteWholeFile(path, file);
}

absl::Status WriteNpy(const std::string& path, const float* data,
                      const std::vector<int64_t>& shape) {
  const std::optional<int64_t> count = CountElements(shape);
  const size_t bytes = count.has_value() ? size_t(*count) * sizeof(float) : 0;
  return WriteNpy(path, "<f4", absl::string_view(reinterpret_cast<const char*>(data), bytes),
                  shape);
}

absl::Status WriteNpy(const std::string& path, const uint8_t* data,
                      const std::vector<int64_t>& shape) {
  const std::optional<int64_t> count = CountElements(shape);
  const size_t bytes = count.has_value() ? size_t(*count) : 0;
  return WriteNpy(path, "|u1", absl::string_view(reinterpret_cast<const char*>(data), bytes),
                  shape);
}

}  // namespace diffclone
