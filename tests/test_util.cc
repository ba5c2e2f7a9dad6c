#include "tests/test_util.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>

#include <zlib.h>

#include <gtest/gtest.h>

#include "common/file.h"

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

TempDir::TempDir() {
  std::string pattern = (std::filesystem::temp_directory_path() / "diffclone_test_XXXXXX").string();
  if (::mkdtemp(pattern.data()) == nullptr) ADD_FAILURE() << "mkdtemp: " << std::strerror(errno);
  path_ = pattern;
}

TempDir::~TempDir() {
  std::error_code error;
  std::filesystem::remove_all(path_, error);
}

std::string TempDir::Write(const std::string& name, const std::string& bytes) const {
  const std::string path = *this / name;
  WriteFile(path, bytes);
  return path;
}

std::string ReadFile(const std::string& path) {
  absl::StatusOr<std::string> bytes = ReadWholeFile(path);
  if (!bytes.ok()) ADD_FAILURE() << bytes.status();
  return bytes.ok() ? *std::move(bytes) : "";
}

void WriteFile(const std::string& path, const std::string& bytes) {
  if (absl::Status s = WriteWholeFile(path, bytes); !s.ok()) ADD_FAILURE() << s;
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

std::string BuildWeightsFile(
    nlohmann::json meta, const std::vector<std::pair<std::string, std::vector<float>>>& tensors) {
  std::string data;
  meta["tensors"] = nlohmann::json::array();
  for (const auto& [name, values] : tensors) {
    data.resize((data.size() + 63) / 64 * 64, '\0');
    meta["tensors"].push_back({{"name", name},
                               {"dtype", "f32"},
                               {"shape", {values.size()}},
                               {"offset", data.size()},
                               {"nbytes", values.size() * 4}});
    data.append(reinterpret_cast<const char*>(values.data()), values.size() * 4);
  }
  // A skeleton header whose data region WithWeightsMetadata copies, then the real metadata.
  std::string skeleton(64, '\0');
  std::memcpy(skeleton.data(), "DIFFCLON", 8);
  const uint32_t version = 1, header = 64;
  std::memcpy(skeleton.data() + 8, &version, 4);
  std::memcpy(skeleton.data() + 12, &header, 4);
  const uint64_t offset = 64, size = data.size();
  std::memcpy(skeleton.data() + 32, &offset, 8);
  std::memcpy(skeleton.data() + 40, &size, 8);
  return WithWeightsMetadata(skeleton + data, meta);
}

int BindLoopback(int type, int* port) {
  const int fd = ::socket(AF_INET, type, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = 0;
  socklen_t len = sizeof(addr);
  if (fd < 0 || ::bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0 ||
      ::getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len) != 0) {
    ADD_FAILURE() << "cannot bind a socket on 127.0.0.1: " << std::strerror(errno);
    if (fd >= 0) ::close(fd);
    return -1;
  }
  *port = ntohs(addr.sin_port);
  return fd;
}

size_t JpegScanStart(const std::string& jpeg) {
  for (size_t i = 2; i + 4 < jpeg.size();) {
    if (static_cast<uint8_t>(jpeg[i]) != 0xFF) return std::string::npos;
    const uint8_t marker = static_cast<uint8_t>(jpeg[i + 1]);
    const size_t length =
        (static_cast<uint8_t>(jpeg[i + 2]) << 8) | static_cast<uint8_t>(jpeg[i + 3]);
    if (marker == 0xDA) return i + 2 + length;
    i += 2 + length;
  }
  return std::string::npos;
}

std::string TcpExchange(int port, std::string_view request, int timeout_seconds) {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = htons(static_cast<uint16_t>(port));
  if (fd < 0 || ::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    ADD_FAILURE() << "cannot connect to 127.0.0.1:" << port << ": " << std::strerror(errno);
    if (fd >= 0) ::close(fd);
    return "";
  }
  timeval timeout{};
  timeout.tv_sec = timeout_seconds;
  ::setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &timeout, sizeof(timeout));
  std::string_view unsent = request;
  while (!unsent.empty()) {
    const ssize_t sent = ::send(fd, unsent.data(), unsent.size(), MSG_NOSIGNAL);
    if (sent <= 0) break;  // The peer may answer and close before it has read everything.
    unsent.remove_prefix(static_cast<size_t>(sent));
  }
  std::string received;
  char buffer[4096];
  ssize_t got;
  while ((got = ::recv(fd, buffer, sizeof(buffer), 0)) > 0) received.append(buffer, got);
  ::close(fd);
  return received;
}

}  // namespace diffclone::testing
