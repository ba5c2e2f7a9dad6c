#include "client/loadgen/load_stats.h"

#include <algorithm>
#include <utility>

#include "absl/strings/str_cat.h"

namespace diffclone::loadgen {

void CallLog::Reserve(size_t calls, size_t samples_per_call) {
  calls_.reserve(calls);
  samples_.reserve(calls * samples_per_call);
}

void CallLog::EndCall(int64_t end_ns, int64_t latency_ns, grpc::StatusCode code,
                      std::string error) {
  CallRecord& call = calls_.emplace_back();
  call.end_ns = end_ns;
  call.latency_ns = latency_ns;
  call.code = code;
  call.error = std::move(error);
  call.first_sample = open_first_sample_;
  call.num_samples = samples_.size() - open_first_sample_;
  open_first_sample_ = samples_.size();
}

void CallLog::AddCall(absl::Span<const ServerSample> samples, int64_t end_ns, int64_t latency_ns,
                      grpc::StatusCode code, std::string error) {
  samples_.insert(samples_.end(), samples.begin(), samples.end());
  EndCall(end_ns, latency_ns, code, std::move(error));
}

std::vector<Percentile> LatencyDistribution(absl::Span<const int64_t> sorted_ns) {
  std::vector<Percentile> out;
  if (sorted_ns.empty()) return out;
  const uint64_t n = sorted_ns.size();
  for (int p : kPercentages) {
    const uint64_t rank = std::max<uint64_t>(1, (p * n + 99) / 100);  // ceil(p * n / 100)
    out.push_back({p, sorted_ns[rank - 1]});
  }
  return out;
}

std::vector<Bucket> Histogram(absl::Span<const int64_t> sorted_ns) {
  std::vector<Bucket> out;
  if (sorted_ns.empty()) return out;
  const double fastest = static_cast<double>(sorted_ns.front());
  const double slowest = static_cast<double>(sorted_ns.back());
  const double step = (slowest - fastest) / (kHistogramBuckets - 1);
  std::vector<double> marks_ns(kHistogramBuckets);
  for (int i = 0; i + 1 < kHistogramBuckets; ++i) marks_ns[i] = fastest + step * i;
  // The last edge is slowest itself, not fastest + 10 steps, so rounding cannot drop a value.
  marks_ns.back() = slowest;

  std::vector<uint64_t> counts(kHistogramBuckets, 0);
  size_t bucket = 0;
  for (int64_t v : sorted_ns) {
    while (static_cast<double>(v) > marks_ns[bucket] && bucket + 1 < marks_ns.size()) ++bucket;
    ++counts[bucket];
  }
  const double n = static_cast<double>(sorted_ns.size());
  for (int i = 0; i < kHistogramBuckets; ++i) {
    out.push_back({marks_ns[i] / 1e9, counts[i], static_cast<double>(counts[i]) / n});
  }
  return out;
}

LoadReport Summarize(absl::Span<const CallLog> logs, int64_t total_ns, uint64_t skip_first,
                     int64_t budget_ns) {
  struct Ref {
    const CallLog* log;
    const CallRecord* call;
  };
  std::vector<Ref> calls;
  size_t n = 0;
  for (const CallLog& log : logs) n += log.calls().size();
  calls.reserve(n);
  for (const CallLog& log : logs) {
    for (const CallRecord& call : log.calls()) calls.push_back({&log, &call});
  }
  // Workers' logs interleave in time: --skipFirst and the details go by completion overall.
  std::stable_sort(calls.begin(), calls.end(),
                   [](const Ref& a, const Ref& b) { return a.call->end_ns < b.call->end_ns; });
  calls.erase(calls.begin(), calls.begin() + std::min<uint64_t>(skip_first, calls.size()));

  LoadReport report;
  report.count = calls.size();
  report.total_ns = total_ns;
  if (total_ns > 0) report.rps = static_cast<double>(report.count) / (total_ns / 1e9);

  std::vector<int64_t> ok_ns;
  ok_ns.reserve(calls.size());
  long double latency_sum = 0;
  long double queue = 0, decode = 0, encode = 0, denoise = 0, server_total = 0;
  report.details.reserve(std::min(calls.size(), kMaxDetails));
  BudgetStats budget;
  budget.budget_ns = budget_ns;
  for (const Ref& ref : calls) {
    const CallRecord& call = *ref.call;
    latency_sum += call.latency_ns;
    std::string status = StatusCodeName(call.code);
    std::string error;
    ++report.status_code_distribution[status];
    ++budget.calls;
    if (call.code == grpc::StatusCode::OK) {
      ok_ns.push_back(call.latency_ns);
      ++(call.latency_ns <= budget_ns ? budget.within : budget.late);
    } else {
      ++budget.failed;
      error = ErrorKey(call.code, call.error);
      ++report.error_distribution[error];
    }
    if (report.details.size() < kMaxDetails) {
      report.details.push_back({call.end_ns, call.latency_ns, std::move(status), std::move(error)});
    }
    for (size_t i = 0; i < call.num_samples; ++i) {
      const ServerSample& s = ref.log->samples()[call.first_sample + i];
      ++report.batch_size_distribution[s.batch_size];
      ++report.inference_steps_distribution[s.num_inference_steps];
      queue += s.queue_ms;
      decode += s.decode_ms;
      encode += s.encode_ms;
      denoise += s.denoise_ms;
      server_total += s.total_ms;
      ++report.server_timings.responses;
    }
  }
  if (report.count > 0) {
    report.average_ns = static_cast<int64_t>(latency_sum / report.count);
  }
  if (const uint64_t r = report.server_timings.responses; r > 0) {
    report.server_timings.queue = static_cast<double>(queue / r);
    report.server_timings.decode = static_cast<double>(decode / r);
    report.server_timings.encode = static_cast<double>(encode / r);
    report.server_timings.denoise = static_cast<double>(denoise / r);
    report.server_timings.total = static_cast<double>(server_total / r);
  }
  if (budget_ns > 0) {
    if (budget.calls > 0) {
      budget.fraction = static_cast<double>(budget.within) / static_cast<double>(budget.calls);
    }
    report.budget = budget;
  }
  std::sort(ok_ns.begin(), ok_ns.end());
  if (!ok_ns.empty()) {
    report.fastest_ns = ok_ns.front();
    report.slowest_ns = ok_ns.back();
  }
  report.histogram = Histogram(ok_ns);
  report.latency_distribution = LatencyDistribution(ok_ns);
  return report;
}

std::string StatusCodeName(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK:
      return "OK";
    case grpc::StatusCode::CANCELLED:
      return "Canceled";
    case grpc::StatusCode::UNKNOWN:
      return "Unknown";
    case grpc::StatusCode::INVALID_ARGUMENT:
      return "InvalidArgument";
    case grpc::StatusCode::DEADLINE_EXCEEDED:
      return "DeadlineExceeded";
    case grpc::StatusCode::NOT_FOUND:
      return "NotFound";
    case grpc::StatusCode::ALREADY_EXISTS:
      return "AlreadyExists";
    case grpc::StatusCode::PERMISSION_DENIED:
      return "PermissionDenied";
    case grpc::StatusCode::RESOURCE_EXHAUSTED:
      return "ResourceExhausted";
    case grpc::StatusCode::FAILED_PRECONDITION:
      return "FailedPrecondition";
    case grpc::StatusCode::ABORTED:
      return "Aborted";
    case grpc::StatusCode::OUT_OF_RANGE:
      return "OutOfRange";
    case grpc::StatusCode::UNIMPLEMENTED:
      return "Unimplemented";
    case grpc::StatusCode::INTERNAL:
      return "Internal";
    case grpc::StatusCode::UNAVAILABLE:
      return "Unavailable";
    case grpc::StatusCode::DATA_LOSS:
      return "DataLoss";
    case grpc::StatusCode::UNAUTHENTICATED:
      return "Unauthenticated";
    default:
      break;
  }
  // Go prints codes it has no name for as "Code(<n>)".
  return absl::StrCat("Code(", static_cast<int>(code), ")");
}

absl::string_view EndReasonName(EndReason reason) {
  switch (reason) {
    case EndReason::kCancel:
      return "cancel";
    case EndReason::kTimeout:
      return "timeout";
    case EndReason::kNormal:
      break;
  }
  return "normal";
}

std::string ErrorKey(grpc::StatusCode code, absl::string_view message) {
  return absl::StrCat("rpc error: code = ", StatusCodeName(code), " desc = ", message);
}

}  // namespace diffclone::loadgen
