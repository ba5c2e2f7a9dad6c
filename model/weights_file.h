// Reader for the `.bin` weights file (docs/weights-format.md): memory-mapped, every header
// field, checksum and tensor entry validated before anything is used.
#ifndef DIFFCLONE_MODEL_WEIGHTS_FILE_H_
#define DIFFCLONE_MODEL_WEIGHTS_FILE_H_

#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "model/tensor.h"

namespace diffclone {

// kI8: symmetric int8 with one f32 scale per slice along `scale_axis` (value = q * scale),
// the scales in a tensor of their own (TensorInfo::scale).
enum class DType { kF32, kF16, kBF16, kI8 };

const char* DTypeName(DType dtype);
int DTypeSize(DType dtype);

struct TensorInfo {
  std::string name;
  DType dtype = DType::kF32;
  Shape shape;
  uint64_t offset = 0;  // From the start of the data region.
  uint64_t nbytes = 0;
  // kI8 only: the f32 tensor of its scales, shape [shape[scale_axis]], every one finite and > 0
  // (checked at Open); marked used with this tensor.
  const TensorInfo* scale = nullptr;
  int scale_axis = 0;
};

inline constexpr char kWeightsMagic[8] = {'D', 'I', 'F', 'F', 'C', 'L', 'O', 'N'};
inline constexpr uint32_t kWeightsFormatVersion = 1;
inline constexpr uint32_t kWeightsHeaderSize = 64;
inline constexpr uint64_t kWeightsAlignment = 64;

class WeightsFile {
 public:
  // Maps and validates `path`. Every failure names the file and what is wrong.
  static absl::StatusOr<std::unique_ptr<WeightsFile>> Open(const std::string& path);

  WeightsFile(const WeightsFile&) = delete;
  WeightsFile& operator=(const WeightsFile&) = delete;
  ~WeightsFile();

  const std::string& path() const { return path_; }
  const nlohmann::json& metadata() const { return metadata_; }
  const std::vector<TensorInfo>& tensors() const { return tensors_; }
  const TensorInfo* Find(std::string_view name) const;
  bool Contains(std::string_view name) const { return Find(name) != nullptr; }

  // Float view of `name`, which must have exactly the shape `expected`. f32 tensors are read
  // in place from the mapping; f16/bf16 are widened (i8 dequantized with its scales) once into
  // memory this object owns.
  // Marks the tensor used (see CheckAllUsed).
  absl::StatusOr<TensorRef> Get(std::string_view name, const Shape& expected) const;

  // The stored bytes of `name` (any dtype), shape-checked like Get; marks it used.
  absl::StatusOr<const TensorInfo*> GetRaw(std::string_view name, const Shape& expected) const;
  const std::byte* RawData(const TensorInfo& info) const { return data_ + info.offset; }
  // An i8 tensor's scales (info.scale's values), or null for other dtypes.
  const float* Scales(const TensorInfo& info) const {
    return info.scale == nullptr ? nullptr : reinterpret_cast<const float*>(RawData(*info.scale));
  }

  // Fails naming every tensor under `prefix` that no Get/GetRaw asked for: such a tensor means
  // the configuration and the weights disagree.
  absl::Status CheckAllUsed(std::string_view prefix = "") const;

 private:
  WeightsFile() = default;
  absl::Status Parse();
  // Points every i8 tensor at its scale tensor (scale_names[i]: tensor i's), checking it.
  absl::Status LinkScales(const std::vector<std::string>& scale_names);

  std::string path_;
  int fd_ = -1;
  const std::byte* map_ = nullptr;
  size_t map_size_ = 0;
  const std::byte* data_ = nullptr;
  nlohmann::json metadata_;
  std::vector<TensorInfo> tensors_;
  std::map<std::string, size_t, std::less<>> index_;

  mutable std::mutex mu_;
  mutable std::set<std::string, std::less<>> used_;
  mutable std::map<std::string, std::vector<float>, std::less<>> widened_;
};

// IEEE half and bfloat16 to float.
float HalfToFloat(uint16_t h);
float BFloat16ToFloat(uint16_t b);

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_WEIGHTS_FILE_H_
