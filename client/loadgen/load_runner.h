// Runs a load test against the Policy service and returns its statistics: the engine behind
// diffclone_loadgen, callable in-process (a test can point it at a real server):
//
//   LoadOptions options;
//   options.call = CallKind::kControl;
//   options.request = *BuildActRequest(spec, model_info);
//   options.concurrency = 4;
//   options.total = 100;
//   absl::StatusOr<LoadResult> result = RunLoad(options, grpc::CreateChannel(...));
//
// What a "call" is:
//  - Act: one Act RPC, from starting it to its final status, all num_samples chunks read.
//    An OK status with fewer or more chunks than num_samples counts as Unknown.
//  - Control: one observation -> chunks round trip on the worker's long-lived Control stream
//    (write the request, read its num_samples responses), as a robot experiences it. Each
//    worker keeps one stream open for the run; with stream_call_count N it closes it after
//    N calls and opens a new one. Opening a stream is timed as part of the first call on it;
//    closing one is not timed. A failed call ends its stream and the next call opens another.
//
// How calls start (Arrival):
//  - kClosed (the default, ghz's model): -c workers each make calls back to back (the sync
//    API, one thread per worker), optionally held to a global schedule of `rps` starts per
//    second (pacer.h). A call is timed from when it actually starts, so a slow server slows
//    the offered load instead of showing in the latencies.
//  - kPoisson (open loop, Act only): each of the -c workers is a client asking on its own
//    clock, a Poisson process of `rps` calls per second per client (arrivals.h, seeded by
//    arrival_seed and the worker's index), each call sent at its scheduled time whether or
//    not earlier ones were answered (the callback API, up to max_in_flight outstanding per
//    client; a call due beyond that is not sent and counts as ResourceExhausted with a
//    message saying so). Calls are timed from their scheduled time, so time spent waiting in
//    the client counts (no coordinated omission), and the per-call timeout runs from it too.
//    With `total`, worker i makes total / c calls (one more for i < total % c).
// Workers are spread round-robin over the channels. Calls are timed with steady_clock and
// recorded in per-worker logs, merged after the run, so the closed-loop timed path takes no
// lock (an open-loop client's calls end on gRPC's threads and log under the client's lock).
#ifndef DIFFCLONE_CLIENT_LOADGEN_LOAD_RUNNER_H_
#define DIFFCLONE_CLIENT_LOADGEN_LOAD_RUNNER_H_

#include <atomic>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <grpcpp/channel.h>
#include <grpcpp/security/credentials.h>
#include <grpcpp/support/channel_arguments.h>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/time/time.h"
#include "absl/types/span.h"
#include "client/loadgen/load_stats.h"
#include "diffclone/v1/policy.pb.h"

namespace diffclone::loadgen {

enum class CallKind { kAct, kControl };
enum class Arrival { kClosed, kPoisson };

// "diffclone.v1.Policy.Act" / "diffclone.v1.Policy.Control", the names ghz's --call takes.
absl::string_view CallName(CallKind kind);
// "Act", "Control", or ghz's "diffclone.v1.Policy.Act" / "diffclone.v1.Policy/Act" forms.
absl::StatusOr<CallKind> ParseCallKind(absl::string_view text);
// "closed" / "poisson", as --arrival takes them.
absl::string_view ArrivalName(Arrival arrival);
absl::StatusOr<Arrival> ParseArrival(absl::string_view text);

// The most calls one open-loop client may have outstanding, the default of max_in_flight.
inline constexpr int kDefaultMaxInFlight = 64;

struct LoadOptions {
  CallKind call = CallKind::kAct;
  v1::ActRequest request;  // Sent unchanged on every call; num_samples 0 means 1.

  int concurrency = 50;  // Workers.
  uint64_t total = 200;  // Calls to make in all; ignored when duration > 0.
  // > 0: make calls for this long instead of `total`. No call starts after it; the calls in
  // flight then finish and count (ghz's --duration-stop=wait).
  absl::Duration duration = absl::ZeroDuration();
  Arrival arrival = Arrival::kClosed;
  // kClosed: global limit on call starts per second (see pacer.h); 0: none.
  // kPoisson: each worker's mean rate of calls per second; must be > 0.
  double rps = 0;
  uint64_t arrival_seed = 1;                   // kPoisson: the schedules' seed.
  int max_in_flight = kDefaultMaxInFlight;     // kPoisson: outstanding calls per worker, >= 1.
  absl::Duration timeout = absl::Seconds(20);  // Per call; zero: none.
  uint64_t skip_first = 0;         // Leave the first N calls to complete out of the report.
  uint64_t stream_call_count = 0;  // Control: calls per stream before it is reopened; 0: never.
  // How long to wait for every channel to connect before the run (and fail if one does not).
  absl::Duration connect_timeout = absl::Seconds(10);
  // Sent as "authorization: Bearer TOKEN" with every call when set (a server with
  // --auth_tokens).
  std::string bearer_token;
  // When set to true (e.g. from a SIGINT handler), no further call starts; the run ends once
  // the calls in flight finish, with EndReason::kCancel. Must outlive RunLoad.
  const std::atomic<bool>* cancel = nullptr;
};

struct LoadResult {
  LoadReport report;
  EndReason end_reason = EndReason::kNormal;
  absl::Time start;  // Wall clock when the first call was allowed to start.
  absl::Time end;    // Wall clock when the run was over.
};

// Checks the options on their own (InvalidArgument naming the faulty field).
absl::Status ValidateLoadOptions(const LoadOptions& options);

// Waits for the channels to connect, runs the calls, and summarizes them. Failed calls are
// counted in the report by status, never returned as errors; errors are InvalidArgument
// (options, no channels) and Unavailable (a channel did not connect within connect_timeout).
// Worker i uses channels[i % channels.size()].
absl::StatusOr<LoadResult> RunLoad(const LoadOptions& options,
                                   absl::Span<const std::shared_ptr<grpc::Channel>> channels);
absl::StatusOr<LoadResult> RunLoad(const LoadOptions& options,
                                   std::shared_ptr<grpc::Channel> channel);

// `count` channels to `target`, each with its own connection (gRPC would otherwise share one
// subchannel, hence one TCP connection, between channels with equal arguments), with
// `credentials` (plaintext by default; client/tls.h makes TLS ones) and `args` (say, the
// load-balancing policy and the TLS name override, set by the caller).
std::vector<std::shared_ptr<grpc::Channel>> MakeChannels(
    const std::string& target, int count,
    std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::InsecureChannelCredentials(),
    const grpc::ChannelArguments& args = grpc::ChannelArguments());

}  // namespace diffclone::loadgen

#endif  // DIFFCLONE_CLIENT_LOADGEN_LOAD_RUNNER_H_
