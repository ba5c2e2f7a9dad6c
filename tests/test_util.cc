#include "tests/test_util.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>

#include <zlib.h>

#include <gtest/gtest.h>

namespace diffclone::testing {

std::string FixtureDir(std::string_view size) {
  const char* env = std::getenv("DIFFCLONE_TESTDATA");
  std::string root = env != nullptr ? env : DIFFCLONE_TESTDATA;
  return root + "/" + std::string(size);
}

NpyArray LoadNpy(const std::string& path) {
  absl::StatusOr<NpyArray> array = ReadNpy(path);
  if (!array.ok()) {
    ADD_FAILURE() << array.status();
    return {};
  }
  return *std::move(array);
}

double MaxAbsError(std::span<const float> actual, std::span<const float> expected) {
  EXPECT_EQ(actual.size(), expected.size());
  double err = 0;
  for (size_t i = 0; i < std::min(actual.size(), expected.size()); ++i) {
    const double d = std::abs(double(actual[i]) - double(expected[i]));
    if (!(d <= err)) err = d;  // Propagates NaN.
  }
  return err;
}

double MaxRelativeError(std::span<const float> actual, std::span<const float> expected) {
  double scale = 0;
  for (float e : expected) scale = std::max(scale, std::abs(double(e)));
  return MaxAbsError(actual, expected) / std::max(scale, 1e-30);
}

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

void WriteFile(const std::string& path, const std::string& bytes) {
  std::ofstream(path, std::ios::binary).write(bytes.data(), bytes.size());
}

namespace {
uint64_t U64At(const std::string& bytes, size_t offset) {
  uint64_t v = 0;
  if (bytes.size() >= offset + 8) std::memcpy(&v, bytes.data() + offset, 8);
  return v;
}
}  // namespace

nlohmann::json WeightsMetadata(const std::string& bytes) {
  return nlohmann::json::parse(bytes.substr(U64At(bytes, 16), U64At(bytes, 24)));
}

std::string WithWeightsMetadata(const std::string& bytes, const nlohmann::json& meta) {
  const uint64_t data_offset = U64At(bytes, 32), data_size = U64At(bytes, 40);
  const std::string data = bytes.substr(data_offset, data_size);
  const std::string text = meta.dump();
  const uint64_t new_data_offset = (64 + text.size() + 63) / 64 * 64;
  std::string out(new_data_offset, '\0');
  std::memcpy(out.data() + 64, text.data(), text.size());
  out += data;
  auto put32 = [&](size_t at, uint32_t v) { std::memcpy(out.data() + at, &v, 4); };
  auto put64 = [&](size_t at, uint64_t v) { std::memcpy(out.data() + at, &v, 8); };
  std::memcpy(out.data(), bytes.data(), 16);  // Magic, version, header size.
  put64(16, 64);
  put64(24, text.size());
  put64(32, new_data_offset);
  put64(40, data_size);
  put32(48, crc32(0, reinterpret_cast<const Bytef*>(text.data()), text.size()));
  put32(52, crc32(0, reinterpret_cast<const Bytef*>(data.data()), data.size()));
  put32(56, 0);
  put32(60, crc32(0, reinterpret_cast<const Bytef*>(out.data()), 60));
  return out;
}

}  // namespace diffclone::testing
