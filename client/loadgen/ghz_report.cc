#include "client/loadgen/ghz_report.h"

#include <algorithm>
#include <optional>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_replace.h"

namespace diffclone::loadgen {
namespace {

using Json = nlohmann::ordered_json;

std::string Repeat(absl::string_view s, int n) {
  std::string out;
  for (int i = 0; i < n; ++i) out.append(s.data(), s.size());
  return out;
}

std::string Pad(absl::string_view s, size_t width) {
  std::string out(s);
  if (out.size() < width) out.append(width - out.size(), ' ');
  return out;
}

void AppendHistogram(const std::vector<Bucket>& buckets, std::string* out) {
  uint64_t max_count = 0;
  size_t mark_width = 0;
  size_t count_width = 0;
  for (const Bucket& b : buckets) {
    max_count = std::max(max_count, b.count);
    mark_width = std::max(mark_width, absl::StrFormat("%.3f", b.mark * 1e3).size());
    count_width = std::max(count_width, absl::StrCat(b.count).size());
  }
  for (const Bucket& b : buckets) {
    // ghz's bars: 40 characters for the fullest bucket, rounded to nearest.
    const int bar =
        max_count > 0 ? static_cast<int>((b.count * 40 + max_count / 2) / max_count) : 0;
    const std::string count = absl::StrCat(b.count);
    absl::StrAppend(out, "  ", Pad(absl::StrFormat("%.3f", b.mark * 1e3), mark_width), " [", count,
                    "]", std::string(count_width - count.size(), ' '), " |", Repeat("\u220e", bar),
                    "\n");
  }
}

template <typename Map>
size_t KeyWidth(const Map& map) {
  size_t width = 0;
  for (const auto& [key, count] : map) width = std::max(width, absl::StrCat("[", key, "]").size());
  return width;
}

}  // namespace

std::string FormatNanos(int64_t ns) {
  if (ns < 10000) return absl::StrCat(ns, " ns");
  const double ms = ns / 1e6;
  if (ms < 1000) return absl::StrFormat("%4.2f ms", ms);
  return absl::StrFormat("%4.2f s", ms / 1000);
}

std::string FormatRfc3339(absl::Time t, bool with_fraction) {
  std::string s =
      absl::FormatTime(with_fraction ? "%Y-%m-%d%ET%H:%M:%E*S%Ez" : "%Y-%m-%d%ET%H:%M:%S%Ez", t,
                       absl::LocalTimeZone());
  // Go writes a zero offset as "Z".
  if (absl::EndsWith(s, "+00:00")) s.replace(s.size() - 6, 6, "Z");
  return s;
}

namespace {

// ghz's fields up to (not including) "details".
Json SummaryJson(const LoadReport& report, const RunInfo& info) {
  Json j;
  j["date"] = FormatRfc3339(info.date, false);
  j["endReason"] = std::string(EndReasonName(info.end_reason));
  j["options"] = info.options;
  j["count"] = report.count;
  j["total"] = report.total_ns;
  j["average"] = report.average_ns;
  j["fastest"] = report.fastest_ns;
  j["slowest"] = report.slowest_ns;
  j["rps"] = report.rps;
  j["errorDistribution"] = Json::object();
  for (const auto& [key, n] : report.error_distribution) j["errorDistribution"][key] = n;
  j["statusCodeDistribution"] = Json::object();
  for (const auto& [key, n] : report.status_code_distribution) {
    j["statusCodeDistribution"][key] = n;
  }
  // ghz leaves these nil (null in JSON) when nothing succeeded.
  j["latencyDistribution"] = nullptr;
  if (!report.latency_distribution.empty()) {
    j["latencyDistribution"] = Json::array();
    for (const Percentile& p : report.latency_distribution) {
      j["latencyDistribution"].push_back({{"percentage", p.percentage}, {"latency", p.latency_ns}});
    }
  }
  j["histogram"] = nullptr;
  if (!report.histogram.empty()) {
    j["histogram"] = Json::array();
    for (const Bucket& b : report.histogram) {
      j["histogram"].push_back({{"mark", b.mark}, {"count", b.count}, {"frequency", b.frequency}});
    }
  }
  return j;
}

Json DetailJson(const CallDetail& d, const RunInfo& info) {
  return {{"timestamp", FormatRfc3339(info.start + absl::Nanoseconds(d.end_ns), true)},
          {"latency", d.latency_ns},
          {"error", d.error},
          {"status", d.status}};
}

// The fields ghz does not have, which follow "details".
Json ServerJson(const LoadReport& report) {
  Json j;
  j["batchSizeDistribution"] = Json::object();
  for (const auto& [size, n] : report.batch_size_distribution) {
    j["batchSizeDistribution"][absl::StrCat(size)] = n;
  }
  j["inferenceStepsDistribution"] = Json::object();
  for (const auto& [steps, n] : report.inference_steps_distribution) {
    j["inferenceStepsDistribution"][absl::StrCat(steps)] = n;
  }
  const ServerTimingsMs& t = report.server_timings;
  j["serverTimingsMs"] = {{"responses", t.responses}, {"queue", t.queue},     {"decode", t.decode},
                          {"encode", t.encode},       {"denoise", t.denoise}, {"total", t.total}};
  if (const std::optional<BudgetStats>& b = report.budget; b.has_value()) {
    j["withinBudget"] = {{"budgetMs", b->budget_ns / 1e6},
                         {"fraction", b->fraction},
                         {"within", b->within},
                         {"late", b->late},
                         {"failed", b->failed},
                         {"calls", b->calls}};
  }
  return j;
}

std::string Dump(const Json& j, int indent) {
  return j.dump(indent, ' ', false, Json::error_handler_t::replace);
}

}  // namespace

Json ToGhzJson(const LoadReport& report, const RunInfo& info) {
  Json j = SummaryJson(report, info);
  j["details"] = Json::array();
  for (const CallDetail& d : report.details) j["details"].push_back(DetailJson(d, info));
  const Json server = ServerJson(report);
  for (const auto& [key, value] : server.items()) j[key] = value;
  return j;
}

void WriteGhzJson(const LoadReport& report, const RunInfo& info, bool pretty, std::ostream& out) {
  const int indent = pretty ? 2 : -1;
  // The summary without its closing brace, then the details one at a time, then the rest.
  std::string head = Dump(SummaryJson(report, info), indent);
  head.erase(head.find_last_of('}'));
  while (!head.empty() && (head.back() == '\n' || head.back() == ' ')) head.pop_back();
  const absl::string_view sep = pretty ? ",\n  " : ",";
  out << head << sep << (pretty ? "\"details\": [" : "\"details\":[");
  for (size_t i = 0; i < report.details.size(); ++i) {
    out << (i == 0 ? "" : ",") << (pretty ? "\n    " : "")
        << Dump(DetailJson(report.details[i], info), -1);
  }
  out << (pretty && !report.details.empty() ? "\n  ]" : "]");
  const Json server = ServerJson(report);
  for (const auto& [key, value] : server.items()) {
    std::string text = Dump(value, indent);
    if (pretty) text = absl::StrReplaceAll(text, {{"\n", "\n  "}});
    out << sep << Dump(key, -1) << (pretty ? ": " : ":") << text;
  }
  out << (pretty ? "\n}\n" : "}\n");
}

std::string FormatGhzSummary(const LoadReport& r) {
  std::string out = "\nSummary:\n";
  absl::StrAppend(&out, "  Count:        ", r.count, "\n");
  absl::StrAppend(&out, "  Total:        ", FormatNanos(r.total_ns), "\n");
  absl::StrAppend(&out, "  Slowest:      ", FormatNanos(r.slowest_ns), "\n");
  absl::StrAppend(&out, "  Fastest:      ", FormatNanos(r.fastest_ns), "\n");
  absl::StrAppend(&out, "  Average:      ", FormatNanos(r.average_ns), "\n");
  absl::StrAppend(&out, "  Requests/sec: ", absl::StrFormat("%4.2f", r.rps), "\n\n");

  out += "Response time histogram:\n";
  AppendHistogram(r.histogram, &out);
  out += "\nLatency distribution:\n";
  for (const Percentile& p : r.latency_distribution) {
    absl::StrAppend(&out, "  ", p.percentage, " % in ", FormatNanos(p.latency_ns), "\n");
  }

  if (!r.status_code_distribution.empty()) {
    out += "\nStatus code distribution:\n";
    const size_t w = KeyWidth(r.status_code_distribution) + 3;
    for (const auto& [name, n] : r.status_code_distribution) {
      absl::StrAppend(&out, "  ", Pad(absl::StrCat("[", name, "]"), w), n, " responses\n");
    }
  }
  if (!r.error_distribution.empty()) {
    out += "\nError distribution:\n";
    size_t w = 0;
    for (const auto& [key, n] : r.error_distribution) {
      w = std::max(w, absl::StrCat("[", n, "]").size());
    }
    for (const auto& [key, n] : r.error_distribution) {
      absl::StrAppend(&out, "  ", Pad(absl::StrCat("[", n, "]"), w + 3), key, "\n");
    }
  }

  if (!r.batch_size_distribution.empty()) {
    out += "\nBatch size distribution (server batches that computed the responses):\n";
    const size_t w = KeyWidth(r.batch_size_distribution) + 3;
    for (const auto& [size, n] : r.batch_size_distribution) {
      absl::StrAppend(&out, "  ", Pad(absl::StrCat("[", size, "]"), w), n, " responses\n");
    }
  }
  if (!r.inference_steps_distribution.empty()) {
    out += "\nInference steps distribution (denoising steps the server used per response):\n";
    const size_t w = KeyWidth(r.inference_steps_distribution) + 3;
    // Most steps first: the full schedule, then the ones a deadline shortened.
    for (auto it = r.inference_steps_distribution.rbegin();
         it != r.inference_steps_distribution.rend(); ++it) {
      absl::StrAppend(&out, "  ", Pad(absl::StrCat("[", it->first, "]"), w), it->second,
                      " responses\n");
    }
  }
  if (r.budget.has_value()) {
    const BudgetStats& b = *r.budget;
    absl::StrAppend(&out, "\nLatency budget ", FormatNanos(b.budget_ns), ":\n");
    absl::StrAppend(&out, absl::StrFormat("  within:  %d of %d calls (%.2f %%)\n", b.within,
                                          b.calls, 100 * b.fraction));
    absl::StrAppend(&out, "  late:    ", b.late, " (OK over the budget)\n");
    absl::StrAppend(&out, "  failed:  ", b.failed, " (not OK)\n");
  }
  const ServerTimingsMs& t = r.server_timings;
  if (t.responses > 0) {
    absl::StrAppend(&out, "\nServer timings (mean of ", t.responses, " responses):\n");
    absl::StrAppend(
        &out, absl::StrFormat("  queue:   %8.3f ms\n  decode:  %8.3f ms\n", t.queue, t.decode));
    absl::StrAppend(
        &out, absl::StrFormat("  encode:  %8.3f ms\n  denoise: %8.3f ms\n", t.encode, t.denoise));
    absl::StrAppend(&out, absl::StrFormat("  total:   %8.3f ms\n", t.total));
  }
  return out;
}

}  // namespace diffclone::loadgen
