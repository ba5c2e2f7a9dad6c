// Helpers shared by the parity tests.
#ifndef DIFFCLONE_TESTS_TEST_UTIL_H_
#define DIFFCLONE_TESTS_TEST_UTIL_H_

#include <span>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "common/npy.h"

namespace diffclone::testing {

// DIFFCLONE_TESTDATA/<size>: "tiny" or "full" (tests/fixtures.md).
std::string FixtureDir(std::string_view size);
// Loads `path`; fails the current test (ADD_FAILURE) and returns an empty array on error.
NpyArray LoadNpy(const std::string& path);
// max |actual - expected| / max |expected|: the relative error the parity bounds use.
double MaxRelativeError(std::span<const float> actual, std::span<const float> expected);
// max |actual - expected|.
double MaxAbsError(std::span<const float> actual, std::span<const float> expected);

// A fresh folder under the system's temporary directory, removed with its contents when this
// goes out of scope; fails the current test if it cannot be made.
class TempDir {
 public:
  TempDir();
  ~TempDir();
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;
  const std::string& path() const { return path_; }
  std::string operator/(const std::string& name) const { return path_ + "/" + name; }
  // Writes `bytes` to the file `name` in it (WriteFile) and returns the file's path.
  std::string Write(const std::string& name, const std::string& bytes) const;

 private:
  std::string path_;
};

// A whole file's bytes; fails the current test (ADD_FAILURE) and returns "" when it cannot be
// read.
std::string ReadFile(const std::string& path);
void WriteFile(const std::string& path, const std::string& bytes);

// The metadata JSON of a weights file's bytes.
nlohmann::json WeightsMetadata(const std::string& weights_bytes);
// The same tensor data under new metadata, re-serialized with valid checksums: what a buggy or
// hostile exporter could write, to reach the checks behind the checksums.
std::string WithWeightsMetadata(const std::string& weights_bytes, const nlohmann::json& meta);

// A complete weights file from metadata (without "tensors") and f32 tensors, laid out as the
// exporter does: for unit tests that need a model no exporter writes.
std::string BuildWeightsFile(
    nlohmann::json meta, const std::vector<std::pair<std::string, std::vector<float>>>& tensors);

// A socket of `type` (SOCK_STREAM, SOCK_DGRAM) bound to a free port of 127.0.0.1, which is
// stored in *port; fails the current test and returns -1 on error.
int BindLoopback(int type, int* port);

// Where a JPEG's entropy-coded data starts: just after its first SOS segment's header; npos if
// the markers before it do not parse.
size_t JpegScanStart(const std::string& jpeg);

// Opens a TCP connection to 127.0.0.1:port, sends `request`, and reads until the peer closes
// the connection or `timeout_seconds` pass without a byte; returns what came back ("" when
// nothing did; fails the current test when it cannot connect). For raw protocol exchanges.
std::string TcpExchange(int port, std::string_view request, int timeout_seconds);

}  // namespace diffclone::testing

#endif  // DIFFCLONE_TESTS_TEST_UTIL_H_
