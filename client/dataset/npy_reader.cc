#include "client/dataset/npy_reader.h"

#include <cstring>
#include <optional>

#include "absl/status/status.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "client/dataset/read_file.h"

namespace diffclone::dataset {
namespace {

absl::Status Bad(const std::string& source, absl::string_view what) {
  return absl::InvalidArgumentError(absl::StrCat(source, ": cannot read: ", what));
}

// The header is a Python dict literal, e.g. {'descr': '<f4', 'fortran_order': False,
// 'shape': (3, 7), }. This reads exactly the forms NumPy writes (and Python 2's 3L integers).
class HeaderParser {
 public:
  explicit HeaderParser(absl::string_view text) : text_(text) {}

  absl::Status Parse(NpyArray* array) {
    bool have_descr = false, have_order = false, have_shape = false;
    if (!Eat('{')) return Error("the header is not a dict");
    while (!Eat('}')) {
      std::optional<std::string> key = String();
      if (!key.has_value() || !Eat(':')) return Error("the header is not a dict of 'key': value");
      if (*key == "descr") {
        std::optional<std::string> descr = String();
        if (!descr.has_value()) return Error("'descr' is not a type string (a structured dtype?)");
        absl::StatusOr<DType> dtype = ParseTypeString(*descr);
        if (!dtype.ok()) return Error(dtype.status().message());
        if (dtype->kind == 'O') return Error("object arrays cannot be loaded (allow_pickle=False)");
        array->dtype = *dtype;
        have_descr = true;
      } else if (*key == "fortran_order") {
        if (Word("True")) {
          array->fortran_order = true;
        } else if (Word("False")) {
          array->fortran_order = false;
        } else {
          return Error("'fortran_order' is not True or False");
        }
        have_order = true;
      } else if (*key == "shape") {
        if (absl::Status s = Shape(&array->shape); !s.ok()) return s;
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

}  // namespace

absl::StatusOr<NpyArray> ParseNpy(absl::string_view contents, const std::string& source) {
  constexpr absl::string_view kMagic("\x93NUMPY", 6);
  if (contents.size() < 10 || contents.substr(0, 6) != kMagic) {
    return Bad(source, "not a .npy file (no \\x93NUMPY magic)");
  }
  const int major = static_cast<unsigned char>(contents[6]);
  size_t header_length, header_start;
  if (major == 1) {
    header_length = size_t{static_cast<unsigned char>(contents[8])} |
                    size_t{static_cast<unsigned char>(contents[9])} << 8;
    header_start = 10;
  } else if (major == 2 || major == 3) {
    if (contents.size() < 12) return Bad(source, "truncated header");
    header_length = 0;
    for (int i = 0; i < 4; ++i) {
      header_length |= size_t{static_cast<unsigned char>(contents[8 + i])} << (8 * i);
    }
    header_start = 12;
  } else {
    return Bad(source, absl::StrCat(".npy format version ", major, " is not supported"));
  }
  if (contents.size() - header_start < header_length) {
    return Bad(source, absl::StrCat("truncated header: ", header_length, " bytes announced, ",
                                    contents.size() - header_start, " present"));
  }
  NpyArray array;
  HeaderParser parser(contents.substr(header_start, header_length));
  if (absl::Status s = parser.Parse(&array); !s.ok()) return Bad(source, s.message());

  const std::optional<int64_t> count = CountElements(array.shape);
  const size_t data_start = header_start + header_length;
  const size_t available = contents.size() - data_start;
  if (!count.has_value() ||
      (array.dtype.itemsize > 0 &&
       static_cast<uint64_t>(*count) > available / static_cast<uint64_t>(array.dtype.itemsize))) {
    return Bad(source, absl::StrCat("truncated data: shape ", ShapeString(array.shape), " of ",
                                    array.dtype.Name(), " needs more than the ", available,
                                    " bytes after the header"));
  }
  // Like np.load, bytes after the array are ignored.
  array.data = std::string(contents.substr(data_start, *count * array.dtype.itemsize));
  return array;
}

absl::StatusOr<NpyArray> ReadNpyFile(const std::string& path) {
  absl::StatusOr<std::string> contents = ReadWholeFile(path);
  if (!contents.ok()) return contents.status();
  return ParseNpy(*contents, path);
}

}  // namespace diffclone::dataset
