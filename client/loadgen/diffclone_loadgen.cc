// diffclone_loadgen: a ghz-compatible load generator for the diffclone.v1.Policy service.
#include <signal.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <fstream>
#include <iostream>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <google/protobuf/util/json_util.h>
#include <grpcpp/client_context.h>
#include <nlohmann/json.hpp>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "absl/time/time.h"
#include "client/connection.h"
#include "client/connection_flags.h"
#include "client/loadgen/flag_check.h"
#include "client/loadgen/ghz_report.h"
#include "client/loadgen/load_runner.h"
#include "client/loadgen/request_builder.h"
#include "client/tls.h"
#include "common/file.h"
#include "common/status_macros.h"
#include "diffclone/v1/policy.grpc.pb.h"

ABSL_FLAG(std::string, target, "",
          "Server address, HOST:PORT (any gRPC target). Required; a single positional "
          "HOST:PORT, as ghz takes it, works too. Plaintext (ghz's --insecure) unless a --tls* "
          "flag is given (ghz's --cacert, --cert, --key, --cname).");
ABSL_FLAG(std::string, call, "Act",
          "Act or Control; ghz's full names diffclone.v1.Policy.Act / "
          "diffclone.v1.Policy.Control (also with '/') are accepted.");
ABSL_FLAG(int, c, 50,
          "Concurrency: workers, each making calls back to back (as ghz's -c); with --arrival "
          "poisson, clients, each asking on its own clock.");
ABSL_FLAG(int64_t, n, 200,
          "Total calls to make, over all workers (as ghz's -n). Ignored with -z. With --arrival "
          "poisson, client i makes n / c of them (one more for i < n mod c).");
ABSL_FLAG(absl::Duration, z, absl::ZeroDuration(),
          "Duration, e.g. 10s or 2m: make calls for this long instead of -n. No call starts "
          "after it; calls in flight finish and count (ghz's --duration-stop=wait).");
ABSL_FLAG(double, rps, 0,
          "--arrival closed: global limit on call starts per second over all workers (0: "
          "none); calls follow a fixed schedule, and when all workers are busy late calls start "
          "as soon as one frees. --arrival poisson: each client's mean calls per second "
          "(required, > 0; the offered load is c * rps).");
ABSL_FLAG(std::string, arrival, "closed",
          "closed: each worker makes its next call when the previous one is answered (ghz's "
          "model; --rps paces the starts), latency timed from the actual start. poisson (Act "
          "only): open loop, each client sends at exponentially spaced times of mean 1/--rps "
          "whether or not earlier calls were answered, latency timed from the scheduled time.");
ABSL_FLAG(uint64_t, arrival_seed, 1,
          "--arrival poisson: seed of the clients' schedules (client i draws stream i of it); "
          "the same seed, rate and -c give the same send times.");
ABSL_FLAG(int, max_in_flight, diffclone::loadgen::kDefaultMaxInFlight,
          "--arrival poisson: most calls one client may have outstanding, 1..4096. A call due "
          "beyond it is not sent and counts as ResourceExhausted (its error names "
          "--max_in_flight).");
ABSL_FLAG(std::optional<absl::Duration>, t, std::nullopt,
          "Per-call timeout, as ghz's -t: 20s when neither -t nor --timeout is given; 0: none.");
ABSL_FLAG(std::optional<absl::Duration>, timeout, std::nullopt, "Same as -t.");
ABSL_FLAG(absl::Duration, connect_timeout, absl::Seconds(10),
          "How long to wait for the connections before giving up (exit status 1).");
ABSL_FLAG(int64_t, skipFirst, 0,
          "Leave the first N calls to complete out of the report (warm-up), as ghz's "
          "--skipFirst.");
ABSL_FLAG(int, connections, 1,
          "TCP connections (channels), 1..-c; worker i uses connection i mod N.");
ABSL_FLAG(int64_t, stream_call_count, 0,
          "Control only: calls made on one stream before the worker closes it and opens a new "
          "one (0: one stream per worker for the whole run).");
ABSL_FLAG(std::string, model, "", "Model name (default: the server's default model).");
ABSL_FLAG(std::string, image, "",
          "JPEG or PNG file sent as the observation's image bytes on every call (decoded by "
          "the server). Without it, a zero image embedding is sent.");
ABSL_FLAG(std::string, joints, "",
          "Joint positions in radians, comma-separated, joint_dim values (default: zeros).");
ABSL_FLAG(bool, embedding_zeros, false,
          "Send a zero image embedding (embedding_dim zeros): the default without --image; "
          "excludes --image.");
ABSL_FLAG(int, steps, 0, "Denoising steps (0: the model's default).");
ABSL_FLAG(std::string, scheduler, "", "ddpm or ddim (default: the model's).");
ABSL_FLAG(int, samples, 1,
          "Action chunks per observation (num_samples): each call reads them all.");
ABSL_FLAG(std::optional<uint64_t>, seed, std::nullopt,
          "Noise seed sent with every call (unset: the server draws one per request).");
ABSL_FLAG(int, min_steps, 0,
          "min_inference_steps: the fewest denoising steps a request accepts when the server "
          "shortens its schedule to meet a deadline (0: never shortened; at most the "
          "request's steps).");
ABSL_FLAG(int, latency_budget_ms, 0,
          "latency_budget_ms: how long after the server receives it a chunk is still useful "
          "(0: the gRPC deadline only). When set, the report counts the calls answered OK "
          "within it, as the client timed them (withinBudget).");
ABSL_FLAG(int, priority, 0, "priority: queue order, 0..9, higher served first.");
ABSL_FLAG(int, queue_timeout_ms, 0,
          "queue_timeout_ms: the longest a request may wait to start before the server refuses "
          "it with DEADLINE_EXCEEDED (0: no limit but its deadline).");
ABSL_FLAG(std::string, format, "text",
          "text (ghz's summary), json (ghz's JSON report) or pretty (the same, indented).");
ABSL_FLAG(std::string, output, "", "Write the report to this file instead of stdout.");

namespace {

namespace lg = diffclone::loadgen;
namespace v1 = diffclone::v1;

constexpr int kExitUnreachable = 1;
constexpr int kExitUsage = 2;

constexpr char kUsage[] = R"(ghz-compatible load generator for the diffclone.v1.Policy service.

  diffclone_loadgen --target HOST:PORT [--call Act|Control] [-c 50] [-n 200 | -z 10s]
                    [--rps R] [--arrival closed|poisson] [-t 20s]
                    [--image FILE | --embedding_zeros] [--format json]
                    [--min_steps N] [--latency_budget_ms MS] [--priority 0..9]
                    [--queue_timeout_ms MS]
                    [--tls_ca CA.pem [--tls_cert C.pem --tls_key K.pem]] [--token_file F]

What a call is (the unit that -n counts, --rps paces and the latencies measure):
  Act      one Act RPC: the observation sent, all --samples action chunks received, the
           final status read. Same as a ghz call of diffclone.v1.Policy.Act, except that an
           OK status with a chunk count other than --samples counts as Unknown.
  Control  one observation -> chunks round trip on the worker's long-lived Control stream:
           the request written, its --samples responses read. This is the latency a robot
           sees in closed loop, not the whole-stream time ghz reports for a bidi RPC. Each
           worker keeps one stream for the run (--stream_call_count N: reopens it after N
           calls). Opening a stream counts in the first call on it; closing is not timed.
           A failed call ends its stream and the next call opens a new one. -t bounds each
           call; a call over it is cancelled (with its stream) and counts as DeadlineExceeded.
           A response for another request than the one in flight counts as Internal, a stream
           the server ends before all chunks arrive as Unknown.

How calls start (--arrival):
  closed   (default) ghz's model: -c workers, each making its next call once the previous one
           is answered; --rps R holds all workers to one schedule of R starts per second. A
           call is timed from when it starts, so a slow server lowers the offered load.
  poisson  open loop, Act only: -c clients (robots), each asking on its own clock, R = --rps
           calls per second per client with exponential gaps (seeded: --arrival_seed), each
           call sent at its scheduled time whether or not earlier ones were answered. A call
           is timed (and -t counted) from its scheduled time, so waiting in the client counts
           (no coordinated omission). Up to --max_in_flight calls per client are outstanding;
           one due beyond that is not sent and counts as ResourceExhausted.

The request: the model's shape comes from GetModelInfo; joints default to zeros and, without
--image, the observation is a zero image embedding. The same request is sent on every call,
with --min_steps, --latency_budget_ms, --priority and --queue_timeout_ms as ActRequest's
min_inference_steps, latency_budget_ms, priority and queue_timeout_ms (the server's step-level
batching honours them; a request late even at --min_steps is refused as DeadlineExceeded).

The report follows ghz: count, average, rps and the status/error distributions include failed
calls; fastest, slowest, the histogram and the percentiles (nearest rank, over OK calls) do
not. rps = count / total, total being the run's wall time. --format json writes ghz's JSON
(durations in ns, histogram marks in s) plus batchSizeDistribution (responses by the server
batch size that computed them), inferenceStepsDistribution (responses by the denoising steps
the server says it used: fewer than asked where a deadline shortened the schedule),
serverTimingsMs (mean queue/decode/encode/denoise/total) and, with --latency_budget_ms,
withinBudget {budgetMs, fraction, within, late, failed, calls}: the fraction of all calls
answered OK within the budget, as the client timed them.

Exit status: 0 when the run completed (failed calls are in the report), 1 when the server
could not be reached (no connection, or GetModelInfo failed) or the report could not be
written, 2 on bad usage (flags, or a request the model cannot take).)";

std::atomic<bool> g_cancel{false};

void OnSigint(int) { g_cancel.store(true); }

void InstallSigintHandler() {
  struct sigaction action = {};
  action.sa_handler = OnSigint;
  sigemptyset(&action.sa_mask);
  // A second Ctrl-C kills the process, for when the calls in flight take too long.
  action.sa_flags = SA_RESETHAND;
  sigaction(SIGINT, &action, nullptr);
}

int UsageError(absl::string_view message) {
  std::cerr << "diffclone_loadgen: " << message << "\n";
  return kExitUsage;
}

int Unreachable(absl::string_view message) {
  std::cerr << "diffclone_loadgen: " << message << "\n";
  return kExitUnreachable;
}

// What the command line asked for, checked.
struct Settings {
  std::string target;
  lg::LoadOptions load;
  int connections = 1;
  std::string load_balancing;
  std::string token_file;
  diffclone::client::ClientTlsOptions tls;
  grpc::ChannelArguments channel_args;  // Load balancing and the TLS name, for MakeChannels.
  lg::RequestSpec request;
  std::string image_path;
  std::string format;
  std::string output;
};

absl::StatusOr<Settings> SettingsFromFlags(const std::vector<char*>& positional) {
  Settings s;
  s.target = absl::GetFlag(FLAGS_target);
  if (positional.size() > 2) {
    return absl::InvalidArgumentError("expected at most one positional argument (HOST:PORT)");
  }
  if (positional.size() == 2) {
    if (!s.target.empty()) {
      return absl::InvalidArgumentError("give the server either as --target or as HOST:PORT");
    }
    s.target = positional[1];
  }
  if (s.target.empty()) return absl::InvalidArgumentError("--target HOST:PORT is required");

  DC_ASSIGN_OR_RETURN(lg::CallKind call, lg::ParseCallKind(absl::GetFlag(FLAGS_call)));
  lg::LoadOptions& o = s.load;
  o.call = call;

  o.concurrency = absl::GetFlag(FLAGS_c);
  if (o.concurrency < 1) return absl::InvalidArgumentError("-c must be at least 1");
  o.duration = absl::GetFlag(FLAGS_z);
  if (o.duration < absl::ZeroDuration()) {
    return absl::InvalidArgumentError("-z must not be negative");
  }
  const int64_t n = absl::GetFlag(FLAGS_n);
  if (o.duration == absl::ZeroDuration() && n < 1) {
    return absl::InvalidArgumentError("-n must be at least 1");
  }
  o.total = n < 0 ? 0 : static_cast<uint64_t>(n);
  o.rps = absl::GetFlag(FLAGS_rps);
  if (!(o.rps >= 0) || !std::isfinite(o.rps)) {
    return absl::InvalidArgumentError("--rps must be a finite number >= 0");
  }
  DC_ASSIGN_OR_RETURN(o.arrival, lg::ParseArrival(absl::GetFlag(FLAGS_arrival)));
  o.arrival_seed = absl::GetFlag(FLAGS_arrival_seed);
  o.max_in_flight = absl::GetFlag(FLAGS_max_in_flight);
  if (o.max_in_flight < 1 || o.max_in_flight > 4096) {
    return absl::InvalidArgumentError("--max_in_flight must be between 1 and 4096");
  }
  if (o.arrival == lg::Arrival::kPoisson) {
    if (o.call != lg::CallKind::kAct) {
      return absl::InvalidArgumentError(
          "--arrival poisson applies to --call Act only (a Control stream carries one request "
          "at a time)");
    }
    if (!(o.rps > 0)) {
      return absl::InvalidArgumentError(
          "--arrival poisson needs --rps R > 0: each client's mean calls per second");
    }
  }

  const std::optional<absl::Duration> t = absl::GetFlag(FLAGS_t);
  const std::optional<absl::Duration> timeout = absl::GetFlag(FLAGS_timeout);
  if (t && timeout && *t != *timeout) {
    return absl::InvalidArgumentError("-t and --timeout are the same flag; give one");
  }
  o.timeout = t ? *t : timeout ? *timeout : absl::Seconds(20);
  if (o.timeout < absl::ZeroDuration()) {
    return absl::InvalidArgumentError("-t must not be negative");
  }
  o.connect_timeout = absl::GetFlag(FLAGS_connect_timeout);
  if (o.connect_timeout <= absl::ZeroDuration()) {
    return absl::InvalidArgumentError("--connect_timeout must be positive");
  }

  const int64_t skip = absl::GetFlag(FLAGS_skipFirst);
  if (skip < 0) return absl::InvalidArgumentError("--skipFirst must not be negative");
  if (o.duration == absl::ZeroDuration() && skip >= n) {
    return absl::InvalidArgumentError("--skipFirst must be less than -n");
  }
  o.skip_first = static_cast<uint64_t>(skip);

  s.connections = absl::GetFlag(FLAGS_connections);
  if (s.connections < 1 || s.connections > o.concurrency) {
    return absl::InvalidArgumentError("--connections must be between 1 and -c");
  }
  const int64_t per_stream = absl::GetFlag(FLAGS_stream_call_count);
  if (per_stream < 0) return absl::InvalidArgumentError("--stream_call_count must not be negative");
  if (per_stream > 0 && o.call != lg::CallKind::kControl) {
    return absl::InvalidArgumentError("--stream_call_count applies to --call Control only");
  }
  o.stream_call_count = static_cast<uint64_t>(per_stream);

  s.load_balancing = diffclone::client::LoadBalancingFromFlags();
  DC_RETURN_IF_ERROR(diffclone::client::ApplyLoadBalancing(s.load_balancing, &s.channel_args));
  s.tls = diffclone::client::TlsOptionsFromFlags();
  diffclone::client::ApplyTlsChannelArguments(s.tls, &s.channel_args);
  s.token_file = diffclone::client::TokenFileFromFlags();
  if (!s.token_file.empty()) {
    DC_ASSIGN_OR_RETURN(o.bearer_token, diffclone::client::ReadBearerTokenFile(s.token_file));
  }

  lg::RequestSpec& r = s.request;
  r.model = absl::GetFlag(FLAGS_model);
  s.image_path = absl::GetFlag(FLAGS_image);
  r.embedding_zeros = absl::GetFlag(FLAGS_embedding_zeros);
  if (!s.image_path.empty() && r.embedding_zeros) {
    return absl::InvalidArgumentError("--image and --embedding_zeros exclude each other");
  }
  if (!s.image_path.empty()) {
    absl::StatusOr<std::string> bytes = diffclone::ReadWholeFile(s.image_path);
    // A flag's error whatever the reason, so the exit code says "bad flags".
    if (!bytes.ok())
      return absl::InvalidArgumentError(absl::StrCat("--image: ", bytes.status().message()));
    if (!lg::IsJpegOrPng(*bytes)) {
      return absl::InvalidArgumentError(
          absl::StrCat("--image: ", s.image_path, " is not a JPEG or PNG file"));
    }
    r.image = *std::move(bytes);
  }
  if (const std::string joints = absl::GetFlag(FLAGS_joints); !joints.empty()) {
    DC_ASSIGN_OR_RETURN(r.joints, lg::ParseJoints(joints));
  }
  const int steps = absl::GetFlag(FLAGS_steps);
  if (steps < 0) return absl::InvalidArgumentError("--steps must not be negative");
  r.num_inference_steps = static_cast<uint32_t>(steps);
  DC_ASSIGN_OR_RETURN(r.scheduler, lg::ParseScheduler(absl::GetFlag(FLAGS_scheduler)));
  const int samples = absl::GetFlag(FLAGS_samples);
  if (samples < 1) return absl::InvalidArgumentError("--samples must be at least 1");
  r.num_samples = static_cast<uint32_t>(samples);
  r.seed = absl::GetFlag(FLAGS_seed);
  // Non-negative ints, so they fit the request's uint32 fields (--min_steps against the
  // request's steps is checked with the model's default, in BuildActRequest).
  const auto non_negative = [](absl::string_view flag, int value, uint32_t* out) -> absl::Status {
    if (value < 0) return absl::InvalidArgumentError(absl::StrCat(flag, " must not be negative"));
    *out = static_cast<uint32_t>(value);
    return absl::OkStatus();
  };
  DC_RETURN_IF_ERROR(
      non_negative("--min_steps", absl::GetFlag(FLAGS_min_steps), &r.min_inference_steps));
  DC_RETURN_IF_ERROR(non_negative("--latency_budget_ms", absl::GetFlag(FLAGS_latency_budget_ms),
                                  &r.latency_budget_ms));
  DC_RETURN_IF_ERROR(non_negative("--queue_timeout_ms", absl::GetFlag(FLAGS_queue_timeout_ms),
                                  &r.queue_timeout_ms));
  const int priority = absl::GetFlag(FLAGS_priority);
  if (priority < 0 || priority > static_cast<int>(lg::kMaxPriority)) {
    return absl::InvalidArgumentError(
        absl::StrCat("--priority must be between 0 and ", lg::kMaxPriority));
  }
  r.priority = static_cast<uint32_t>(priority);

  s.format = absl::GetFlag(FLAGS_format);
  if (s.format == "summary") s.format = "text";
  if (s.format != "text" && s.format != "json" && s.format != "pretty") {
    return absl::InvalidArgumentError("--format must be text, json or pretty");
  }
  s.output = absl::GetFlag(FLAGS_output);
  return s;
}

// ghz's "options" object, with ghz's key names, plus what only this tool has.
nlohmann::ordered_json OptionsJson(const Settings& s) {
  const lg::LoadOptions& o = s.load;
  nlohmann::ordered_json j;
  j["call"] = std::string(lg::CallName(o.call));
  j["host"] = s.target;
  j["insecure"] = !s.tls.enabled();
  // ghz's names for the TLS files (paths only, as ghz reports them).
  if (!s.tls.ca_file.empty()) j["cacert"] = s.tls.ca_file;
  if (!s.tls.cert_file.empty()) j["cert"] = s.tls.cert_file;
  if (!s.tls.key_file.empty()) j["key"] = s.tls.key_file;
  if (!s.tls.server_name.empty()) j["cname"] = s.tls.server_name;
  if (o.arrival == lg::Arrival::kPoisson) {
    // Not ghz's "rps" (a global rate): each client's.
    j["arrival"] = std::string(lg::ArrivalName(o.arrival));
    j["rps-per-client"] = o.rps;
    j["arrival-seed"] = o.arrival_seed;
    j["max-in-flight"] = o.max_in_flight;
  } else if (o.rps > 0) {
    j["rps"] = o.rps;
  }
  j["concurrency"] = o.concurrency;
  if (o.duration == absl::ZeroDuration()) j["total"] = o.total;
  j["connections"] = s.connections;
  if (!s.load_balancing.empty()) j["load-balancing"] = s.load_balancing;
  if (!s.token_file.empty()) j["token-file"] = s.token_file;  // The path, never the token.
  if (o.duration > absl::ZeroDuration()) j["duration"] = absl::ToInt64Nanoseconds(o.duration);
  j["timeout"] = absl::ToInt64Nanoseconds(o.timeout);
  j["dial-timeout"] = absl::ToInt64Nanoseconds(o.connect_timeout);
  if (o.skip_first > 0) j["skipFirst"] = o.skip_first;
  if (o.stream_call_count > 0) j["stream-call-count"] = o.stream_call_count;
  // The request as ghz would show its -d data, less the bulk: the image is named by its file
  // and the (zero) embedding by its length.
  v1::ActRequest shown = o.request;
  shown.mutable_observation()->clear_image();
  shown.mutable_observation()->clear_embedding();
  std::string data;
  if (google::protobuf::util::MessageToJsonString(shown, &data).ok()) {
    j["data"] = nlohmann::ordered_json::parse(data, nullptr, false);
  }
  if (!s.image_path.empty()) {
    j["image-file"] = s.image_path;
    j["image-bytes"] = o.request.observation().image().size();
  } else {
    j["zero-embedding"] = o.request.observation().embedding_size();
  }
  j["binary"] = false;
  j["CPUs"] = std::thread::hardware_concurrency();
  return j;
}

int Run(int argc, char** argv) {
  absl::SetProgramUsageMessage(kUsage);
  if (lg::WantsHelp(argc, argv)) {
    std::cout << lg::HelpText(kUsage, {"diffclone_loadgen.cc", "client/connection_flags.cc"});
    return 0;
  }
  if (absl::Status s = lg::CheckCommandLine(argc, argv); !s.ok()) return UsageError(s.message());
  const std::vector<char*> positional = absl::ParseCommandLine(argc, argv);
  absl::StatusOr<Settings> settings = SettingsFromFlags(positional);
  if (!settings.ok()) return UsageError(settings.status().message());
  Settings& s = *settings;

  // Read and checked before the run, like --image: a bad certificate is a usage error.
  absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> credentials =
      diffclone::client::MakeChannelCredentials(s.tls);
  if (!credentials.ok()) return UsageError(credentials.status().message());
  // Opened before the run so a bad path does not cost a whole run.
  std::ofstream file;
  if (!s.output.empty()) {
    file.open(s.output, std::ios::binary | std::ios::trunc);
    if (!file) return UsageError(absl::StrCat("--output: cannot write ", s.output));
  }

  std::vector<std::shared_ptr<grpc::Channel>> channels =
      lg::MakeChannels(s.target, s.connections, *credentials, s.channel_args);
  const auto connect_deadline =
      std::chrono::system_clock::now() + absl::ToChronoNanoseconds(s.load.connect_timeout);
  for (const auto& channel : channels) {
    if (!channel->WaitForConnected(connect_deadline)) {
      return Unreachable(absl::StrCat("cannot connect to ", s.target, " within ",
                                      absl::FormatDuration(s.load.connect_timeout)));
    }
  }

  v1::ModelInfo info;
  {
    std::unique_ptr<v1::Policy::Stub> stub = v1::Policy::NewStub(channels[0]);
    grpc::ClientContext context;
    context.set_deadline(connect_deadline + std::chrono::seconds(10));
    if (!s.load.bearer_token.empty()) {
      context.AddMetadata(diffclone::client::kAuthorizationMetadata,
                          diffclone::client::BearerAuthorization(s.load.bearer_token));
    }
    v1::GetModelInfoRequest request;
    request.set_model(s.request.model);
    const grpc::Status status = stub->GetModelInfo(&context, request, &info);
    if (status.error_code() == grpc::StatusCode::NOT_FOUND ||
        status.error_code() == grpc::StatusCode::INVALID_ARGUMENT) {
      return UsageError(absl::StrCat("--model: ", status.error_message()));
    }
    if (!status.ok()) {
      return Unreachable(absl::StrCat("GetModelInfo on ", s.target, " failed: ",
                                      lg::ErrorKey(status.error_code(), status.error_message())));
    }
  }
  absl::StatusOr<v1::ActRequest> request = lg::BuildActRequest(s.request, info);
  if (!request.ok()) return UsageError(request.status().message());
  s.load.request = *std::move(request);

  InstallSigintHandler();
  s.load.cancel = &g_cancel;
  absl::StatusOr<lg::LoadResult> result = lg::RunLoad(s.load, channels);
  if (!result.ok()) {
    if (absl::IsInvalidArgument(result.status())) return UsageError(result.status().message());
    return Unreachable(result.status().message());
  }

  std::ostream& out = s.output.empty() ? std::cout : file;
  if (s.format == "text") {
    out << lg::FormatGhzSummary(result->report);
  } else {
    lg::RunInfo run;
    run.start = result->start;
    run.date = result->end;
    run.end_reason = result->end_reason;
    run.options = OptionsJson(s);
    lg::WriteGhzJson(result->report, run, s.format == "pretty", out);
  }
  out.flush();
  if (!out) {
    std::cerr << "diffclone_loadgen: writing the report failed\n";
    return kExitUnreachable;
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) { return Run(argc, argv); }
