// Replica discovery through DNS (docs/deploy.md, "Load balancing"): round-robin clients of a
// headless Service see the pods that existed when they resolved the name, and resolve it again
// only when a connection ends. The server's --max_connection_age ends connections on purpose.
// Here the Service is a DNS server of the test's own (answering A queries for any name with
// the addresses it is given; gRPC's c-ares resolver takes a DNS server in the target's
// authority, dns://127.0.0.1:PORT/policy.test:P), and the replicas are real policy servers on
// 127.0.0.2 and 127.0.0.3 (all of 127.0.0.0/8 is loopback on Linux), on the same port as pods
// behind one Service are.
#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "absl/time/clock.h"
#include "absl/time/time.h"
#include "client/connection.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "server/policy_server.h"
#include "tests/harness.h"

namespace diffclone {
namespace {

using server::PolicyServer;
using server::ServerOptions;
using v1::ActRequest;
using v1::ActResponse;

// An authoritative DNS server on 127.0.0.1 (UDP) that answers every A query with the current
// addresses (TTL 0) and every other query (AAAA, TXT) with no records.
class FakeDns {
 public:
  FakeDns() {
    fd_ = testing::BindLoopback(SOCK_DGRAM, &port_);
    thread_ = std::thread([this] { Serve(); });
  }
  ~FakeDns() {
    stop_ = true;
    thread_.join();
    ::close(fd_);
  }
  int port() const { return port_; }
  void SetAddresses(std::vector<std::string> ips) {
    std::lock_guard<std::mutex> lock(mu_);
    ips_ = std::move(ips);
  }
  int a_queries() const { return a_queries_; }

 private:
  void Serve() {
    while (!stop_) {
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, 50) <= 0) continue;
      uint8_t q[512];
      sockaddr_in from{};
      socklen_t from_len = sizeof(from);
      const ssize_t n =
          ::recvfrom(fd_, q, sizeof(q), 0, reinterpret_cast<sockaddr*>(&from), &from_len);
      if (n < 12) continue;
      // The question: labels up to the zero byte, then QTYPE and QCLASS.
      size_t end = 12;
      while (end < size_t(n) && q[end] != 0) end += 1 + q[end];
      end += 5;
      if (end > size_t(n)) continue;
      const int qtype = (q[end - 4] << 8) | q[end - 3];
      std::vector<std::string> ips;
      if (qtype == 1) {
        ++a_queries_;
        std::lock_guard<std::mutex> lock(mu_);
        ips = ips_;
      }
      std::vector<uint8_t> r(q, q + end);
      r[2] = 0x85;         // QR, authoritative, recursion desired.
      r[3] = 0x80;         // Recursion available, NOERROR.
      r[4] = 0, r[5] = 1;  // One question.
      r[6] = 0, r[7] = uint8_t(ips.size());
      for (int i = 8; i < 12; ++i) r[i] = 0;
      for (const std::string& ip : ips) {
        // The question's name (a pointer to offset 12), A, IN, TTL 0, 4 bytes of address.
        const uint8_t head[] = {0xc0, 0x0c, 0, 1, 0, 1, 0, 0, 0, 0, 0, 4};
        r.insert(r.end(), std::begin(head), std::end(head));
        in_addr a{};
        ::inet_pton(AF_INET, ip.c_str(), &a);
        const auto* b = reinterpret_cast<const uint8_t*>(&a.s_addr);
        r.insert(r.end(), b, b + 4);
      }
      ::sendto(fd_, r.data(), r.size(), 0, reinterpret_cast<sockaddr*>(&from), from_len);
    }
  }

  int fd_ = -1;
  int port_ = 0;
  std::thread thread_;
  std::atomic<bool> stop_{false};
  std::atomic<int> a_queries_{0};
  std::mutex mu_;
  std::vector<std::string> ips_;
};

std::unique_ptr<PolicyServer> StartReplica(const std::string& host, int port,
                                           const std::string& model_file, absl::Duration age,
                                           absl::Duration grace = absl::InfiniteDuration()) {
  ServerOptions options = testing::TestServerOptions({testing::TinyModel(model_file)});
  options.host = host;
  options.port = port;
  options.threads = 1;
  options.batcher.max_queue_delay = std::chrono::microseconds(0);
  options.max_connection_age = age;
  options.max_connection_age_grace = grace;
  return testing::StartTestServer(options);
}

ActRequest SmallRequest() {
  ActRequest r;
  for (int j = 0; j < 7; ++j) r.mutable_observation()->add_joint_positions(0.1f * j);
  for (int i = 0; i < 512; ++i) r.mutable_observation()->add_embedding(0.01f * (i % 13));
  r.set_scheduler(v1::SCHEDULER_DDIM);
  r.set_num_inference_steps(2);
  r.set_seed(1);
  return r;
}

// One Act call: the serving model's name, or "error: ..." when the call failed.
std::string ActModel(v1::Policy::Stub& stub) {
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
  std::unique_ptr<grpc::ClientReader<ActResponse>> reader = stub.Act(&context, SmallRequest());
  ActResponse response;
  std::string model;
  while (reader->Read(&response)) model = response.model();
  const grpc::Status status = reader->Finish();
  if (!status.ok()) return absl::StrCat("error: ", status.error_message());
  return model;
}

std::string Describe(const std::map<std::string, int>& seen) {
  std::string out;
  for (const auto& [model, count] : seen) absl::StrAppend(&out, " [", model, "] x", count);
  return out;
}

// Two replicas behind one name: "pour" on 127.0.0.2 and "scoop" on 127.0.0.3, both on one
// port, both with connections aged out after `age`. The name first resolves to the first only.
class DiscoveryTest : public ::testing::Test {
 protected:
  void StartReplicas(absl::Duration age) {
    first_ = StartReplica("127.0.0.2", 0, "model.bin", age);
    ASSERT_NE(first_, nullptr);
    second_ = StartReplica("127.0.0.3", first_->port(), "model_scoop.bin", age);
    ASSERT_NE(second_, nullptr);
    dns_.SetAddresses({"127.0.0.2"});
    grpc::ChannelArguments args;
    args.SetLoadBalancingPolicyName("round_robin");
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    // gRPC resolves a name at most every 30 s by default; the ages here are seconds.
    args.SetInt(GRPC_ARG_DNS_MIN_TIME_BETWEEN_RESOLUTIONS_MS, 100);
    client::ApplyRetryPolicy(&args);  // As every PolicyClient's channel.
    channel_ = grpc::CreateCustomChannel(
        absl::StrCat("dns://127.0.0.1:", dns_.port(), "/policy.test:", first_->port()),
        grpc::InsecureChannelCredentials(), args);
    stub_ = v1::Policy::NewStub(channel_);
  }

  // Calls every 20 ms for `span`, or until `stop_at` answers: how often each model answered.
  std::map<std::string, int> CallFor(absl::Duration span, const std::string& stop_at = "") {
    std::map<std::string, int> seen;
    const absl::Time end = absl::Now() + span;
    while (absl::Now() < end) {
      const std::string model = ActModel(*stub_);
      ++seen[model];
      if (model == stop_at) break;
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    return seen;
  }

  FakeDns dns_;
  std::unique_ptr<PolicyServer> first_, second_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::Policy::Stub> stub_;
};

TEST_F(DiscoveryTest, ANewReplicaGetsCallsWithinTheConnectionAge) {
  ASSERT_NO_FATAL_FAILURE(StartReplicas(absl::Seconds(1)));
  ASSERT_EQ(ActModel(*stub_), "pour");  // Connected, after the first lookup.
  // Over a few ages the connection to the first is aged out and remade; no call fails.
  const int queries_before = dns_.a_queries();
  std::map<std::string, int> seen = CallFor(absl::Seconds(2.5));
  EXPECT_EQ(seen.size(), 1u) << "only the first replica is in DNS:" << Describe(seen);
  EXPECT_GT(seen["pour"], 10);
  EXPECT_GT(dns_.a_queries(), queries_before) << "aged-out connections make clients resolve";

  // The second replica joins the Service: it is found once the connection ages out.
  dns_.SetAddresses({"127.0.0.2", "127.0.0.3"});
  const absl::Time joined = absl::Now();
  seen = CallFor(absl::Seconds(20), "scoop");
  const absl::Duration found_after = absl::Now() - joined;
  for (const auto& [model, count] : seen) {
    EXPECT_TRUE(model == "pour" || model == "scoop") << model << " (" << count << " calls)";
  }
  ASSERT_EQ(seen["scoop"], 1) << "the second replica got no call within 20 s";
  std::printf("second replica found after %.2f s (connection age 1 s +-10%%)\n",
              absl::ToDoubleSeconds(found_after));
  // From then on calls alternate between the two.
  seen.clear();
  for (int i = 0; i < 12; ++i) ++seen[ActModel(*stub_)];
  EXPECT_GE(seen["pour"], 3);
  EXPECT_GE(seen["scoop"], 3);
  EXPECT_EQ(seen.size(), 2u) << "no call failed:" << Describe(seen);
}

TEST_F(DiscoveryTest, WithoutAConnectionAgeClientsKeepTheReplicasTheyResolved) {
  ASSERT_NO_FATAL_FAILURE(StartReplicas(absl::InfiniteDuration()));
  // (How many calls fit in a span is the machine's load; that they all reach "pour" is not.)
  std::map<std::string, int> before = CallFor(absl::Milliseconds(300));
  EXPECT_EQ(before.size(), 1u) << Describe(before);
  EXPECT_GT(before["pour"], 0);
  dns_.SetAddresses({"127.0.0.2", "127.0.0.3"});
  // Three times the age the other test finds the second replica within.
  std::map<std::string, int> seen = CallFor(absl::Seconds(3));
  EXPECT_EQ(seen.size(), 1u) << Describe(seen);
  EXPECT_GT(seen["pour"], 10);
  EXPECT_EQ(seen.count("scoop"), 0u);
}

// Connections aged out ten times a second under four clients calling back to back: with the
// client library's retry policy no call fails. (Without it gRPC 1.51 fails about one call in
// a few thousand here with "GOAWAY received": a call that starts as the GOAWAY arrives. That
// is too rare for this test to notice a missing policy every time; policy_client_test's
// RetryPolicyTest checks the policy itself.)
TEST(ConnectionAgeTest, NoCallIsLostWhileConnectionsAgeOut) {
  std::unique_ptr<PolicyServer> server =
      StartReplica("127.0.0.1", 0, "model.bin", absl::Milliseconds(100));
  ASSERT_NE(server, nullptr);
  grpc::ChannelArguments args;
  client::ApplyRetryPolicy(&args);
  auto stub = v1::Policy::NewStub(grpc::CreateCustomChannel(
      absl::StrCat("127.0.0.1:", server->port()), grpc::InsecureChannelCredentials(), args));
  std::atomic<int> ok{0};
  std::mutex mu;
  std::map<std::string, int> failed;
  std::vector<std::thread> clients;
  const absl::Time end = absl::Now() + absl::Seconds(4);
  for (int t = 0; t < 4; ++t) {
    clients.emplace_back([&] {
      while (absl::Now() < end) {
        const std::string model = ActModel(*stub);
        if (model == "pour") {
          ++ok;
        } else {
          std::lock_guard<std::mutex> lock(mu);
          ++failed[model];
        }
      }
    });
  }
  for (std::thread& c : clients) c.join();
  std::printf("%d calls over about 40 connection ages\n", ok.load());
  EXPECT_GT(ok.load(), 100);
  EXPECT_TRUE(failed.empty()) << Describe(failed);
}

// A robot's Control stream runs for its whole session: the aged-out connection it is on
// stays open under it (the grace is infinite by default) while new calls use a new one.
TEST(ConnectionAgeTest, ControlStreamsOutliveTheConnectionAge) {
  std::unique_ptr<PolicyServer> server =
      StartReplica("127.0.0.1", 0, "model.bin", absl::Milliseconds(300));
  ASSERT_NE(server, nullptr);
  auto channel = grpc::CreateChannel(absl::StrCat("127.0.0.1:", server->port()),
                                     grpc::InsecureChannelCredentials());
  auto stub = v1::Policy::NewStub(channel);
  grpc::ClientContext context;
  auto stream = stub->Control(&context);
  for (int i = 0; i < 15; ++i) {  // 1.5 s: five connection ages.
    ASSERT_TRUE(stream->Write(SmallRequest())) << "request " << i;
    ActResponse response;
    ASSERT_TRUE(stream->Read(&response)) << "request " << i;
    EXPECT_EQ(response.request_index(), uint64_t(i));
    if (i == 7) {
      EXPECT_EQ(ActModel(*stub), "pour") << "a new call beside the stream";
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  stream->WritesDone();
  const grpc::Status status = stream->Finish();
  EXPECT_TRUE(status.ok()) << status.error_message();
}

// With a finite --max_connection_age_grace the stream is cut once the grace is over.
TEST(ConnectionAgeTest, AFiniteGraceEndsStreamsThatOutliveIt) {
  std::unique_ptr<PolicyServer> server =
      StartReplica("127.0.0.1", 0, "model.bin", absl::Milliseconds(300), absl::Milliseconds(300));
  ASSERT_NE(server, nullptr);
  auto stub = v1::Policy::NewStub(grpc::CreateChannel(absl::StrCat("127.0.0.1:", server->port()),
                                                      grpc::InsecureChannelCredentials()));
  grpc::ClientContext context;
  auto stream = stub->Control(&context);
  const absl::Time start = absl::Now();
  int answered = 0;
  while (absl::Now() - start < absl::Seconds(10)) {
    ActResponse response;
    if (!stream->Write(SmallRequest()) || !stream->Read(&response)) break;
    ++answered;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  const absl::Duration lasted = absl::Now() - start;
  const grpc::Status status = stream->Finish();
  EXPECT_FALSE(status.ok());
  EXPECT_GT(answered, 0);
  // Age (300 ms +-10%) plus grace (300 ms), with room for a slow machine.
  EXPECT_LT(lasted, absl::Seconds(5)) << answered << " answered";
}

TEST(ConnectionAgeTest, BadValuesAreRefusedNamingTheFlag) {
  ServerOptions options = testing::TestServerOptions();
  options.max_connection_age = absl::ZeroDuration();
  absl::StatusOr<std::unique_ptr<PolicyServer>> server = PolicyServer::Start(options);
  ASSERT_FALSE(server.ok());
  EXPECT_NE(server.status().message().find("--max_connection_age "), std::string::npos)
      << server.status();
  options.max_connection_age = absl::Seconds(1);
  options.max_connection_age_grace = absl::Seconds(-1);
  server = PolicyServer::Start(options);
  ASSERT_FALSE(server.ok());
  EXPECT_NE(server.status().message().find("--max_connection_age_grace"), std::string::npos)
      << server.status();
}

}  // namespace
}  // namespace diffclone
