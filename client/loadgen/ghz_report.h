// A LoadReport printed the way ghz prints its own: the JSON report (-O json) with ghz's field
// names and units, and the text summary ghz shows by default. Tools written for ghz's JSON
// read ours; the Policy-specific numbers ride along in fields ghz does not have.
#ifndef DIFFCLONE_CLIENT_LOADGEN_GHZ_REPORT_H_
#define DIFFCLONE_CLIENT_LOADGEN_GHZ_REPORT_H_

#include <cstdint>
#include <ostream>
#include <string>

#include <nlohmann/json.hpp>

#include "absl/time/time.h"
#include "client/loadgen/load_stats.h"

namespace diffclone::loadgen {

struct RunInfo {
  absl::Time start;  // Wall clock at the run's start: details' timestamps count from it.
  absl::Time date;   // When the report was made (ghz: the end of the run).
  EndReason end_reason = EndReason::kNormal;
  // ghz's "options" object: what the run was asked to do (see diffclone_loadgen.cc).
  nlohmann::ordered_json options = nlohmann::ordered_json::object();
};

// ghz's report: date, endReason, options, count, total, average, fastest, slowest, rps,
// errorDistribution, statusCodeDistribution, latencyDistribution, histogram, details, with
// durations in integer nanoseconds (Go's time.Duration), histogram marks in seconds, and
// null histogram / latencyDistribution when no call succeeded, as ghz writes them. Added
// after "details":
//  - "batchSizeDistribution" {"<batch_size>": responses};
//  - "inferenceStepsDistribution" {"<num_inference_steps>": responses}: the steps the server
//    says each chunk took (fewer than asked when a deadline shortened its schedule);
//  - "serverTimingsMs" {responses, queue, decode, encode, denoise, total}: the means of the
//    responses' Timings;
//  - only when the report has a budget (--latency_budget_ms): "withinBudget" {budgetMs,
//    fraction, within, late, failed, calls} (BudgetStats).
nlohmann::ordered_json ToGhzJson(const LoadReport& report, const RunInfo& info);

// The same JSON as text, and a newline, without holding the details as JSON values (a
// million of them would take gigabytes): compact, or indented by 2 with one detail a line.
// Invalid UTF-8 in server messages is replaced rather than fatal.
void WriteGhzJson(const LoadReport& report, const RunInfo& info, bool pretty, std::ostream& out);

// ghz's default summary (count, total, slowest, fastest, average, requests/sec, histogram,
// latency distribution, status codes, errors) followed by batch sizes, inference steps, the
// latency budget's figures (when set) and server timings.
std::string FormatGhzSummary(const LoadReport& report);

// A duration as ghz's summary writes it: "950 ns" below 10 us, "12.34 ms" below 1 s, "1.50 s".
std::string FormatNanos(int64_t ns);

// Go's time.RFC3339Nano ("2006-01-02T15:04:05.123456789+02:00", "Z" for UTC), local zone.
std::string FormatRfc3339(absl::Time t, bool with_fraction);

}  // namespace diffclone::loadgen

#endif  // DIFFCLONE_CLIENT_LOADGEN_GHZ_REPORT_H_
