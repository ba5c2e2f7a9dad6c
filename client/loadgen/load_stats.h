// Per-call results of a load run and the summary ghz prints for them (count, total, average,
// fastest, slowest, rps, histogram, latency distribution, status and error distributions),
// plus what the Policy service reports in each response: batch sizes, the denoising steps it
// used and server timings, and, for requests with a latency budget, how many calls met it.
//
// The maths follows ghz (runner/reporter.go) so numbers compare with a real ghz run:
//  - count, average, rps and the distributions cover every call, failed ones included;
//  - fastest, slowest, the histogram and the percentiles cover the OK calls only;
//  - --skipFirst drops the first N calls to complete, in completion order, from everything;
//  - rps = count / total, total being the wall time of the whole run.
#ifndef DIFFCLONE_CLIENT_LOADGEN_LOAD_STATS_H_
#define DIFFCLONE_CLIENT_LOADGEN_LOAD_STATS_H_

#include <cstddef>
#include <cstdint>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include <grpcpp/support/status.h>

#include "absl/strings/string_view.h"
#include "absl/types/span.h"

namespace diffclone::loadgen {

// What one ActResponse says about how the server computed it.
struct ServerSample {
  uint32_t batch_size = 0;
  // The steps the chunk actually took (the server may shorten a schedule under a deadline).
  uint32_t num_inference_steps = 0;
  double queue_ms = 0;
  double decode_ms = 0;
  double encode_ms = 0;
  double denoise_ms = 0;
  double total_ms = 0;
};

// One call as the client saw it.
struct CallRecord {
  int64_t end_ns = 0;  // When it completed, from the run's start: orders --skipFirst.
  int64_t latency_ns = 0;
  grpc::StatusCode code = grpc::StatusCode::OK;
  std::string error;  // The status message; empty when OK.
  // The call's responses: samples()[first_sample, first_sample + num_samples) of its log.
  size_t first_sample = 0;
  size_t num_samples = 0;
};

// One worker's calls. Each worker appends to its own log without locking; the logs are
// merged by Summarize once the run is over, which keeps the timed path free of contention.
class CallLog {
 public:
  void Reserve(size_t calls, size_t samples_per_call);
  // A response of the call in progress.
  void AddSample(const ServerSample& sample) { samples_.push_back(sample); }
  // A whole call at once: its responses, then EndCall (the open-loop runner's calls end on
  // gRPC's threads, each with its own samples, and are logged under the worker's lock).
  void AddCall(absl::Span<const ServerSample> samples, int64_t end_ns, int64_t latency_ns,
               grpc::StatusCode code, std::string error = {});
  // Closes the call in progress: its samples are those added since the previous EndCall.
  void EndCall(int64_t end_ns, int64_t latency_ns, grpc::StatusCode code, std::string error = {});

  const std::vector<CallRecord>& calls() const { return calls_; }
  const std::vector<ServerSample>& samples() const { return samples_; }

 private:
  std::vector<CallRecord> calls_;
  std::vector<ServerSample> samples_;
  size_t open_first_sample_ = 0;
};

// A histogram bucket as ghz reports it: `mark` is the bucket's upper edge in seconds (ghz's
// JSON keeps it in seconds, unlike its durations), `frequency` the fraction of OK calls.
struct Bucket {
  double mark = 0;
  uint64_t count = 0;
  double frequency = 0;
};

struct Percentile {
  int percentage = 0;
  int64_t latency_ns = 0;
};

// Means over every response received (failed calls' responses included), in milliseconds.
struct ServerTimingsMs {
  uint64_t responses = 0;
  double queue = 0;
  double decode = 0;
  double encode = 0;
  double denoise = 0;
  double total = 0;
};

// One call in ghz's "details": when it completed (from the run's start), its latency, status.
struct CallDetail {
  int64_t end_ns = 0;
  int64_t latency_ns = 0;
  std::string status;  // StatusCodeName
  std::string error;   // ErrorKey; empty when OK
};

// Calls against the requests' latency_budget_ms (--latency_budget_ms), as the client measured
// them: `within` were answered OK in at most the budget; fraction = within / calls, every call
// counted (failed ones, DEADLINE_EXCEEDED refusals included, are never within).
struct BudgetStats {
  int64_t budget_ns = 0;
  uint64_t calls = 0;
  uint64_t within = 0;  // OK and latency <= budget.
  uint64_t late = 0;    // OK but over the budget.
  uint64_t failed = 0;  // Not OK.
  double fraction = 0;  // within / calls; 0 when there were no calls.
};

// Why the run ended, as ghz names it: all calls made, interrupted, or -z elapsed.
enum class EndReason { kNormal, kCancel, kTimeout };
absl::string_view EndReasonName(EndReason reason);  // "normal" | "cancel" | "timeout"

struct LoadReport {
  uint64_t count = 0;
  int64_t total_ns = 0;
  int64_t average_ns = 0;
  int64_t fastest_ns = 0;
  int64_t slowest_ns = 0;
  double rps = 0;
  std::vector<Bucket> histogram;                             // Empty when no call succeeded.
  std::vector<Percentile> latency_distribution;              // Empty when no call succeeded.
  std::map<std::string, uint64_t> status_code_distribution;  // StatusCodeName -> calls.
  std::map<std::string, uint64_t> error_distribution;        // ErrorKey -> calls.
  std::map<uint32_t, uint64_t> batch_size_distribution;      // batch_size -> responses.
  // num_inference_steps -> responses.
  std::map<uint32_t, uint64_t> inference_steps_distribution;
  std::optional<BudgetStats> budget;  // Set when Summarize was given a budget.
  ServerTimingsMs server_timings;
  std::vector<CallDetail> details;  // In completion order; the first kMaxDetails only.
};

// The percentages ghz reports.
inline constexpr int kPercentages[] = {10, 25, 50, 75, 90, 95, 99};
// ghz's histogram: 10 equal steps from fastest, plus a last bucket ending at slowest.
inline constexpr int kHistogramBuckets = 11;
// ghz keeps at most this many calls' details (and so bounds its report's size).
inline constexpr size_t kMaxDetails = 1000000;

// Merges the logs; total_ns is the run's wall time (from its start to the last completion).
// budget_ns > 0: also count the calls answered OK within it (LoadReport::budget).
LoadReport Summarize(absl::Span<const CallLog> logs, int64_t total_ns, uint64_t skip_first,
                     int64_t budget_ns = 0);

// Nearest-rank percentiles: p% is the smallest latency with at least p% of the values at or
// below it, i.e. sorted[ceil(p * n / 100) - 1]. ghz means the same but computes the rank in
// floating point, so it can land one rank higher when p * n / 100 is a whole number that
// floats cannot represent; this computes it exactly. `sorted_ns` ascending, may be empty.
std::vector<Percentile> LatencyDistribution(absl::Span<const int64_t> sorted_ns);

// ghz's histogram of ascending latencies: bucket i ends at fastest + i * (slowest - fastest)
// / 10 (the last one at slowest) and counts the values above the previous bucket's end, so
// the first bucket holds the values equal to fastest. Counts sum to sorted_ns.size().
std::vector<Bucket> Histogram(absl::Span<const int64_t> sorted_ns);

// The code's name as ghz prints it (Go's codes.Code.String()): "OK", "Canceled",
// "InvalidArgument", "DeadlineExceeded", "ResourceExhausted", "Unavailable", ...
std::string StatusCodeName(grpc::StatusCode code);

// ghz keys errorDistribution by the Go error text: "rpc error: code = <name> desc = <message>".
std::string ErrorKey(grpc::StatusCode code, absl::string_view message);

}  // namespace diffclone::loadgen

#endif  // DIFFCLONE_CLIENT_LOADGEN_LOAD_STATS_H_
