// The server's metrics as a scrape sees them: every series docs/api.md promises, with its
// labels and values, served over real HTTP by the endpoint the server starts.
#include "server/metrics_http.h"

#include <regex>
#include <set>
#include <string>

#include "absl/strings/str_cat.h"
#include "common/file.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "server/server_metrics.h"
#include "tests/test_util.h"

// Last: <resolv.h>, which httplib includes, defines macros that break other headers.
#include <httplib.h>

namespace diffclone::server {
namespace {

using ::diffclone::testing::TcpExchange;
using ::testing::HasSubstr;

httplib::Client ClientFor(int port) {
  httplib::Client client("127.0.0.1", port);
  client.set_connection_timeout(5);
  client.set_read_timeout(5);
  return client;
}

std::string Scrape(int port) {
  httplib::Result result = ClientFor(port).Get("/metrics");
  if (!result) return absl::StrCat("scrape failed: ", httplib::to_string(result.error()));
  if (result->status != 200) return absl::StrCat("scrape answered ", result->status);
  return result->body;
}

TEST(ServerMetricsTest, ServesEverySeriesWithItsLabelsAndValues) {
  ServerMetrics metrics;
  ServerMetrics::ModelMetrics pour = metrics.ForModel("pour");
  metrics.CountRequest("Act", "OK");
  metrics.CountRequest("Act", "OK");
  metrics.CountRequest("Control", "RESOURCE_EXHAUSTED");
  metrics.AddModel("pour", "3", "toto_pour", "bf16");
  metrics.SetReady(true);
  metrics.active_streams().Increment();
  metrics.active_streams().Increment();
  metrics.active_streams().Decrement();
  pour.queue_seconds->Observe(0.00015);  // Between the first two bounds, 100 us and 200 us.
  pour.batch_size->Observe(3);
  pour.batch_size->Observe(8);  // On a bound: "le" is inclusive.
  pour.samples->Increment(11);
  pour.queue_depth->Set(4);

  auto endpoint = MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", 0);
  ASSERT_TRUE(endpoint.ok()) << endpoint.status();
  ASSERT_GT((*endpoint)->port(), 0);
  // Straight after Start: it must already be serving.
  const std::string text = Scrape((*endpoint)->port());

  for (const char* line : {
           "diffclone_requests_total{code=\"OK\",method=\"Act\"} 2\n",
           "diffclone_requests_total{code=\"RESOURCE_EXHAUSTED\",method=\"Control\"} 1\n",
           "diffclone_model_info{dtype=\"bf16\",model=\"pour\",task=\"toto_pour\",version=\"3\"} "
           "1\n",
           "diffclone_ready 1\n",
           "diffclone_control_streams 1\n",
           "diffclone_queue_seconds_bucket{model=\"pour\",le=\"0.0001\"} 0\n",
           "diffclone_queue_seconds_bucket{model=\"pour\",le=\"0.0002\"} 1\n",
           "diffclone_queue_seconds_count{model=\"pour\"} 1\n",
           "diffclone_batch_size_bucket{model=\"pour\",le=\"4\"} 1\n",
           "diffclone_batch_size_bucket{model=\"pour\",le=\"8\"} 2\n",
           "diffclone_batch_size_bucket{model=\"pour\",le=\"+Inf\"} 2\n",
           "diffclone_batch_size_sum{model=\"pour\"} 11\n",
           "diffclone_samples_total{model=\"pour\"} 11\n",
           "diffclone_queue_depth{model=\"pour\"} 4\n",
           "diffclone_decode_seconds_count{model=\"pour\"} 0\n",
           "diffclone_encode_seconds_count{model=\"pour\"} 0\n",
           "diffclone_denoise_seconds_count{model=\"pour\"} 0\n",
           "diffclone_request_seconds_count{model=\"pour\"} 0\n",
       }) {
    EXPECT_THAT(text, HasSubstr(line));
  }
  // The latency buckets reach a DDPM-100 batch of 64 (~26 s).
  EXPECT_THAT(text,
              HasSubstr("diffclone_request_seconds_bucket{model=\"pour\",le=\"26.2144\"} 0\n"));
  EXPECT_THAT(metrics.Render(), HasSubstr("# TYPE diffclone_batch_size histogram\n"));

  // Each scrape reads the values afresh.
  metrics.CountRequest("Act", "OK");
  EXPECT_THAT(Scrape((*endpoint)->port()),
              HasSubstr("diffclone_requests_total{code=\"OK\",method=\"Act\"} 3\n"));
}

// The table in docs/api.md "Metrics" and the server agree: every metric it names is served,
// with the type it says, and the server serves no diffclone_ metric the table leaves out.
TEST(ServerMetricsTest, DocsNameEveryMetric) {
  absl::StatusOr<std::string> docs =
      ReadWholeFile(std::string(DIFFCLONE_SOURCE_DIR) + "/docs/api.md");
  ASSERT_TRUE(docs.ok()) << docs.status();
  const std::string& api = *docs;
  const std::regex row(R"(\| `(diffclone_[a-z_]+)[^`]*` \| (counter|gauge|histogram) \|)");
  std::set<std::string> documented;

  ServerMetrics metrics;
  metrics.ForModel("pour");
  metrics.CountRequest("Act", "OK");
  metrics.AddModel("pour", "1", "t", "fp32");
  const std::string text = metrics.Render();
  for (auto it = std::sregex_iterator(api.begin(), api.end(), row); it != std::sregex_iterator();
       ++it) {
    const std::string name = (*it)[1], type = (*it)[2];
    documented.insert(name);
    EXPECT_THAT(text, HasSubstr(absl::StrCat("# TYPE ", name, " ", type, "\n")));
  }
  EXPECT_EQ(documented.size(), 17u);
  const std::regex type_line(R"(# TYPE (diffclone_[a-z_]+) )");
  for (auto it = std::sregex_iterator(text.begin(), text.end(), type_line);
       it != std::sregex_iterator(); ++it) {
    EXPECT_TRUE(documented.count((*it)[1])) << (*it)[1] << " is served but not in docs/api.md";
  }
}

TEST(MetricsHttpTest, OtherPathsAre404) {
  ServerMetrics metrics;
  auto endpoint = MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", 0);
  ASSERT_TRUE(endpoint.ok()) << endpoint.status();
  httplib::Client client = ClientFor((*endpoint)->port());
  for (const char* path : {"/other", "/", "/metric"}) {
    httplib::Result result = client.Get(path);
    ASSERT_TRUE(result) << path << ": " << httplib::to_string(result.error());
    EXPECT_EQ(result->status, 404) << path;
  }
}

// A scraper port is reachable by anything on the network: a request that announces a body,
// whatever its size, is refused before any of it is read, and only GET and HEAD are served.
TEST(MetricsHttpTest, RequestsWithABodyAreRefusedAtOnce) {
  ServerMetrics metrics;
  auto endpoint = MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", 0);
  ASSERT_TRUE(endpoint.ok()) << endpoint.status();
  const int port = (*endpoint)->port();
  // Headers only: the 100 GB never come. The answer must not wait for them (httplib's read
  // timeout is 5 s; this waits 30 s for the endpoint to answer and close).
  const std::string huge = TcpExchange(
      port, "POST /metrics HTTP/1.1\r\nHost: x\r\nContent-Length: 100000000000\r\n\r\n", 30);
  EXPECT_THAT(huge, ::testing::StartsWith("HTTP/1.1 413"));
  EXPECT_THAT(huge, HasSubstr("takes no request body"));
  const std::string chunked = TcpExchange(
      port, "GET /metrics HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n", 30);
  EXPECT_THAT(chunked, ::testing::StartsWith("HTTP/1.1 413"));
  const std::string put =
      TcpExchange(port, "PUT /metrics HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\nab", 30);
  EXPECT_THAT(put, ::testing::StartsWith("HTTP/1.1 413"));
  const std::string del = TcpExchange(port, "DELETE /metrics HTTP/1.1\r\nHost: x\r\n\r\n", 30);
  EXPECT_THAT(del, ::testing::StartsWith("HTTP/1.1 405"));
  EXPECT_THAT(del, HasSubstr("Allow: GET, HEAD"));
  // Scrapes are still served, one per connection.
  const std::string get = TcpExchange(port, "GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n", 30);
  EXPECT_THAT(get, ::testing::StartsWith("HTTP/1.1 200"));
  EXPECT_THAT(get, HasSubstr("diffclone_ready 0\n"));
  EXPECT_THAT(Scrape(port), HasSubstr("diffclone_ready 0\n"));
}

TEST(MetricsHttpTest, SecondServerOnTheSamePortFails) {
  ServerMetrics metrics;
  auto first = MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", 0);
  ASSERT_TRUE(first.ok()) << first.status();
  const int port = (*first)->port();
  auto second = MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", port);
  ASSERT_FALSE(second.ok());
  EXPECT_EQ(second.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_THAT(second.status().message(), HasSubstr(absl::StrCat("127.0.0.1:", port)));
  // The first one still serves.
  EXPECT_THAT(Scrape(port), HasSubstr("diffclone_ready 0\n"));
}

TEST(MetricsHttpTest, StopIsIdempotentAndClosesThePort) {
  ServerMetrics metrics;
  auto endpoint = MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", 0);
  ASSERT_TRUE(endpoint.ok()) << endpoint.status();
  const int port = (*endpoint)->port();
  ASSERT_THAT(Scrape(port), HasSubstr("diffclone_ready"));
  (*endpoint)->Stop();
  (*endpoint)->Stop();
  EXPECT_FALSE(ClientFor(port).Get("/metrics"));

  // The port is free again for a restarted server.
  auto again = MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", port);
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_THAT(Scrape(port), HasSubstr("diffclone_ready"));
}  // The destructors stop once more.

TEST(MetricsHttpTest, OutlivesTheMetricsThatMadeIt) {
  std::unique_ptr<MetricsHttpServer> endpoint;
  {
    ServerMetrics metrics;
    metrics.SetReady(true);
    auto started = MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", 0);
    ASSERT_TRUE(started.ok()) << started.status();
    endpoint = *std::move(started);
  }
  EXPECT_THAT(Scrape(endpoint->port()), HasSubstr("diffclone_ready 1\n"));
}

TEST(MetricsHttpTest, BadAddressesAreErrorsNamingThem) {
  ServerMetrics metrics;
  EXPECT_EQ(MetricsHttpServer::Start(metrics.registry(), "127.0.0.1", 70000).status().code(),
            absl::StatusCode::kInvalidArgument);
  // TEST-NET-1: on no interface of this machine, so the bind fails without any traffic.
  auto endpoint = MetricsHttpServer::Start(metrics.registry(), "192.0.2.1", 9);
  ASSERT_FALSE(endpoint.ok());
  EXPECT_EQ(endpoint.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_THAT(endpoint.status().message(), HasSubstr("192.0.2.1:9"));
}

}  // namespace
}  // namespace diffclone::server
