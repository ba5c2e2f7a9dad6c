// diffclone_loadgen's core without the policy server: ghz's statistics (nearest-rank
// percentiles, histogram, averages, rps, skipFirst), the steps histogram and the latency
// budget, the ghz JSON and text reports, the --rps schedule and the open loop's Poisson
// arrivals, request building, option and command-line checks, and the open-loop runner against
// an in-process fake Policy service with a fixed delay. Runs against the real server are in
// the server's end-to-end test.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <memory>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <grpcpp/create_channel.h>
#include <grpcpp/security/server_credentials.h>
#include <grpcpp/server.h>
#include <grpcpp/server_builder.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "absl/flags/flag.h"
#include "absl/strings/str_cat.h"
#include "absl/time/clock.h"
#include "absl/time/time.h"
#include "client/loadgen/arrivals.h"
#include "client/loadgen/flag_check.h"
#include "client/loadgen/ghz_report.h"
#include "client/loadgen/load_runner.h"
#include "client/loadgen/load_stats.h"
#include "client/loadgen/pacer.h"
#include "client/loadgen/request_builder.h"
#include "diffclone/v1/policy.grpc.pb.h"

ABSL_FLAG(int, lgtest_count, 1, "Test flag: an int.");
ABSL_FLAG(bool, lgtest_switch, false, "Test flag: a bool.");
ABSL_FLAG(absl::Duration, lgtest_wait, absl::Seconds(1), "Test flag: a duration.");

namespace diffclone::loadgen {
namespace {

using ::testing::ElementsAre;
using ::testing::HasSubstr;

std::vector<int64_t> Range(int64_t first, int64_t last, int64_t step = 1) {
  std::vector<int64_t> v;
  for (int64_t x = first; x <= last; x += step) v.push_back(x);
  return v;
}

std::vector<int64_t> Latencies(const std::vector<Percentile>& dist) {
  std::vector<int64_t> out;
  for (const Percentile& p : dist) out.push_back(p.latency_ns);
  return out;
}

// --- Percentiles: nearest rank, sorted[ceil(p * n / 100) - 1] ---

TEST(LatencyDistributionTest, NearestRankOnOneToHundred) {
  const std::vector<Percentile> d = LatencyDistribution(Range(1, 100));
  ASSERT_EQ(d.size(), 7u);
  EXPECT_EQ(d[0].percentage, 10);
  EXPECT_EQ(d[6].percentage, 99);
  EXPECT_THAT(Latencies(d), ElementsAre(10, 25, 50, 75, 90, 95, 99));
}

TEST(LatencyDistributionTest, RanksRoundUpBetweenValues) {
  // n = 7: ranks ceil(0.7)=1, ceil(1.75)=2, ceil(3.5)=4, ceil(5.25)=6, ceil(6.3)=7, 7, 7.
  EXPECT_THAT(Latencies(LatencyDistribution({100, 200, 300, 400, 500, 600, 700})),
              ElementsAre(100, 200, 400, 600, 700, 700, 700));
}

TEST(LatencyDistributionTest, WholeRanksAreExact) {
  // 10% of 30 is rank 3 exactly; floating-point 0.1 * 30 would overshoot to rank 4.
  const std::vector<Percentile> d = LatencyDistribution(Range(1, 30));
  EXPECT_EQ(d[0].latency_ns, 3);
  EXPECT_EQ(d[2].latency_ns, 15);  // 50% of 30
}

TEST(LatencyDistributionTest, SingleValueAndEmpty) {
  EXPECT_THAT(Latencies(LatencyDistribution({42})), ElementsAre(42, 42, 42, 42, 42, 42, 42));
  EXPECT_TRUE(LatencyDistribution({}).empty());
}

// --- Histogram ---

uint64_t SumCounts(const std::vector<Bucket>& buckets) {
  uint64_t sum = 0;
  for (const Bucket& b : buckets) sum += b.count;
  return sum;
}

TEST(HistogramTest, ElevenBucketsFromFastestToSlowestInSeconds) {
  const std::vector<Bucket> h = Histogram(Range(10'000'000, 110'000'000, 10'000'000));
  ASSERT_EQ(h.size(), 11u);
  EXPECT_DOUBLE_EQ(h.front().mark, 0.010);
  EXPECT_DOUBLE_EQ(h[5].mark, 0.060);
  EXPECT_DOUBLE_EQ(h.back().mark, 0.110);
  for (const Bucket& b : h) {
    EXPECT_EQ(b.count, 1u) << b.mark;
    EXPECT_DOUBLE_EQ(b.frequency, 1.0 / 11);
  }
}

TEST(HistogramTest, CountsGoToTheFirstBucketAtOrAboveThem) {
  // Step 100 ns: marks 100, 200, ..., 1100. 150 is above 100, so it lands in the 200 bucket.
  const std::vector<Bucket> h = Histogram({100, 100, 150, 200, 1100});
  ASSERT_EQ(h.size(), 11u);
  std::vector<uint64_t> counts;
  for (const Bucket& b : h) counts.push_back(b.count);
  EXPECT_THAT(counts, ElementsAre(2, 2, 0, 0, 0, 0, 0, 0, 0, 0, 1));
  EXPECT_DOUBLE_EQ(h[0].frequency, 0.4);
  EXPECT_EQ(SumCounts(h), 5u);
}

TEST(HistogramTest, CountsSumToCountOnUnevenData) {
  std::vector<int64_t> v;
  for (int i = 0; i < 997; ++i)
    v.push_back(95'000 + (static_cast<int64_t>(i) * i * 7919) % 3'000'001);
  std::sort(v.begin(), v.end());
  const std::vector<Bucket> h = Histogram(v);
  EXPECT_EQ(SumCounts(h), v.size());
  EXPECT_DOUBLE_EQ(h.back().mark, v.back() / 1e9);
  for (size_t i = 1; i < h.size(); ++i) EXPECT_GT(h[i].mark, h[i - 1].mark);
}

TEST(HistogramTest, EqualLatenciesAllInTheFirstBucket) {
  const std::vector<Bucket> h = Histogram({500, 500, 500});
  ASSERT_EQ(h.size(), 11u);
  EXPECT_EQ(h[0].count, 3u);
  EXPECT_EQ(SumCounts(h), 3u);
  EXPECT_TRUE(Histogram({}).empty());
}

// --- Summaries ---

ServerSample Sample(uint32_t batch, double queue_ms, double total_ms) {
  ServerSample s;
  s.batch_size = batch;
  s.queue_ms = queue_ms;
  s.denoise_ms = 2 * queue_ms;
  s.total_ms = total_ms;
  return s;
}

TEST(SummarizeTest, GhzRulesForOkAndFailedCalls) {
  std::vector<CallLog> logs(2);
  logs[0].AddSample(Sample(4, 1.0, 10.0));
  logs[0].EndCall(1'000'000, 1'000'000, grpc::StatusCode::OK);
  logs[0].EndCall(2'000'000, 9'000'000, grpc::StatusCode::UNAVAILABLE, "no server");
  logs[1].AddSample(Sample(8, 3.0, 20.0));
  logs[1].AddSample(Sample(4, 5.0, 30.0));
  logs[1].EndCall(3'000'000, 3'000'000, grpc::StatusCode::OK);
  logs[1].EndCall(4'000'000, 7'000'000, grpc::StatusCode::RESOURCE_EXHAUSTED, "queue full");

  const LoadReport r = Summarize(logs, 2'000'000'000, 0);
  EXPECT_EQ(r.count, 4u);
  EXPECT_EQ(r.total_ns, 2'000'000'000);
  EXPECT_DOUBLE_EQ(r.rps, 2.0);        // 4 calls in 2 s
  EXPECT_EQ(r.average_ns, 5'000'000);  // (1 + 9 + 3 + 7) / 4 ms: failures included
  EXPECT_EQ(r.fastest_ns, 1'000'000);  // OK calls only
  EXPECT_EQ(r.slowest_ns, 3'000'000);  // the 9 ms failure is not the slowest
  EXPECT_EQ(SumCounts(r.histogram), 2u);
  EXPECT_EQ(r.latency_distribution.back().latency_ns, 3'000'000);
  EXPECT_EQ(
      r.status_code_distribution,
      (std::map<std::string, uint64_t>{{"OK", 2}, {"ResourceExhausted", 1}, {"Unavailable", 1}}));
  EXPECT_EQ(r.error_distribution, (std::map<std::string, uint64_t>{
                                      {"rpc error: code = ResourceExhausted desc = queue full", 1},
                                      {"rpc error: code = Unavailable desc = no server", 1}}));
  EXPECT_EQ(r.batch_size_distribution, (std::map<uint32_t, uint64_t>{{4, 2}, {8, 1}}));
  EXPECT_EQ(r.server_timings.responses, 3u);
  EXPECT_DOUBLE_EQ(r.server_timings.queue, 3.0);
  EXPECT_DOUBLE_EQ(r.server_timings.denoise, 6.0);
  EXPECT_DOUBLE_EQ(r.server_timings.total, 20.0);
  ASSERT_EQ(r.details.size(), 4u);
  EXPECT_EQ(r.details[1].status, "Unavailable");
  EXPECT_EQ(r.details[1].error, "rpc error: code = Unavailable desc = no server");
  EXPECT_EQ(r.details[0].error, "");
}

TEST(SummarizeTest, SkipFirstDropsTheEarliestCompletionsAcrossWorkers) {
  std::vector<CallLog> logs(2);
  // Worker 0 finishes at 10 and 40 ms, worker 1 at 20 and 30 ms.
  logs[0].AddSample(Sample(1, 100.0, 100.0));
  logs[0].EndCall(10'000'000, 500'000'000, grpc::StatusCode::OK);
  logs[0].AddSample(Sample(2, 1.0, 1.0));
  logs[0].EndCall(40'000'000, 4'000'000, grpc::StatusCode::OK);
  logs[1].AddSample(Sample(1, 100.0, 100.0));
  logs[1].EndCall(20'000'000, 400'000'000, grpc::StatusCode::INTERNAL, "warm-up");
  logs[1].AddSample(Sample(2, 3.0, 3.0));
  logs[1].EndCall(30'000'000, 3'000'000, grpc::StatusCode::OK);

  const LoadReport r = Summarize(logs, 1'000'000'000, 2);
  EXPECT_EQ(r.count, 2u);
  EXPECT_DOUBLE_EQ(r.rps, 2.0);
  EXPECT_EQ(r.fastest_ns, 3'000'000);
  EXPECT_EQ(r.slowest_ns, 4'000'000);
  EXPECT_EQ(r.status_code_distribution, (std::map<std::string, uint64_t>{{"OK", 2}}));
  EXPECT_TRUE(r.error_distribution.empty());
  // The skipped calls' responses are gone too.
  EXPECT_EQ(r.batch_size_distribution, (std::map<uint32_t, uint64_t>{{2, 2}}));
  EXPECT_DOUBLE_EQ(r.server_timings.queue, 2.0);
  ASSERT_EQ(r.details.size(), 2u);
  EXPECT_EQ(r.details[0].end_ns, 30'000'000);
  EXPECT_EQ(r.details[1].end_ns, 40'000'000);
}

TEST(SummarizeTest, RpsIsCountOverTotalWallTime) {
  std::vector<CallLog> logs(1);
  for (int i = 0; i < 50; ++i) logs[0].EndCall(i, 1'000'000'000, grpc::StatusCode::OK);
  // Latencies of 1 s each do not matter: 50 calls in 2.5 s of wall time are 20 per second.
  EXPECT_DOUBLE_EQ(Summarize(logs, 2'500'000'000, 0).rps, 20.0);
  EXPECT_DOUBLE_EQ(Summarize(logs, 2'500'000'000, 10).rps, 16.0);
}

TEST(SummarizeTest, NoCallsSucceeded) {
  std::vector<CallLog> logs(1);
  logs[0].EndCall(5, 5, grpc::StatusCode::DEADLINE_EXCEEDED, "Deadline Exceeded");
  const LoadReport r = Summarize(logs, 10, 0);
  EXPECT_EQ(r.count, 1u);
  EXPECT_EQ(r.fastest_ns, 0);
  EXPECT_TRUE(r.histogram.empty());
  EXPECT_TRUE(r.latency_distribution.empty());
  EXPECT_EQ(r.status_code_distribution.at("DeadlineExceeded"), 1u);
}

TEST(StatusCodeNameTest, GoNamesAsGhzPrintsThem) {
  using C = grpc::StatusCode;
  const std::vector<std::pair<C, std::string>> names = {
      {C::OK, "OK"},
      {C::CANCELLED, "Canceled"},
      {C::UNKNOWN, "Unknown"},
      {C::INVALID_ARGUMENT, "InvalidArgument"},
      {C::DEADLINE_EXCEEDED, "DeadlineExceeded"},
      {C::NOT_FOUND, "NotFound"},
      {C::ALREADY_EXISTS, "AlreadyExists"},
      {C::PERMISSION_DENIED, "PermissionDenied"},
      {C::RESOURCE_EXHAUSTED, "ResourceExhausted"},
      {C::FAILED_PRECONDITION, "FailedPrecondition"},
      {C::ABORTED, "Aborted"},
      {C::OUT_OF_RANGE, "OutOfRange"},
      {C::UNIMPLEMENTED, "Unimplemented"},
      {C::INTERNAL, "Internal"},
      {C::UNAVAILABLE, "Unavailable"},
      {C::DATA_LOSS, "DataLoss"},
      {C::UNAUTHENTICATED, "Unauthenticated"},
  };
  for (const auto& [code, name] : names) EXPECT_EQ(StatusCodeName(code), name);
  EXPECT_EQ(StatusCodeName(static_cast<C>(42)), "Code(42)");
  EXPECT_EQ(ErrorKey(C::INVALID_ARGUMENT, "bad joints"),
            "rpc error: code = InvalidArgument desc = bad joints");
}

// --- Reports ---

LoadReport SampleReport() {
  std::vector<CallLog> logs(1);
  logs[0].AddSample(Sample(3, 1.5, 12.0));
  logs[0].EndCall(1'000'000'000, 1'500'000'000, grpc::StatusCode::OK);
  logs[0].EndCall(1'200'000'000, 250'000, grpc::StatusCode::UNAVAILABLE, "down");
  return Summarize(logs, 2'000'000'000, 0);
}

RunInfo SampleRunInfo() {
  RunInfo info;
  info.start = absl::FromUnixSeconds(1'700'000'000);
  info.date = info.start + absl::Seconds(2);
  info.end_reason = EndReason::kTimeout;
  info.options = {{"call", "diffclone.v1.Policy.Act"}, {"concurrency", 1}};
  return info;
}

TEST(GhzJsonTest, ExactlyGhzFieldNamesPlusTheServerFields) {
  const nlohmann::ordered_json j = ToGhzJson(SampleReport(), SampleRunInfo());
  std::vector<std::string> keys;
  for (const auto& [key, value] : j.items()) keys.push_back(key);
  EXPECT_THAT(keys,
              ElementsAre("date", "endReason", "options", "count", "total", "average", "fastest",
                          "slowest", "rps", "errorDistribution", "statusCodeDistribution",
                          "latencyDistribution", "histogram", "details", "batchSizeDistribution",
                          "inferenceStepsDistribution", "serverTimingsMs"));
  EXPECT_FALSE(j.contains("withinBudget"));  // Only with a budget.
  for (const char* key : {"latencyDistribution", "histogram"}) {
    for (const auto& entry : j[key]) {
      std::set<std::string> names;
      for (const auto& [name, value] : entry.items()) names.insert(name);
      EXPECT_EQ(names, (std::string(key) == "histogram"
                            ? std::set<std::string>{"mark", "count", "frequency"}
                            : std::set<std::string>{"percentage", "latency"}));
    }
  }
  std::set<std::string> detail_names;
  for (const auto& [name, value] : j["details"][0].items()) detail_names.insert(name);
  EXPECT_EQ(detail_names, (std::set<std::string>{"timestamp", "latency", "error", "status"}));
}

TEST(GhzJsonTest, DurationsAreIntegerNanoseconds) {
  const nlohmann::ordered_json j = ToGhzJson(SampleReport(), SampleRunInfo());
  EXPECT_EQ(j["count"], 2);
  for (const char* key : {"total", "average", "fastest", "slowest"}) {
    EXPECT_TRUE(j[key].is_number_integer()) << key;
  }
  EXPECT_EQ(j["total"].get<int64_t>(), 2'000'000'000);
  EXPECT_EQ(j["average"].get<int64_t>(), 750'125'000);
  EXPECT_EQ(j["fastest"].get<int64_t>(), 1'500'000'000);
  EXPECT_DOUBLE_EQ(j["rps"].get<double>(), 1.0);
  EXPECT_TRUE(j["latencyDistribution"][0]["latency"].is_number_integer());
  EXPECT_EQ(j["latencyDistribution"][0]["latency"].get<int64_t>(), 1'500'000'000);
  EXPECT_EQ(j["latencyDistribution"][3]["percentage"], 75);
  // ghz keeps histogram marks in seconds.
  EXPECT_DOUBLE_EQ(j["histogram"][0]["mark"].get<double>(), 1.5);
  EXPECT_EQ(j["details"][1]["latency"].get<int64_t>(), 250'000);
  EXPECT_EQ(j["statusCodeDistribution"]["OK"], 1);
  EXPECT_EQ(j["statusCodeDistribution"]["Unavailable"], 1);
  EXPECT_EQ(j["errorDistribution"]["rpc error: code = Unavailable desc = down"], 1);
  EXPECT_EQ(j["endReason"], "timeout");
  EXPECT_EQ(j["options"]["call"], "diffclone.v1.Policy.Act");
  EXPECT_EQ(j["batchSizeDistribution"]["3"], 1);
  EXPECT_EQ(j["serverTimingsMs"]["responses"], 1);
  EXPECT_DOUBLE_EQ(j["serverTimingsMs"]["queue"].get<double>(), 1.5);
  EXPECT_DOUBLE_EQ(j["serverTimingsMs"]["total"].get<double>(), 12.0);
}

TEST(GhzJsonTest, DatesAreRfc3339) {
  const RunInfo info = SampleRunInfo();
  const nlohmann::ordered_json j = ToGhzJson(SampleReport(), info);
  const auto parse = [](const std::string& text) {
    absl::Time t;
    std::string error;
    EXPECT_TRUE(absl::ParseTime(absl::RFC3339_full, text, &t, &error)) << text << ": " << error;
    return t;
  };
  const std::string date = j["date"];
  EXPECT_EQ(date.find('.'), std::string::npos) << date;  // whole seconds, as ghz's RFC3339
  EXPECT_EQ(parse(date), info.date);
  // Details carry nanoseconds: the second call ended 1.2 s after the start.
  const std::string stamp = j["details"][1]["timestamp"];
  EXPECT_EQ(parse(stamp), info.start + absl::Milliseconds(1200)) << stamp;
  EXPECT_EQ(FormatRfc3339(absl::FromUnixNanos(1), true).back() == 'Z',
            absl::LocalTimeZone().At(absl::FromUnixNanos(1)).offset == 0);
}

TEST(GhzJsonTest, NothingSucceededGivesNullLikeGhz) {
  std::vector<CallLog> logs(1);
  logs[0].EndCall(1, 1, grpc::StatusCode::UNAVAILABLE, "x");
  const nlohmann::ordered_json j = ToGhzJson(Summarize(logs, 1, 0), SampleRunInfo());
  EXPECT_TRUE(j["histogram"].is_null());
  EXPECT_TRUE(j["latencyDistribution"].is_null());
  EXPECT_TRUE(j["batchSizeDistribution"].is_object());
  EXPECT_TRUE(j["batchSizeDistribution"].empty());
  EXPECT_TRUE(j["inferenceStepsDistribution"].is_object());
  EXPECT_TRUE(j["inferenceStepsDistribution"].empty());
}

TEST(GhzJsonTest, StreamedTextEqualsTheJsonValue) {
  const LoadReport report = SampleReport();
  const RunInfo info = SampleRunInfo();
  for (bool pretty : {false, true}) {
    std::ostringstream out;
    WriteGhzJson(report, info, pretty, out);
    const nlohmann::ordered_json parsed = nlohmann::ordered_json::parse(out.str());
    EXPECT_EQ(parsed, ToGhzJson(report, info)) << out.str();
    EXPECT_EQ(out.str().back(), '\n');
    EXPECT_EQ(out.str().find('\n') == out.str().size() - 1, !pretty);
  }
  // No details, and a server message that is not UTF-8.
  std::vector<CallLog> logs(1);
  logs[0].EndCall(1, 1, grpc::StatusCode::INTERNAL, "bad \xff byte");
  std::ostringstream out;
  WriteGhzJson(Summarize(logs, 1, 1), info, true, out);
  EXPECT_EQ(nlohmann::ordered_json::parse(out.str())["details"], nlohmann::ordered_json::array());
  std::ostringstream bad;
  WriteGhzJson(Summarize(logs, 1, 0), info, false, bad);
  EXPECT_THAT(bad.str(), HasSubstr("bad \xef\xbf\xbd byte"));  // U+FFFD
}

TEST(GhzSummaryTest, TextHasGhzSections) {
  const std::string text = FormatGhzSummary(SampleReport());
  EXPECT_THAT(text, HasSubstr("Summary:\n  Count:        2\n"));
  EXPECT_THAT(text, HasSubstr("  Total:        2.00 s\n"));
  EXPECT_THAT(text, HasSubstr("  Requests/sec: 1.00\n"));
  EXPECT_THAT(text, HasSubstr("Response time histogram:\n  1500.000 [1] |\u220e"));
  EXPECT_THAT(text, HasSubstr("  10 % in 1.50 s\n"));
  EXPECT_THAT(text, HasSubstr("[OK]"));
  EXPECT_THAT(text, HasSubstr("rpc error: code = Unavailable desc = down"));
  EXPECT_THAT(text, HasSubstr("Batch size distribution"));
  EXPECT_THAT(text, HasSubstr("queue:      1.500 ms"));
}

TEST(GhzSummaryTest, FormatNanosUnits) {
  EXPECT_EQ(FormatNanos(9'999), "9999 ns");
  EXPECT_EQ(FormatNanos(10'000), "0.01 ms");
  EXPECT_EQ(FormatNanos(123'456'789), "123.46 ms");
  EXPECT_EQ(FormatNanos(1'500'000'000), "1.50 s");
}

// --- Pacing ---

TEST(PacerTest, CallKStartsAtKOverRps) {
  const Clock::time_point start = Clock::now();
  const Pacer pacer(250.0, start);
  EXPECT_EQ(pacer.ReleaseTime(0), start);
  EXPECT_EQ(pacer.ReleaseTime(1) - start, std::chrono::milliseconds(4));
  EXPECT_EQ(pacer.ReleaseTime(1000) - start, std::chrono::seconds(4));
  // No drift: call 10^6 of a 3 rps schedule is 333333.33 s in, not 10^6 rounded periods.
  const Pacer thirds(3.0, start);
  EXPECT_NEAR(std::chrono::duration<double>(thirds.ReleaseTime(1'000'000) - start).count(), 1e6 / 3,
              1e-6);
}

// --- Open-loop arrivals ---

std::vector<int64_t> Draw(PoissonArrivals& arrivals, int n) {
  std::vector<int64_t> times;
  for (int i = 0; i < n; ++i) times.push_back(arrivals.Next());
  return times;
}

TEST(PoissonArrivalsTest, SeededAndOneScheduleAStream) {
  PoissonArrivals a(20.0, 7, 0), b(20.0, 7, 0), other_stream(20.0, 7, 1), other_seed(20.0, 8, 0);
  const std::vector<int64_t> first = Draw(a, 1000);
  EXPECT_EQ(first, Draw(b, 1000));
  EXPECT_NE(first, Draw(other_stream, 1000));
  EXPECT_NE(first, Draw(other_seed, 1000));
  EXPECT_GT(first[0], 0);  // The first arrival is one gap in, not at the start.
}

TEST(PoissonArrivalsTest, ExponentialGapsOfMeanOneOverRate) {
  constexpr double kRate = 40.0;  // Mean gap 25 ms.
  constexpr int kDraws = 200000;
  PoissonArrivals arrivals(kRate, 1, 3);
  const std::vector<int64_t> t = Draw(arrivals, kDraws);
  double sum = 0, sum_sq = 0;
  int below_mean = 0;
  int64_t previous = 0;
  for (int64_t x : t) {
    ASSERT_GT(x, previous);  // Strictly increasing.
    const double gap = static_cast<double>(x - previous);
    sum += gap;
    sum_sq += gap * gap;
    below_mean += gap < 1e9 / kRate;
    previous = x;
  }
  const double mean = sum / kDraws;
  // The mean of 200000 exponential gaps has a standard error of 0.22%: 1% is 4.5 of them.
  EXPECT_NEAR(mean, 1e9 / kRate, 0.01 * 1e9 / kRate);
  EXPECT_NEAR(static_cast<double>(t.back()) / kDraws, 1e9 / kRate, 0.01 * 1e9 / kRate);
  // Exponential, not constant or uniform: the standard deviation equals the mean, and
  // P(gap < mean) = 1 - 1/e.
  const double sd = std::sqrt(sum_sq / kDraws - mean * mean);
  EXPECT_NEAR(sd / mean, 1.0, 0.02);
  EXPECT_NEAR(static_cast<double>(below_mean) / kDraws, 1 - std::exp(-1.0), 0.005);
}

TEST(PoissonArrivalsTest, StrictlyIncreasingEvenBelowANanosecond) {
  PoissonArrivals arrivals(1e10, 5, 0);  // Mean gap 0.1 ns.
  const std::vector<int64_t> t = Draw(arrivals, 1000);
  for (size_t i = 1; i < t.size(); ++i) ASSERT_GT(t[i], t[i - 1]) << i;
}

// --- Inference steps and the latency budget ---

ServerSample Steps(uint32_t steps) {
  ServerSample s;
  s.batch_size = 2;
  s.num_inference_steps = steps;
  return s;
}

// Worker 0: OK at 100 ms (10 steps), OK at exactly 250 ms (6 steps, two samples), OK at
// 300 ms (4 steps); worker 1: refused (DeadlineExceeded), OK at 50 ms (10 steps).
std::vector<CallLog> BudgetLogs() {
  std::vector<CallLog> logs(2);
  logs[0].AddSample(Steps(10));
  logs[0].EndCall(1'000'000, 100'000'000, grpc::StatusCode::OK);
  logs[0].AddCall({Steps(6), Steps(6)}, 2'000'000, 250'000'000, grpc::StatusCode::OK);
  logs[0].AddSample(Steps(4));
  logs[0].EndCall(3'000'000, 300'000'000, grpc::StatusCode::OK);
  logs[1].EndCall(1'500'000, 2'000'000, grpc::StatusCode::DEADLINE_EXCEEDED,
                  "late even at min_inference_steps");
  logs[1].AddSample(Steps(10));
  logs[1].EndCall(2'500'000, 50'000'000, grpc::StatusCode::OK);
  return logs;
}

TEST(InferenceStepsTest, ResponsesByTheStepsTheServerUsed) {
  const LoadReport r = Summarize(BudgetLogs(), 1'000'000'000, 0);
  EXPECT_EQ(r.inference_steps_distribution,
            (std::map<uint32_t, uint64_t>{{4, 1}, {6, 2}, {10, 2}}));
  EXPECT_FALSE(r.budget.has_value());
  const nlohmann::ordered_json j = ToGhzJson(r, SampleRunInfo());
  EXPECT_EQ(j["inferenceStepsDistribution"],
            nlohmann::ordered_json({{"4", 1}, {"6", 2}, {"10", 2}}));
  const std::string text = FormatGhzSummary(r);
  EXPECT_THAT(text, HasSubstr("Inference steps distribution"));
  // Most steps first.
  EXPECT_THAT(text,
              HasSubstr("  [10]   2 responses\n  [6]    2 responses\n  [4]    1 responses\n"));
  EXPECT_THAT(text, ::testing::Not(HasSubstr("Latency budget")));
  // --skipFirst drops the skipped calls' steps too (the first completion: 10 steps).
  EXPECT_EQ(Summarize(BudgetLogs(), 1'000'000'000, 1).inference_steps_distribution,
            (std::map<uint32_t, uint64_t>{{4, 1}, {6, 2}, {10, 1}}));
}

TEST(WithinBudgetTest, FractionOfAllCallsAnsweredOkInTime) {
  const LoadReport r = Summarize(BudgetLogs(), 1'000'000'000, 0, 250'000'000);
  ASSERT_TRUE(r.budget.has_value());
  EXPECT_EQ(r.budget->budget_ns, 250'000'000);
  EXPECT_EQ(r.budget->calls, 5u);
  EXPECT_EQ(r.budget->within, 3u);  // 100, 250 (at the budget counts) and 50 ms.
  EXPECT_EQ(r.budget->late, 1u);    // 300 ms
  EXPECT_EQ(r.budget->failed, 1u);  // the refusal, which stays in the status codes
  EXPECT_DOUBLE_EQ(r.budget->fraction, 0.6);
  EXPECT_EQ(r.status_code_distribution.at("DeadlineExceeded"), 1u);

  const nlohmann::ordered_json j = ToGhzJson(r, SampleRunInfo());
  ASSERT_TRUE(j.contains("withinBudget"));
  EXPECT_EQ(j.items().begin().key(), "date");
  EXPECT_EQ((--j.end()).key(), "withinBudget");
  const nlohmann::ordered_json& b = j["withinBudget"];
  EXPECT_DOUBLE_EQ(b["budgetMs"].get<double>(), 250.0);
  EXPECT_DOUBLE_EQ(b["fraction"].get<double>(), 0.6);
  EXPECT_EQ(b["within"], 3);
  EXPECT_EQ(b["late"], 1);
  EXPECT_EQ(b["failed"], 1);
  EXPECT_EQ(b["calls"], 5);
  for (bool pretty : {false, true}) {  // The streamed JSON carries it like the rest.
    std::ostringstream streamed;
    WriteGhzJson(r, SampleRunInfo(), pretty, streamed);
    EXPECT_EQ(nlohmann::ordered_json::parse(streamed.str()), j) << streamed.str();
  }
  const std::string text = FormatGhzSummary(r);
  EXPECT_THAT(text, HasSubstr("Latency budget 250.00 ms:\n  within:  3 of 5 calls (60.00 %)\n"));

  // --skipFirst: the first completion (100 ms, within) is gone from both sides.
  const LoadReport skipped = Summarize(BudgetLogs(), 1'000'000'000, 1, 250'000'000);
  EXPECT_EQ(skipped.budget->calls, 4u);
  EXPECT_EQ(skipped.budget->within, 2u);
  EXPECT_DOUBLE_EQ(skipped.budget->fraction, 0.5);
  // Nothing within, and no calls at all.
  EXPECT_DOUBLE_EQ(Summarize(BudgetLogs(), 1'000'000'000, 0, 1).budget->fraction, 0.0);
  EXPECT_DOUBLE_EQ(Summarize(std::vector<CallLog>(1), 0, 0, 1).budget->fraction, 0.0);
}

// --- Options, calls, requests ---

TEST(CallKindTest, ShortAndGhzNames) {
  EXPECT_EQ(*ParseCallKind("Act"), CallKind::kAct);
  EXPECT_EQ(*ParseCallKind("diffclone.v1.Policy.Act"), CallKind::kAct);
  EXPECT_EQ(*ParseCallKind("diffclone.v1.Policy/Control"), CallKind::kControl);
  EXPECT_EQ(*ParseCallKind("/diffclone.v1.Policy/Control"), CallKind::kControl);
  EXPECT_FALSE(ParseCallKind("act").ok());
  EXPECT_FALSE(ParseCallKind("diffclone.v1.Policy.GetModelInfo").ok());
  EXPECT_FALSE(ParseCallKind("diffclone.v1.PolicyAct").ok());
  EXPECT_EQ(CallName(CallKind::kControl), "diffclone.v1.Policy.Control");
}

TEST(LoadOptionsTest, Validation) {
  LoadOptions o;
  EXPECT_TRUE(ValidateLoadOptions(o).ok());
  o.concurrency = 0;
  EXPECT_THAT(ValidateLoadOptions(o).message(), HasSubstr("-c"));
  o = LoadOptions();
  o.total = 0;
  EXPECT_FALSE(ValidateLoadOptions(o).ok());
  o.duration = absl::Seconds(1);  // -z replaces -n
  EXPECT_TRUE(ValidateLoadOptions(o).ok());
  o = LoadOptions();
  o.rps = -1;
  EXPECT_FALSE(ValidateLoadOptions(o).ok());
  o = LoadOptions();
  o.stream_call_count = 3;
  EXPECT_THAT(ValidateLoadOptions(o).message(), HasSubstr("Control"));
  o.call = CallKind::kControl;
  EXPECT_TRUE(ValidateLoadOptions(o).ok());
}

TEST(LoadOptionsTest, OpenLoopNeedsActAPerClientRateAndRoomInFlight) {
  LoadOptions o;
  o.arrival = Arrival::kPoisson;
  EXPECT_THAT(ValidateLoadOptions(o).message(), HasSubstr("rps"));  // No rate.
  o.rps = 2.5;
  EXPECT_TRUE(ValidateLoadOptions(o).ok());
  o.call = CallKind::kControl;
  EXPECT_THAT(ValidateLoadOptions(o).message(), HasSubstr("Act calls only"));
  o.call = CallKind::kAct;
  o.max_in_flight = 0;
  EXPECT_THAT(ValidateLoadOptions(o).message(), HasSubstr("max_in_flight"));
  EXPECT_EQ(LoadOptions().max_in_flight, 64);
  EXPECT_EQ(LoadOptions().arrival, Arrival::kClosed);
}

TEST(ArrivalTest, Names) {
  EXPECT_EQ(*ParseArrival("closed"), Arrival::kClosed);
  EXPECT_EQ(*ParseArrival("poisson"), Arrival::kPoisson);
  EXPECT_THAT(ParseArrival("open").status().message(), HasSubstr("--arrival"));
  EXPECT_EQ(ArrivalName(Arrival::kPoisson), "poisson");
  EXPECT_EQ(ArrivalName(Arrival::kClosed), "closed");
}

TEST(RunLoadTest, UnreachableServerIsUnavailable) {
  LoadOptions o;
  o.connect_timeout = absl::Milliseconds(300);
  // Port 1 on loopback: nothing listens there, so the connection is refused.
  const absl::Time before = absl::Now();
  absl::StatusOr<LoadResult> r =
      RunLoad(o, grpc::CreateChannel("127.0.0.1:1", grpc::InsecureChannelCredentials()));
  EXPECT_EQ(r.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_LT(absl::Now() - before, absl::Seconds(5));
  o.concurrency = 0;
  EXPECT_EQ(RunLoad(o, MakeChannels("127.0.0.1:1", 1)).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(
      RunLoad(LoadOptions(), absl::Span<const std::shared_ptr<grpc::Channel>>()).status().code(),
      absl::StatusCode::kInvalidArgument);
}

// --- The open loop against a fake Policy service ---

// Answers every Act after a fixed delay, with one chunk per sample reporting batch 1 and, as
// its steps, the request's min_inference_steps when set (else its steps): what a server that
// shortened every schedule to the minimum would say.
class SlowPolicy final : public v1::Policy::Service {
 public:
  explicit SlowPolicy(absl::Duration delay) : delay_(delay) {}

  grpc::Status Act(grpc::ServerContext*, const v1::ActRequest* request,
                   grpc::ServerWriter<v1::ActResponse>* writer) override {
    const int now = ++in_flight_;
    for (int peak = peak_.load(); now > peak && !peak_.compare_exchange_weak(peak, now);) {
    }
    absl::SleepFor(delay_);
    --in_flight_;
    for (uint32_t i = 0; i < std::max(1u, request->num_samples()); ++i) {
      v1::ActResponse response;
      response.set_batch_size(1);
      response.set_num_inference_steps(request->min_inference_steps() > 0
                                           ? request->min_inference_steps()
                                           : request->num_inference_steps());
      writer->Write(response);
    }
    return grpc::Status::OK;
  }

  int peak() const { return peak_.load(); }

 private:
  const absl::Duration delay_;
  std::atomic<int> in_flight_{0};
  std::atomic<int> peak_{0};
};

class OpenLoopTest : public ::testing::Test {
 protected:
  void Start(absl::Duration delay) {
    service_ = std::make_unique<SlowPolicy>(delay);
    grpc::ServerBuilder builder;
    int port = 0;
    builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    builder.RegisterService(service_.get());
    server_ = builder.BuildAndStart();
    ASSERT_NE(server_, nullptr);
    channel_ =
        grpc::CreateChannel(absl::StrCat("127.0.0.1:", port), grpc::InsecureChannelCredentials());
  }
  void TearDown() override {
    if (server_) server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(5));
  }

  static LoadOptions Options() {
    LoadOptions o;
    o.arrival = Arrival::kPoisson;
    o.request.set_num_inference_steps(10);
    return o;
  }

  std::unique_ptr<SlowPolicy> service_;
  std::unique_ptr<grpc::Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
};

TEST_F(OpenLoopTest, SendsOnScheduleWhileEarlierCallsAreOutstanding) {
  Start(absl::Milliseconds(300));
  LoadOptions o = Options();
  o.concurrency = 2;
  o.rps = 40;  // Per client: 80 calls per second offered in all.
  o.total = 24;
  o.request.set_min_inference_steps(4);
  o.request.set_latency_budget_ms(5000);
  absl::StatusOr<LoadResult> result = RunLoad(o, channel_);
  ASSERT_TRUE(result.ok()) << result.status();
  const LoadReport& r = result->report;
  EXPECT_EQ(r.count, 24u);
  EXPECT_EQ(r.status_code_distribution, (std::map<std::string, uint64_t>{{"OK", 24}}));
  // Back to back, 12 calls of 300 ms per client would take 3.6 s; sent on their own clock
  // they overlap (the schedule's 12 calls at 40/s take about 0.3 s).
  EXPECT_LT(r.total_ns, 2'500'000'000);
  EXPECT_GT(service_->peak(), 2);
  EXPECT_GE(r.fastest_ns, 300'000'000);  // Timed from the scheduled send: never under the delay.
  // The request's fields reached the server; every response reported its steps.
  EXPECT_EQ(r.inference_steps_distribution, (std::map<uint32_t, uint64_t>{{4, 24}}));
  ASSERT_TRUE(r.budget.has_value());
  EXPECT_EQ(r.budget->within, 24u);
  EXPECT_EQ(result->end_reason, EndReason::kNormal);
}

TEST_F(OpenLoopTest, CallsBeyondMaxInFlightAreDroppedAndNamed) {
  Start(absl::Milliseconds(500));
  LoadOptions o = Options();
  o.concurrency = 1;
  o.rps = 200;  // 20 calls due within about 0.1 s, 2 allowed out at a time.
  o.total = 20;
  o.max_in_flight = 2;
  o.request.set_latency_budget_ms(100);  // Never met with a 500 ms server.
  absl::StatusOr<LoadResult> result = RunLoad(o, channel_);
  ASSERT_TRUE(result.ok()) << result.status();
  const LoadReport& r = result->report;
  EXPECT_EQ(r.count, 20u);
  const uint64_t ok =
      r.status_code_distribution.count("OK") ? r.status_code_distribution.at("OK") : 0;
  EXPECT_GE(ok, 2u);
  EXPECT_LE(ok, 4u);
  EXPECT_EQ(r.status_code_distribution.at("ResourceExhausted"), 20u - ok);
  ASSERT_EQ(r.error_distribution.size(), 1u);
  EXPECT_THAT(r.error_distribution.begin()->first, HasSubstr("--max_in_flight"));
  EXPECT_LE(service_->peak(), 2);
  EXPECT_EQ(r.budget->within, 0u);
  EXPECT_EQ(r.budget->late, ok);
  EXPECT_DOUBLE_EQ(r.budget->fraction, 0.0);
}

TEST_F(OpenLoopTest, DurationBoundsTheSchedulesAndTimeoutsRunFromTheScheduledTime) {
  Start(absl::Milliseconds(400));
  LoadOptions o = Options();
  o.concurrency = 3;
  o.rps = 10;
  o.duration = absl::Milliseconds(600);
  o.timeout = absl::Milliseconds(100);
  const absl::Time before = absl::Now();
  absl::StatusOr<LoadResult> result = RunLoad(o, channel_);
  ASSERT_TRUE(result.ok()) << result.status();
  const LoadReport& r = result->report;
  // 3 clients at 10/s for 0.6 s: 18 calls expected, Poisson-spread; none sent after -z.
  EXPECT_GT(r.count, 3u);
  EXPECT_LT(r.count, 50u);
  EXPECT_EQ(r.status_code_distribution,
            (std::map<std::string, uint64_t>{{"DeadlineExceeded", r.count}}));
  EXPECT_LT(absl::Now() - before, absl::Seconds(5));
  EXPECT_EQ(result->end_reason, EndReason::kTimeout);
}

TEST_F(OpenLoopTest, CancelStopsTheScheduleAndWaitsForCallsInFlight) {
  Start(absl::Milliseconds(300));
  LoadOptions o = Options();
  o.concurrency = 2;
  o.rps = 20;
  o.total = 100000;  // Hours at this rate: only the cancel ends the run.
  std::atomic<bool> cancel{false};
  o.cancel = &cancel;
  std::thread canceller([&] {
    absl::SleepFor(absl::Milliseconds(400));
    cancel.store(true);
  });
  const absl::Time before = absl::Now();
  absl::StatusOr<LoadResult> result = RunLoad(o, channel_);
  canceller.join();
  ASSERT_TRUE(result.ok()) << result.status();
  EXPECT_LT(absl::Now() - before, absl::Seconds(3));
  EXPECT_EQ(result->end_reason, EndReason::kCancel);
  // The calls sent before the cancel were all answered.
  EXPECT_GT(result->report.count, 0u);
  EXPECT_EQ(result->report.status_code_distribution,
            (std::map<std::string, uint64_t>{{"OK", result->report.count}}));
}

TEST(MakeChannelsTest, OneChannelPerConnection) {
  const auto channels = MakeChannels("127.0.0.1:1", 3);
  ASSERT_EQ(channels.size(), 3u);
  EXPECT_NE(channels[0], channels[1]);
}

v1::ModelInfo Model(uint32_t joints, uint32_t embedding, bool encoder) {
  v1::ModelInfo m;
  m.set_name("pour");
  m.set_joint_dim(joints);
  m.set_embedding_dim(embedding);
  m.set_has_encoder(encoder);
  return m;
}

TEST(BuildActRequestTest, DefaultsAreZerosAndAZeroEmbedding) {
  RequestSpec spec;
  spec.num_samples = 3;
  spec.scheduler = v1::SCHEDULER_DDIM;
  spec.num_inference_steps = 10;
  absl::StatusOr<v1::ActRequest> r = BuildActRequest(spec, Model(7, 512, true));
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->observation().joint_positions_size(), 7);
  EXPECT_EQ(r->observation().embedding_size(), 512);
  for (float v : r->observation().embedding()) EXPECT_EQ(v, 0.0f);
  EXPECT_TRUE(r->observation().image().empty());
  EXPECT_EQ(r->num_samples(), 3u);
  EXPECT_EQ(r->num_inference_steps(), 10u);
  EXPECT_EQ(r->scheduler(), v1::SCHEDULER_DDIM);
  EXPECT_FALSE(r->has_seed());
  EXPECT_EQ(r->model(), "");
  spec.seed = 99;
  EXPECT_EQ(BuildActRequest(spec, Model(7, 512, true))->seed(), 99u);
}

TEST(BuildActRequestTest, ImagesAndJoints) {
  RequestSpec spec;
  spec.image = std::string("\x89PNG\r\n\x1A\n", 8) + "rest";
  spec.joints = std::vector<float>{0.5f, -0.5f};
  absl::StatusOr<v1::ActRequest> r = BuildActRequest(spec, Model(2, 512, true));
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->observation().image(), spec.image);
  EXPECT_EQ(r->observation().embedding_size(), 0);
  EXPECT_THAT(r->observation().joint_positions(), ElementsAre(0.5f, -0.5f));

  EXPECT_THAT(BuildActRequest(spec, Model(3, 512, true)).status().message(),
              HasSubstr("--joints: 2 values"));
  EXPECT_THAT(BuildActRequest(spec, Model(2, 512, false)).status().message(),
              HasSubstr("no image encoder"));
  spec.embedding_zeros = true;
  EXPECT_FALSE(BuildActRequest(spec, Model(2, 512, true)).ok());
  spec.embedding_zeros = false;
  spec.image = "GIF89a";
  EXPECT_THAT(BuildActRequest(spec, Model(2, 512, true)).status().message(),
              HasSubstr("JPEG or PNG"));
}

TEST(BuildActRequestTest, DeadlineAndPriorityFields) {
  RequestSpec spec;
  spec.num_inference_steps = 10;
  spec.min_inference_steps = 4;
  spec.latency_budget_ms = 250;
  spec.priority = 9;
  spec.queue_timeout_ms = 40;
  absl::StatusOr<v1::ActRequest> r = BuildActRequest(spec, Model(7, 512, true));
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->min_inference_steps(), 4u);
  EXPECT_EQ(r->latency_budget_ms(), 250u);
  EXPECT_EQ(r->priority(), 9u);
  EXPECT_EQ(r->queue_timeout_ms(), 40u);
  // Unset, they stay at 0 (left to the server).
  r = BuildActRequest(RequestSpec(), Model(7, 512, true));
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(
      r->min_inference_steps() + r->latency_budget_ms() + r->priority() + r->queue_timeout_ms(),
      0u);

  spec.priority = 10;
  EXPECT_THAT(BuildActRequest(spec, Model(7, 512, true)).status().message(),
              HasSubstr("--priority: 10 is not between 0 and 9"));
  spec.priority = 0;
  spec.min_inference_steps = 11;
  EXPECT_THAT(BuildActRequest(spec, Model(7, 512, true)).status().message(),
              HasSubstr("--min_steps: 11 is more than the request's 10 denoising steps (--steps)"));
  // Without --steps, against the model's default; a model without steps (the baselines) has
  // nothing to check against.
  spec.num_inference_steps = 0;
  v1::ModelInfo model = Model(7, 512, true);
  model.set_default_num_inference_steps(8);
  EXPECT_THAT(BuildActRequest(spec, model).status().message(), HasSubstr("pour's default"));
  model.set_default_num_inference_steps(16);
  EXPECT_TRUE(BuildActRequest(spec, model).ok());
  EXPECT_TRUE(BuildActRequest(spec, Model(7, 512, true)).ok());
}

TEST(RequestParsingTest, JointsSchedulerAndImageSniffing) {
  EXPECT_THAT(*ParseJoints("0.1, -2,3e-1"), ElementsAre(0.1f, -2.0f, 0.3f));
  EXPECT_FALSE(ParseJoints("").ok());
  EXPECT_FALSE(ParseJoints("1,,2").ok());
  EXPECT_FALSE(ParseJoints("1,nan").ok());
  EXPECT_FALSE(ParseJoints("1,x").ok());
  EXPECT_EQ(*ParseScheduler(""), v1::SCHEDULER_UNSPECIFIED);
  EXPECT_EQ(*ParseScheduler("DDPM"), v1::SCHEDULER_DDPM);
  EXPECT_EQ(*ParseScheduler("ddim"), v1::SCHEDULER_DDIM);
  EXPECT_FALSE(ParseScheduler("euler").ok());
  EXPECT_TRUE(IsJpegOrPng("\xFF\xD8\xFF\xE0"));
  EXPECT_FALSE(IsJpegOrPng("\xFF\xD8"));
  EXPECT_FALSE(IsJpegOrPng("BM...."));
}

// --- Command line ---

absl::Status Check(std::vector<std::string> args) {
  args.insert(args.begin(), "prog");
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  return CheckCommandLine(static_cast<int>(argv.size()), argv.data());
}

TEST(CheckCommandLineTest, AcceptsAbslSyntax) {
  EXPECT_TRUE(Check({"-lgtest_count", "5", "--lgtest_wait=2s", "positional"}).ok());
  EXPECT_EQ(absl::GetFlag(FLAGS_lgtest_count), 5);
  EXPECT_EQ(absl::GetFlag(FLAGS_lgtest_wait), absl::Seconds(2));
  EXPECT_TRUE(Check({"--lgtest_switch", "--nolgtest_switch", "--lgtest_switch=false"}).ok());
  EXPECT_TRUE(Check({"--", "--not_a_flag"}).ok());
  EXPECT_TRUE(Check({"--help"}).ok());
}

TEST(CheckCommandLineTest, NamesTheBadFlag) {
  EXPECT_THAT(Check({"--lgtest_nope=1"}).message(), HasSubstr("unknown flag --lgtest_nope"));
  EXPECT_THAT(Check({"-lgtest_count"}).message(), HasSubstr("-lgtest_count needs a value"));
  EXPECT_THAT(Check({"-lgtest_count", "many"}).message(), HasSubstr("-lgtest_count"));
  EXPECT_THAT(Check({"--lgtest_wait=10"}).message(), HasSubstr("--lgtest_wait"));
  EXPECT_FALSE(Check({"--nolgtest_switch=true"}).ok());
  EXPECT_FALSE(Check({"--nolgtest_count"}).ok());
}

TEST(HelpTextTest, ListsFlagsWithDashesAsTyped) {
  const std::string help = HelpText("usage line", {"loadgen_stats_test"});
  EXPECT_THAT(help, HasSubstr("usage line\n\nFlags:\n"));
  EXPECT_THAT(help, HasSubstr("  --lgtest_count (default: 1)\n      Test flag: an int.\n"));
  EXPECT_THAT(help, ::testing::Not(HasSubstr("--helpfull")));
}

}  // namespace
}  // namespace diffclone::loadgen
