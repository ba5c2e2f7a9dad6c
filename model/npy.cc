#include "model/npy.h"

#include <cstring>
#include <fstream>
#include <iterator>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"

namespace diffclone {
namespace {

absl::Status Bad(const std::string& path, absl::string_view what) {
  return absl::InvalidArgumentError(absl::StrCat(path, ": not a usable .npy file: ", what));
}

// Value of 'key' in the header dict, as raw text up to the next top-level comma.
absl::string_view HeaderValue(absl::string_view header, absl::string_view key) {
  const std::string quoted = absl::StrCat("'", key, "':");
  size_t pos = header.find(quoted);
  if (pos == absl::string_view::npos) return {};
  absl::string_view rest = absl::StripLeadingAsciiWhitespace(header.substr(pos + quoted.size()));
  if (!rest.empty() && rest[0] == '(') return rest.substr(0, rest.find(')') + 1);
  return rest.substr(0, rest.find_first_of(",}"));
}

}  // namespace

absl::StatusOr<NpyArray> ReadNpy(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat(path, ": cannot open"));
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (bytes.size() < 10 || std::memcmp(bytes.data(), "\x93NUMPY", 6) != 0) {
    return Bad(path, "missing the \\x93NUMPY magic");
  }
  const int major = static_cast<unsigned char>(bytes[6]);
  size_t header_len, header_start;
  if (major == 1) {
    header_len = uint8_t(bytes[8]) | uint8_t(bytes[9]) << 8;
    header_start = 10;
  } else if (major == 2 || major == 3) {
    if (bytes.size() < 12) return Bad(path, "truncated header");
    header_len = uint32_t(uint8_t(bytes[8])) | uint32_t(uint8_t(bytes[9])) << 8 |
                 uint32_t(uint8_t(bytes[10])) << 16 | uint32_t(uint8_t(bytes[11])) << 24;
    header_start = 12;
  } else {
    return Bad(path, absl::StrCat("unknown format version ", major));
  }
  if (bytes.size() < header_start + header_len) return Bad(path, "truncated header");
  const absl::string_view header(bytes.data() + header_start, header_len);

  const absl::string_view descr = HeaderValue(header, "descr");
  const bool is_f32 = descr == "'<f4'";
  const bool is_i64 = descr == "'<i8'";
  if (!is_f32 && !is_i64) {
    return Bad(path, absl::StrCat("dtype ", descr, " (expected '<f4' float32 or '<i8' int64)"));
  }
  if (HeaderValue(header, "fortran_order") != "False") {
    return Bad(path, "Fortran order (save a C-ordered array)");
  }
  absl::string_view shape_text = HeaderValue(header, "shape");
  if (shape_text.size() < 2 || shape_text.front() != '(') return Bad(path, "no shape");
  NpyArray array;
  for (absl::string_view dim :
       absl::StrSplit(shape_text.substr(1, shape_text.size() - 2), ',', absl::SkipWhitespace())) {
    int64_t d;
    if (!absl::SimpleAtoi(absl::StripAsciiWhitespace(dim), &d) || d < 0) {
      return Bad(path, absl::StrCat("bad shape ", shape_text));
    }
    array.shape.push_back(d);
  }
  const int64_t n = NumElements(array.shape);
  const size_t elem = is_f32 ? 4 : 8;
  const size_t data_start = header_start + header_len;
  if (bytes.size() - data_start != size_t(n) * elem) {
    return Bad(path, absl::StrCat("shape ", ShapeString(array.shape), " needs ", n * elem,
                                  " data bytes, file has ", bytes.size() - data_start));
  }
  if (is_f32) {
    array.f32.resize(n);
    std::memcpy(array.f32.data(), bytes.data() + data_start, n * elem);
  } else {
    array.i64.resize(n);
    std::memcpy(array.i64.data(), bytes.data() + data_start, n * elem);
  }
  return array;
}

absl::Status WriteNpy(const std::string& path, const float* data, const Shape& shape) {
  std::string dims;
  for (int64_t d : shape) absl::StrAppend(&dims, d, ",");
  if (shape.size() > 1) dims.pop_back();
  std::string header =
      absl::StrCat("{'descr': '<f4', 'fortran_order': False, 'shape': (", dims, "), }");
  // Pad so the data starts 64-byte aligned, as NumPy does.
  const size_t total = 10 + header.size() + 1;
  header.append((64 - total % 64) % 64, ' ');
  header.push_back('\n');
  std::ofstream out(path, std::ios::binary);
  if (!out) return absl::PermissionDeniedError(absl::StrCat(path, ": cannot write"));
  out.write("\x93NUMPY\x01\x00", 8);
  const uint16_t len = static_cast<uint16_t>(header.size());
  out.put(char(len & 0xff)).put(char(len >> 8));
  out << header;
  out.write(reinterpret_cast<const char*>(data), NumElements(shape) * sizeof(float));
  if (!out) return absl::DataLossError(absl::StrCat(path, ": write failed"));
  return absl::OkStatus();
}

}  // namespace diffclone
