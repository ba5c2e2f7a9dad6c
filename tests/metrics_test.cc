#include "server/metrics.h"

#include <httplib.h>

#include <cmath>
#include <limits>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/str_cat.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "server/metrics_http.h"

namespace diffclone::server {
namespace {

using ::testing::DoubleEq;
using ::testing::ElementsAre;
using ::testing::HasSubstr;

TEST(MetricsRenderTest, SmallRegistryExactText) {
  MetricsRegistry registry;
  Family<Counter>& requests =
      registry.AddCounter("requests_total", "Requests served.", {"method", "code"});
  Gauge& depth = registry.AddGauge("queue_depth", "Queued observations.").Get();
  Histogram& latency =
      registry.AddHistogram("latency_seconds", "Request latency.", {}, {0.005, 0.25, 1}).Get();
  Family<Histogram>& batch = registry.AddHistogram("batch_size", "Batch size.", {"model"}, {1, 4});
  registry.AddGauge("unused", "No child yet.");
  registry.AddCounter("unused_labelled", "No child yet.", {"x"});

  requests.WithLabels({"Act", "200"}).Increment();
  requests.WithLabels({"Act", "200"}).Increment(2);
  requests.WithLabels({"Act", "500"}).Increment();
  depth.Set(3.5);
  latency.Observe(0.00390625);
  latency.Observe(0.25);  // On a bound: "le" is inclusive.
  latency.Observe(0.5);
  latency.Observe(2);
  batch.WithLabels({"pusht"}).Observe(3);

  EXPECT_EQ(registry.Render(),
            "# HELP requests_total Requests served.\n"
            "# TYPE requests_total counter\n"
            "requests_total{method=\"Act\",code=\"200\"} 3\n"
            "requests_total{method=\"Act\",code=\"500\"} 1\n"
            "# HELP queue_depth Queued observations.\n"
            "# TYPE queue_depth gauge\n"
            "queue_depth 3.5\n"
            "# HELP latency_seconds Request latency.\n"
            "# TYPE latency_seconds histogram\n"
            "latency_seconds_bucket{le=\"0.005\"} 1\n"
            "latency_seconds_bucket{le=\"0.25\"} 2\n"
            "latency_seconds_bucket{le=\"1\"} 3\n"
            "latency_seconds_bucket{le=\"+Inf\"} 4\n"
            "latency_seconds_sum 2.75390625\n"
            "latency_seconds_count 4\n"
            "# HELP batch_size Batch size.\n"
            "# TYPE batch_size histogram\n"
            "batch_size_bucket{model=\"pusht\",le=\"1\"} 0\n"
            "batch_size_bucket{model=\"pusht\",le=\"4\"} 1\n"
            "batch_size_bucket{model=\"pusht\",le=\"+Inf\"} 1\n"
            "batch_size_sum{model=\"pusht\"} 3\n"
            "batch_size_count{model=\"pusht\"} 1\n"
            "# HELP unused No child yet.\n"
            "# TYPE unused gauge\n"
            "# HELP unused_labelled No child yet.\n"
            "# TYPE unused_labelled counter\n");
}

TEST(MetricsRenderTest, EscapesLabelValuesAndHelp) {
  MetricsRegistry registry;
  registry.AddCounter("c", "Back\\slash, \"quotes\" and\nnewline.", {"v"})
      .WithLabels({"a\"b\\c\nd"})
      .Increment();
  EXPECT_EQ(registry.Render(),
            "# HELP c Back\\\\slash, \"quotes\" and\\nnewline.\n"
            "# TYPE c counter\n"
            "c{v=\"a\\\"b\\\\c\\nd\"} 1\n");
}

TEST(MetricsRenderTest, ChildrenSortedByLabelValues) {
  MetricsRegistry registry;
  Family<Gauge>& g = registry.AddGauge("g", "G.", {"a", "b"});
  g.WithLabels({"y", "1"}).Set(1);
  g.WithLabels({"x", "2"}).Set(2);
  g.WithLabels({"x", "1"}).Set(3);
  EXPECT_EQ(registry.Render(),
            "# HELP g G.\n"
            "# TYPE g gauge\n"
            "g{a=\"x\",b=\"1\"} 3\n"
            "g{a=\"x\",b=\"2\"} 2\n"
            "g{a=\"y\",b=\"1\"} 1\n");
}

// The value on the only sample line of a registry holding one unlabelled gauge.
std::string RenderedValue(double v) {
  MetricsRegistry registry;
  registry.AddGauge("g", "G.").Get().Set(v);
  const std::string text = registry.Render();
  const std::string prefix = "# HELP g G.\n# TYPE g gauge\ng ";
  EXPECT_EQ(text.substr(0, prefix.size()), prefix);
  EXPECT_EQ(text.back(), '\n');
  return text.substr(prefix.size(), text.size() - prefix.size() - 1);
}

TEST(MetricsRenderTest, NumberFormats) {
  EXPECT_EQ(RenderedValue(0), "0");
  EXPECT_EQ(RenderedValue(-3), "-3");
  EXPECT_EQ(RenderedValue(1234567), "1234567");
  EXPECT_EQ(RenderedValue(9007199254740992.0), "9007199254740992");
  EXPECT_EQ(RenderedValue(1e20), "1e+20");
  EXPECT_EQ(RenderedValue(0.1), "0.1");
  EXPECT_EQ(RenderedValue(2.5e-5), "2.5e-05");
  EXPECT_EQ(RenderedValue(1.0 / 3), "0.3333333333333333");
  EXPECT_EQ(RenderedValue(std::numeric_limits<double>::infinity()), "+Inf");
  EXPECT_EQ(RenderedValue(-std::numeric_limits<double>::infinity()), "-Inf");
  EXPECT_EQ(RenderedValue(std::nan("")), "NaN");
}

TEST(MetricsTest, HistogramBucketsAreNonCumulativeAndNanGoesAboveTheLastBound) {
  Histogram h({1, 2});
  h.Observe(0.5);
  h.Observe(1.5);
  h.Observe(1.5);
  h.Observe(std::nan(""));
  EXPECT_EQ(h.bucket_count(0), 1u);
  EXPECT_EQ(h.bucket_count(1), 2u);
  EXPECT_EQ(h.bucket_count(2), 1u);
  EXPECT_EQ(h.count(), 4u);
  EXPECT_TRUE(std::isnan(h.sum()));
}

TEST(MetricsTest, CounterIgnoresNegativeIncrements) {
  Counter c;
  c.Increment(2);
  c.Increment(-1);
  c.Increment(std::nan(""));
  EXPECT_EQ(c.value(), 2);
}

TEST(MetricsTest, GaugeAddsAndSets) {
  Gauge g;
  g.Add(2.5);
  g.Add(-1);
  EXPECT_EQ(g.value(), 1.5);
  g.Set(-7);
  EXPECT_EQ(g.value(), -7);
}

TEST(MetricsTest, ConcurrentUpdatesSumExactly) {
  MetricsRegistry registry;
  Family<Counter>& counter = registry.AddCounter("c", "C.", {"k"});
  Family<Gauge>& gauge = registry.AddGauge("g", "G.", {"k"});
  Family<Histogram>& histogram = registry.AddHistogram("h", "H.", {"k"}, {0.5});
  constexpr int kThreads = 8;
  constexpr int kPerThread = 100000;
  std::vector<std::thread> threads;
  for (int t = 0; t < kThreads; ++t) {
    threads.emplace_back([&] {
      // Every thread looks the children up too, racing on their creation.
      Counter& c = counter.WithLabels({"same"});
      Gauge& g = gauge.WithLabels({"same"});
      Histogram& h = histogram.WithLabels({"same"});
      for (int i = 0; i < kPerThread; ++i) {
        c.Increment();
        g.Add(0.5);
        h.Observe(1);
      }
    });
  }
  for (std::thread& t : threads) t.join();
  constexpr int kTotal = kThreads * kPerThread;
  EXPECT_EQ(counter.WithLabels({"same"}).value(), kTotal);
  EXPECT_EQ(gauge.WithLabels({"same"}).value(), kTotal * 0.5);
  Histogram& h = histogram.WithLabels({"same"});
  EXPECT_EQ(h.count(), static_cast<uint64_t>(kTotal));
  EXPECT_EQ(h.bucket_count(1), static_cast<uint64_t>(kTotal));
  EXPECT_EQ(h.sum(), kTotal);
  EXPECT_THAT(registry.Render(), HasSubstr(absl::StrCat("c{k=\"same\"} ", kTotal, "\n")));
}

TEST(MetricsTest, ExponentialBuckets) {
  EXPECT_THAT(ExponentialBuckets(0.001, 2, 4),
              ElementsAre(DoubleEq(0.001), DoubleEq(0.002), DoubleEq(0.004), DoubleEq(0.008)));
  EXPECT_THAT(ExponentialBuckets(1, 10, 3), ElementsAre(1, 10, 100));
  EXPECT_THAT(ExponentialBuckets(5, 3, 1), ElementsAre(5));
}

class MetricsDeathTest : public ::testing::Test {
 protected:
  // Other tests leave no threads behind, but the HTTP server's pool makes "fast" risky.
  void SetUp() override { GTEST_FLAG_SET(death_test_style, "threadsafe"); }
};

TEST_F(MetricsDeathTest, DuplicateName) {
  MetricsRegistry registry;
  registry.AddCounter("dup", "A.");
  EXPECT_DEATH(registry.AddGauge("dup", "B."), "\"dup\".*already registered");
}

TEST_F(MetricsDeathTest, NameTakenByHistogramSample) {
  MetricsRegistry registry;
  registry.AddHistogram("latency", "A.", {}, {1});
  EXPECT_DEATH(registry.AddCounter("latency_count", "B."), "\"latency_count\".*already registered");
}

TEST_F(MetricsDeathTest, WrongLabelCount) {
  MetricsRegistry registry;
  Family<Counter>& c = registry.AddCounter("requests", "A.", {"method", "code"});
  EXPECT_DEATH(c.WithLabels({"Act"}), "\"requests\".*1 label values given, 2");
  EXPECT_DEATH(c.Get(), "\"requests\".*0 label values given, 2");
}

TEST_F(MetricsDeathTest, InvalidNames) {
  MetricsRegistry registry;
  EXPECT_DEATH(registry.AddCounter("9lives", "A."), "\"9lives\".*invalid metric name");
  EXPECT_DEATH(registry.AddCounter("a-b", "A."), "\"a-b\".*invalid metric name");
  EXPECT_DEATH(registry.AddCounter("", "A."), "invalid metric name");
  EXPECT_DEATH(registry.AddCounter("ok", "A.", {"a:b"}), "\"ok\".*invalid label name \"a:b\"");
  EXPECT_DEATH(registry.AddCounter("ok", "A.", {"__x"}), "invalid label name \"__x\"");
  EXPECT_DEATH(registry.AddCounter("ok", "A.", {"x", "x"}), "label name \"x\" given twice");
  EXPECT_DEATH(registry.AddHistogram("h", "A.", {"le"}, {1}), "\"h\".*\"le\"");
  // Colons are fine in metric names, and none of the above registered anything.
  registry.AddCounter("job:requests:rate5m", "A.", {"le"});
  registry.AddCounter("ok", "A.");
}

TEST_F(MetricsDeathTest, BadBounds) {
  MetricsRegistry registry;
  EXPECT_DEATH(registry.AddHistogram("h", "A.", {}, {2, 1}), "\"h\".*ascending");
  EXPECT_DEATH(registry.AddHistogram("h", "A.", {}, {1, 1}), "\"h\".*ascending");
  EXPECT_DEATH(registry.AddHistogram("h", "A.", {}, {1, std::numeric_limits<double>::infinity()}),
               "\"h\".*finite");
  EXPECT_DEATH(ExponentialBuckets(0, 2, 3), "ExponentialBuckets");
  EXPECT_DEATH(ExponentialBuckets(1, 1, 3), "ExponentialBuckets");
  EXPECT_DEATH(ExponentialBuckets(1, 2, 0), "ExponentialBuckets");
}

constexpr char kContentType[] = "text/plain; version=0.0.4; charset=utf-8";

httplib::Client ClientFor(int port) {
  httplib::Client client("127.0.0.1", port);
  client.set_connection_timeout(5);
  client.set_read_timeout(5);
  return client;
}

TEST(MetricsHttpTest, ServesRenderOnMetrics) {
  MetricsRegistry registry;
  Counter& requests =
      registry.AddCounter("requests_total", "Requests.", {"code"}).WithLabels({"200"});
  requests.Increment(5);
  auto server = MetricsHttpServer::Start(&registry, "127.0.0.1", 0);
  ASSERT_TRUE(server.ok()) << server.status();
  ASSERT_GT((*server)->port(), 0);

  // Straight after Start: it must already be serving.
  httplib::Client client = ClientFor((*server)->port());
  httplib::Result result = client.Get("/metrics");
  ASSERT_TRUE(result) << httplib::to_string(result.error());
  EXPECT_EQ(result->status, 200);
  EXPECT_EQ(result->body, registry.Render());
  EXPECT_THAT(result->body, HasSubstr("requests_total{code=\"200\"} 5\n"));
  EXPECT_EQ(result->get_header_value("Content-Type"), kContentType);

  // Each scrape renders afresh.
  requests.Increment();
  result = client.Get("/metrics");
  ASSERT_TRUE(result) << httplib::to_string(result.error());
  EXPECT_THAT(result->body, HasSubstr("requests_total{code=\"200\"} 6\n"));
}

TEST(MetricsHttpTest, OtherPathsAre404) {
  MetricsRegistry registry;
  auto server = MetricsHttpServer::Start(&registry, "127.0.0.1", 0);
  ASSERT_TRUE(server.ok()) << server.status();
  httplib::Client client = ClientFor((*server)->port());
  for (const char* path : {"/other", "/", "/metrics/x"}) {
    httplib::Result result = client.Get(path);
    ASSERT_TRUE(result) << path << ": " << httplib::to_string(result.error());
    EXPECT_EQ(result->status, 404) << path;
  }
}

TEST(MetricsHttpTest, SecondServerOnTheSamePortFails) {
  MetricsRegistry registry;
  auto first = MetricsHttpServer::Start(&registry, "127.0.0.1", 0);
  ASSERT_TRUE(first.ok()) << first.status();
  const int port = (*first)->port();
  auto second = MetricsHttpServer::Start(&registry, "127.0.0.1", port);
  ASSERT_FALSE(second.ok());
  EXPECT_EQ(second.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_THAT(second.status().message(), HasSubstr(absl::StrCat("127.0.0.1:", port)));
}

TEST(MetricsHttpTest, StopIsIdempotentAndClosesThePort) {
  MetricsRegistry registry;
  auto server = MetricsHttpServer::Start(&registry, "127.0.0.1", 0);
  ASSERT_TRUE(server.ok()) << server.status();
  const int port = (*server)->port();
  httplib::Client client = ClientFor(port);
  ASSERT_TRUE(client.Get("/metrics"));
  (*server)->Stop();
  (*server)->Stop();
  EXPECT_FALSE(client.Get("/metrics"));

  // The port is free again for a restarted server.
  auto again = MetricsHttpServer::Start(&registry, "127.0.0.1", port);
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_TRUE(ClientFor(port).Get("/metrics"));
}  // The destructors call Stop() once more.

TEST(MetricsHttpTest, StopRightAfterStartReturns) {
  MetricsRegistry registry;
  for (int i = 0; i < 20; ++i) {
    auto server = MetricsHttpServer::Start(&registry, "127.0.0.1", 0);
    ASSERT_TRUE(server.ok()) << server.status();
    (*server)->Stop();
  }
}

TEST(MetricsHttpTest, BadPortIsAnError) {
  MetricsRegistry registry;
  EXPECT_EQ(MetricsHttpServer::Start(&registry, "127.0.0.1", 70000).status().code(),
            absl::StatusCode::kInvalidArgument);
  // TEST-NET-1: on no interface of this machine, so the bind fails without any traffic.
  auto server = MetricsHttpServer::Start(&registry, "192.0.2.1", 9);
  ASSERT_FALSE(server.ok());
  EXPECT_EQ(server.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_THAT(server.status().message(), HasSubstr("192.0.2.1:9"));
}

}  // namespace
}  // namespace diffclone::server
