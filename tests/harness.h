// The test harness: what tests that serve, call or run the project's programs share. A test
// server is the real PolicyServer on loopback; programs are the real binaries of this build.
#ifndef DIFFCLONE_TESTS_HARNESS_H_
#define DIFFCLONE_TESTS_HARNESS_H_

#include <functional>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "absl/time/time.h"
#include "server/policy_server.h"
#include "tests/test_util.h"

namespace diffclone::testing {

// DIFFCLONE_TESTDATA/tiny/<file>: a tiny parity model (tests/fixtures.md). The tests reading it
// are listed in tests/CMakeLists.txt (DIFFCLONE_TESTS_READING_TINY).
std::string TinyModel(std::string_view file = "model.bin");
// The shipped default model, models/pour.bin of the source tree.
std::string PourModel();
// DIFFCLONE_BINARY_DIR/<relative>: a program of this build, e.g. "server/diffclone_server".
std::string BinaryPath(std::string_view relative);
// "127.0.0.1:<port>".
std::string LoopbackTarget(int port);

// A test server's options: `weights` (the tiny model by default) on 127.0.0.1, on a port the
// kernel picks, without the metrics endpoint; the rest as the server's defaults. Tests change
// fields before StartTestServer.
server::ServerOptions TestServerOptions(std::vector<std::string> weights = {TinyModel()});
// PolicyServer::Start(options). On an error, records a failure of the current test naming it
// (ADD_FAILURE: the test goes on) and returns null.
std::unique_ptr<server::PolicyServer> StartTestServer(const server::ServerOptions& options);

// The value of one series of `server`'s metrics (its exposition line `series value`, e.g.
// `diffclone_requests_total{code="OK",method="Act"}`), or -1 when the server has no such series.
double MetricValue(server::PolicyServer& server, const std::string& series);
// The series once it reaches `at_least`, or its value after 10 s: a call is counted when gRPC is
// done with it, which may be just after the client has its status.
double MetricReaching(server::PolicyServer& server, const std::string& series, double at_least);

// Polls `condition` every 10 ms until it holds (true) or `limit` has passed (false). For a test
// that waits on what another thread or process does: the limit only stops a hung test, so it is
// generous, and a loaded machine only makes the wait longer.
bool WaitFor(const std::function<bool()>& condition, absl::Duration limit = absl::Seconds(60));

// What a program printed and how it ended.
struct ProgramResult {
  int exit_code = -1;  // Its exit status; -1 if it did not exit normally (killed by a signal).
  std::string output;  // Its standard output and standard error, interleaved as written.
};
// Runs `command` with /bin/sh -c and waits for it. The command's words are the caller's to
// quote.
ProgramResult RunProgram(const std::string& command);

}  // namespace diffclone::testing

#endif  // DIFFCLONE_TESTS_HARNESS_H_
