#include "tests/harness.h"

#include <sys/wait.h>

#include <chrono>
#include <cstdio>
#include <thread>
#include <utility>

#include <gtest/gtest.h>

#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "tests/test_util.h"

namespace diffclone::testing {

std::string TinyModel(std::string_view file) {
  return FixtureDir("tiny") + "/" + std::string(file);
}

std::string PourModel() { return std::string(DIFFCLONE_SOURCE_DIR) + "/models/pour.bin"; }

std::string BinaryPath(std::string_view relative) {
  return std::string(DIFFCLONE_BINARY_DIR) + "/" + std::string(relative);
}

std::string LoopbackTarget(int port) { return absl::StrCat("127.0.0.1:", port); }

server::ServerOptions TestServerOptions(std::vector<std::string> weights) {
  server::ServerOptions options;
  options.weights = std::move(weights);
  options.host = "127.0.0.1";
  options.port = 0;
  options.metrics_port = -1;
  return options;
}

std::unique_ptr<server::PolicyServer> StartTestServer(const server::ServerOptions& options) {
  absl::StatusOr<std::unique_ptr<server::PolicyServer>> server =
      server::PolicyServer::Start(options);
  if (!server.ok()) {
    ADD_FAILURE() << "the test server on " << options.host << ":" << options.port
                  << " did not start: " << server.status();
    return nullptr;
  }
  return *std::move(server);
}

double MetricValue(server::PolicyServer& server, const std::string& series) {
  const std::string text = server.metrics().Render();
  const std::string line = "\n" + series + " ";
  const size_t at = ("\n" + text).find(line);
  if (at == std::string::npos) return -1;
  return std::stod(text.substr(at + series.size() + 1));
}

double MetricReaching(server::PolicyServer& server, const std::string& series, double at_least) {
  double value = MetricValue(server, series);
  for (int i = 0; i < 500 && value < at_least; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
    value = MetricValue(server, series);
  }
  return value;
}

bool WaitFor(const std::function<bool()>& condition, absl::Duration limit) {
  for (const absl::Time give_up = absl::Now() + limit; absl::Now() < give_up;) {
    if (condition()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  return condition();
}

ProgramResult RunProgram(const std::string& command) {
  ProgramResult result;
  const std::string both = absl::StrCat("exec 2>&1; ", command);
  FILE* pipe = ::popen(both.c_str(), "r");
  if (pipe == nullptr) {
    result.output = absl::StrCat("popen failed for: ", command);
    return result;
  }
  char buf[4096];
  while (size_t n = std::fread(buf, 1, sizeof(buf), pipe)) result.output.append(buf, n);
  const int status = ::pclose(pipe);
  result.exit_code = status != -1 && WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  return result;
}

}  // namespace diffclone::testing
