#include "model/weights_file.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>
#include <zlib.h>

#include <bit>
#include <cerrno>
#include <cstring>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/string_view.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

// zlib's crc32 takes a uInt length: feed large regions in pieces.
uint32_t Crc32(const std::byte* data, uint64_t size) {
  uLong crc = crc32(0L, Z_NULL, 0);
  constexpr uint64_t kChunk = 1u << 30;
  for (uint64_t done = 0; done < size; done += kChunk) {
    const uint64_t n = std::min(kChunk, size - done);
    crc = crc32(crc, reinterpret_cast<const Bytef*>(data + done), static_cast<uInt>(n));
  }
  return static_cast<uint32_t>(crc);
}

template <typename T>
T ReadLE(const std::byte* p) {
  static_assert(std::endian::native == std::endian::little, "little-endian hosts only");
  T v;
  std::memcpy(&v, p, sizeof(T));
  return v;
}

// The index of `t`'s first NaN or infinity, or -1. An IEEE value is non-finite when its
// exponent bits are all ones: 0x7f800000 (f32), 0x7c00 (f16), 0x7f80 (bf16).
int64_t FirstNonFinite(const TensorInfo& t, const std::byte* data) {
  if (t.dtype == DType::kI8) return -1;  // Integers; their scales are checked with them.
  const int64_t n = static_cast<int64_t>(t.nbytes) / DTypeSize(t.dtype);
  for (int64_t i = 0; i < n; ++i) {
    bool finite;
    if (t.dtype == DType::kF32) {
      finite = (ReadLE<uint32_t>(data + 4 * i) & 0x7f800000u) != 0x7f800000u;
    } else {
      const uint16_t mask = t.dtype == DType::kF16 ? 0x7c00 : 0x7f80;
      finite = (ReadLE<uint16_t>(data + 2 * i) & mask) != mask;
    }
    if (!finite) return i;
  }
  return -1;
}

absl::StatusOr<DType> ParseDType(const std::string& s) {
  if (s == "f32") return DType::kF32;
  if (s == "f16") return DType::kF16;
  if (s == "bf16") return DType::kBF16;
  if (s == "i8") return DType::kI8;
  return absl::InvalidArgumentError(absl::StrCat("unknown dtype '", s, "'"));
}

}  // namespace

const char* DTypeName(DType dtype) {
  switch (dtype) {
    case DType::kF32:
      return "f32";
    case DType::kF16:
      return "f16";
    case DType::kBF16:
      return "bf16";
    case DType::kI8:
      return "i8";
  }
  return "?";
}

int DTypeSize(DType dtype) {
  switch (dtype) {
    case DType::kF32:
      return 4;
    case DType::kI8:
      return 1;
    default:
      return 2;
  }
}

float HalfToFloat(uint16_t h) {
  const uint32_t sign = uint32_t(h & 0x8000) << 16;
  const uint32_t exp = (h >> 10) & 0x1f;
  uint32_t mant = h & 0x3ff;
  uint32_t bits;
  if (exp == 0) {
    if (mant == 0) {
      bits = sign;
    } else {  // Subnormal: renormalize.
      int e = -1;
      do {
        ++e;
        mant <<= 1;
      } while ((mant & 0x400) == 0);
      bits = sign | uint32_t(127 - 15 - e) << 23 | (mant & 0x3ff) << 13;
    }
  } else if (exp == 31) {
    bits = sign | 0x7f800000u | mant << 13;
  } else {
    bits = sign | (exp + 127 - 15) << 23 | mant << 13;
  }
  return std::bit_cast<float>(bits);
}

float BFloat16ToFloat(uint16_t b) { return std::bit_cast<float>(uint32_t(b) << 16); }

absl::StatusOr<std::unique_ptr<WeightsFile>> WeightsFile::Open(const std::string& path) {
  std::unique_ptr<WeightsFile> file(new WeightsFile());
  file->path_ = path;
  file->fd_ = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (file->fd_ < 0) {
    return absl::NotFoundError(absl::StrCat(path, ": cannot open: ", std::strerror(errno)));
  }
  struct stat st;
  if (::fstat(file->fd_, &st) != 0 || !S_ISREG(st.st_mode)) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": not a regular file"));
  }
  file->map_size_ = static_cast<size_t>(st.st_size);
  if (file->map_size_ < kWeightsHeaderSize) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": truncated: ", file->map_size_,
                                                   " bytes, shorter than the ", kWeightsHeaderSize,
                                                   "-byte header"));
  }
  void* m = ::mmap(nullptr, file->map_size_, PROT_READ, MAP_PRIVATE, file->fd_, 0);
  if (m == MAP_FAILED) {
    file->map_ = nullptr;
    return absl::InternalError(absl::StrCat(path, ": mmap failed: ", std::strerror(errno)));
  }
  file->map_ = static_cast<const std::byte*>(m);
  if (absl::Status s = file->Parse(); !s.ok()) {
    return absl::Status(s.code(), absl::StrCat(path, ": ", s.message()));
  }
  return file;
}

WeightsFile::~WeightsFile() {
  if (map_ != nullptr) ::munmap(const_cast<std::byte*>(map_), map_size_);
  if (fd_ >= 0) ::close(fd_);
}

absl::Status WeightsFile::Parse() {
  const std::byte* h = map_;
  if (std::memcmp(h, kWeightsMagic, sizeof(kWeightsMagic)) != 0) {
    return absl::InvalidArgumentError(
        "wrong magic: not a DiffClone weights file (expected 'DIFFCLON')");
  }
  const uint32_t version = ReadLE<uint32_t>(h + 8);
  if (version != kWeightsFormatVersion) {
    return absl::InvalidArgumentError(absl::StrCat("unsupported format version ", version,
                                                   " (this build reads version ",
                                                   kWeightsFormatVersion, ")"));
  }
  const uint32_t header_crc = ReadLE<uint32_t>(h + 60);
  if (const uint32_t actual = Crc32(h, 60); actual != header_crc) {
    return absl::DataLossError(
        absl::StrCat("header checksum mismatch: stored ", header_crc, ", computed ", actual));
  }
  const uint32_t header_size = ReadLE<uint32_t>(h + 12);
  const uint64_t meta_offset = ReadLE<uint64_t>(h + 16);
  const uint64_t meta_size = ReadLE<uint64_t>(h + 24);
  const uint64_t data_offset = ReadLE<uint64_t>(h + 32);
  const uint64_t data_size = ReadLE<uint64_t>(h + 40);
  const uint32_t meta_crc = ReadLE<uint32_t>(h + 48);
  const uint32_t data_crc = ReadLE<uint32_t>(h + 52);
  const uint64_t file_size = map_size_;
  if (header_size != kWeightsHeaderSize) {
    return absl::InvalidArgumentError(
        absl::StrCat("header size ", header_size, ", expected ", kWeightsHeaderSize));
  }
  if (meta_offset < kWeightsHeaderSize || meta_size > file_size ||
      meta_offset > file_size - meta_size) {
    return absl::InvalidArgumentError(absl::StrCat("metadata [", meta_offset, ", +", meta_size,
                                                   ") lies outside the file of ", file_size,
                                                   " bytes (truncated?)"));
  }
  if (data_offset % kWeightsAlignment != 0 || data_offset < meta_offset + meta_size) {
    return absl::InvalidArgumentError(
        absl::StrCat("data offset ", data_offset, " is not 64-byte aligned after the metadata"));
  }
  // Compared without forming data_offset + data_size, which a bogus header could overflow.
  if (data_size > file_size || data_offset > file_size - data_size) {
    return absl::InvalidArgumentError(absl::StrCat("file size ", file_size,
                                                   " bytes, header says data at ", data_offset,
                                                   " of ", data_size, " bytes (truncated)"));
  }
  if (data_offset + data_size != file_size) {
    return absl::InvalidArgumentError(absl::StrCat("file size ", file_size, " bytes, header says ",
                                                   data_offset, " + ", data_size, " = ",
                                                   data_offset + data_size, " (trailing bytes)"));
  }
  if (const uint32_t actual = Crc32(map_ + meta_offset, meta_size); actual != meta_crc) {
    return absl::DataLossError(
        absl::StrCat("metadata checksum mismatch: stored ", meta_crc, ", computed ", actual));
  }
  for (uint64_t i = meta_offset + meta_size; i < data_offset; ++i) {
    if (map_[i] != std::byte{0}) {
      return absl::DataLossError(absl::StrCat("non-zero padding byte at offset ", i));
    }
  }
  data_ = map_ + data_offset;
  if (const uint32_t actual = Crc32(data_, data_size); actual != data_crc) {
    return absl::DataLossError(
        absl::StrCat("tensor data checksum mismatch: stored ", data_crc, ", computed ", actual));
  }

  const char* meta_begin = reinterpret_cast<const char*>(map_ + meta_offset);
  metadata_ = nlohmann::json::parse(meta_begin, meta_begin + meta_size, nullptr,
                                    /*allow_exceptions=*/false);
  if (metadata_.is_discarded() || !metadata_.is_object()) {
    return absl::InvalidArgumentError("metadata is not a JSON object");
  }
  // Every field is type-checked before it is read: nlohmann's value() and get() throw on a
  // wrong type, and the file is untrusted input.
  const auto format = metadata_.find("format");
  if (format == metadata_.end() || !format->is_string() ||
      format->get<std::string>() != "diffclone-weights") {
    return absl::InvalidArgumentError("metadata field 'format' is not \"diffclone-weights\"");
  }
  auto it = metadata_.find("tensors");
  if (it == metadata_.end() || !it->is_array()) {
    return absl::InvalidArgumentError("metadata field 'tensors' is missing or not a list");
  }
  std::vector<std::string> scale_names;  // Per tensor: an i8 one's scale tensor, else "".
  for (const nlohmann::json& entry : *it) {
    TensorInfo info;
    if (!entry.is_object() || !entry.contains("name") || !entry["name"].is_string()) {
      return absl::InvalidArgumentError(
          absl::StrCat("tensor entry ", tensors_.size(), " has no name"));
    }
    info.name = entry["name"].get<std::string>();
    auto bad = [&](absl::string_view what) {
      return absl::InvalidArgumentError(absl::StrCat("tensor '", info.name, "': ", what));
    };
    if (!entry.contains("dtype") || !entry["dtype"].is_string()) return bad("no dtype");
    absl::StatusOr<DType> dtype = ParseDType(entry["dtype"].get<std::string>());
    if (!dtype.ok()) return bad(dtype.status().message());
    info.dtype = *dtype;
    if (!entry.contains("shape") || !entry["shape"].is_array()) return bad("no shape");
    for (const nlohmann::json& d : entry["shape"]) {
      if (!d.is_number_integer() || d.get<int64_t>() < 0) return bad("shape has a bad dimension");
      info.shape.push_back(d.get<int64_t>());
    }
    if (!entry.contains("offset") || !entry["offset"].is_number_unsigned() ||
        !entry.contains("nbytes") || !entry["nbytes"].is_number_unsigned()) {
      return bad("offset or nbytes missing");
    }
    if (entry.contains("scale") != (info.dtype == DType::kI8) ||
        entry.contains("scale_axis") != (info.dtype == DType::kI8)) {
      return bad("'scale' and 'scale_axis' belong to i8 tensors, and every i8 tensor has both");
    }
    if (info.dtype == DType::kI8) {
      if (!entry["scale"].is_string()) return bad("'scale' is not a tensor name");
      if (!entry["scale_axis"].is_number_unsigned() ||
          entry["scale_axis"].get<uint64_t>() >= info.shape.size()) {
        return bad(absl::StrCat("'scale_axis' is not an axis of shape ", ShapeString(info.shape)));
      }
      info.scale_axis = static_cast<int>(entry["scale_axis"].get<uint64_t>());
      scale_names.push_back(entry["scale"].get<std::string>());
    } else {
      scale_names.emplace_back();
    }
    info.offset = entry["offset"].get<uint64_t>();
    info.nbytes = entry["nbytes"].get<uint64_t>();
    // The shape is untrusted: multiply with overflow checks before anything trusts the count.
    uint64_t expected_bytes = DTypeSize(info.dtype);
    for (int64_t d : info.shape) {
      if (__builtin_mul_overflow(expected_bytes, uint64_t(d), &expected_bytes)) {
        return bad(absl::StrCat("shape ", ShapeString(info.shape), " is too large"));
      }
    }
    if (info.nbytes != expected_bytes) {
      return bad(absl::StrCat("nbytes ", info.nbytes, " but shape ", ShapeString(info.shape),
                              " of ", DTypeName(info.dtype), " needs ", expected_bytes));
    }
    if (info.offset % kWeightsAlignment != 0) {
      return bad(absl::StrCat("offset ", info.offset, " is not 64-byte aligned"));
    }
    if (info.offset > data_size || info.nbytes > data_size - info.offset) {
      return bad(absl::StrCat("bytes [", info.offset, ", +", info.nbytes,
                              ") lie outside the data region of ", data_size, " bytes"));
    }
    if (!index_.emplace(info.name, tensors_.size()).second) return bad("appears twice");
    tensors_.push_back(std::move(info));
  }
  // A checksum only says the bytes are the exporter's: a NaN it wrote (a diverged training run)
  // would make every chunk NaN. Found here, by name, before the model serves.
  for (const TensorInfo& t : tensors_) {
    if (const int64_t at = FirstNonFinite(t, RawData(t)); at >= 0) {
      // The element's index in the tensor's shape: [2, 1] in a [4, 3] tensor for 7.
      std::vector<int64_t> index(t.shape.size());
      for (int64_t d = static_cast<int64_t>(t.shape.size()) - 1, rest = at; d >= 0; --d) {
        index[d] = rest % t.shape[d];
        rest /= t.shape[d];
      }
      return absl::InvalidArgumentError(
          absl::StrCat("tensor '", t.name, "'[", absl::StrJoin(index, ", "),
                       "] is not finite (NaN or infinity); a model's weights must all be finite"));
    }
  }
  return LinkScales(scale_names);
}

absl::Status WeightsFile::LinkScales(const std::vector<std::string>& scale_names) {
  for (size_t i = 0; i < tensors_.size(); ++i) {
    TensorInfo& t = tensors_[i];
    if (t.dtype != DType::kI8) continue;
    const std::string& name = scale_names[i];
    auto bad = [&](absl::string_view what) {
      return absl::InvalidArgumentError(
          absl::StrCat("tensor '", t.name, "': its scale tensor '", name, "' ", what));
    };
    const TensorInfo* scale = Find(name);
    if (scale == nullptr) return bad("is missing");
    const Shape expected = {t.shape[t.scale_axis]};
    if (scale->dtype != DType::kF32 || scale->shape != expected) {
      return bad(absl::StrCat("is ", DTypeName(scale->dtype), " ", ShapeString(scale->shape),
                              ", expected f32 ", ShapeString(expected), " (one per slice along ",
                              "axis ", t.scale_axis, ")"));
    }
    const float* values = reinterpret_cast<const float*>(RawData(*scale));
    for (int64_t c = 0; c < expected[0]; ++c) {
      if (!(values[c] > 0)) {  // Finite already: every f32 tensor was checked.
        return bad(absl::StrCat("has ", values[c], " at [", c,
                                "]: a scale must be positive (a zero would erase the slice)"));
      }
    }
    t.scale = scale;
  }
  return absl::OkStatus();
}

const TensorInfo* WeightsFile::Find(std::string_view name) const {
  auto it = index_.find(name);
  return it == index_.end() ? nullptr : &tensors_[it->second];
}

absl::StatusOr<const TensorInfo*> WeightsFile::GetRaw(std::string_view name,
                                                      const Shape& expected) const {
  const TensorInfo* info = Find(name);
  if (info == nullptr) {
    return absl::NotFoundError(absl::StrCat(path_, ": tensor '", std::string(name),
                                            "' is missing (expected shape ", ShapeString(expected),
                                            ")"));
  }
  if (info->shape != expected) {
    return absl::InvalidArgumentError(absl::StrCat(path_, ": tensor '", std::string(name),
                                                   "' has shape ", ShapeString(info->shape),
                                                   ", expected ", ShapeString(expected)));
  }
  std::lock_guard<std::mutex> lock(mu_);
  used_.emplace(name);
  if (info->scale != nullptr) used_.emplace(info->scale->name);
  return info;
}

absl::StatusOr<TensorRef> WeightsFile::Get(std::string_view name, const Shape& expected) const {
  DC_ASSIGN_OR_RETURN(const TensorInfo* info, GetRaw(name, expected));
  const TensorInfo& t = *info;
  if (t.dtype == DType::kF32) return TensorRef{reinterpret_cast<const float*>(RawData(t)), t.shape};
  std::lock_guard<std::mutex> lock(mu_);
  auto it = widened_.find(name);
  if (it == widened_.end()) {
    const int64_t n = NumElements(t.shape);
    std::vector<float> values(n);
    const std::byte* src = RawData(t);
    if (t.dtype == DType::kI8) {
      // Element i lies in slice (i / inner) % shape[axis], inner = the axes after it.
      int64_t inner = 1;
      for (size_t d = t.scale_axis + 1; d < t.shape.size(); ++d) inner *= t.shape[d];
      const float* scales = Scales(t);
      for (int64_t i = 0; i < n; ++i) {
        values[i] =
            float(static_cast<int8_t>(src[i])) * scales[(i / inner) % t.shape[t.scale_axis]];
      }
    } else {
      for (int64_t i = 0; i < n; ++i) {
        const uint16_t v = ReadLE<uint16_t>(src + 2 * i);
        values[i] = t.dtype == DType::kF16 ? HalfToFloat(v) : BFloat16ToFloat(v);
      }
    }
    it = widened_.emplace(std::string(name), std::move(values)).first;
  }
  return TensorRef{it->second.data(), t.shape};
}

absl::Status WeightsFile::CheckAllUsed(std::string_view prefix) const {
  std::vector<std::string> extra;
  std::lock_guard<std::mutex> lock(mu_);
  for (const TensorInfo& t : tensors_) {
    if (t.name.starts_with(prefix) && !used_.contains(t.name)) extra.push_back(t.name);
  }
  if (extra.empty()) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrCat(
      path_, ": ", extra.size(), " unexpected tensor(s) not used by the model: ",
      absl::StrJoin(extra.begin(), extra.begin() + std::min<size_t>(extra.size(), 10), ", "),
      extra.size() > 10 ? ", ..." : ""));
}

}  // namespace diffclone
