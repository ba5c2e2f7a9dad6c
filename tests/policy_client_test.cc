// PolicyClient against a real policy server on a loopback port, serving the exported tiny
// parity model (tests/fixtures.md), and against a fake Policy service for what a real server
// never sends.
#include "client/policy_client.h"

#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <functional>
#include <thread>

#include <gmock/gmock.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include "client/connection.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "server/policy_server.h"
#include "tests/harness.h"

namespace diffclone::client {
namespace {

using ::testing::HasSubstr;
namespace v1 = diffclone::v1;

constexpr int kJoints = 7;

// A 64 x 48 gradient with some structure, so the encoder sees more than a flat colour.
std::vector<uint8_t> TestPixels(int width = 64, int height = 48) {
  std::vector<uint8_t> rgb(size_t(width) * height * 3);
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      uint8_t* p = &rgb[(size_t(y) * width + x) * 3];
      p[0] = uint8_t(4 * x);
      p[1] = uint8_t(5 * y);
      p[2] = uint8_t((x * y) % 256);
    }
  }
  return rgb;
}

std::vector<double> TestJoints(int n = kJoints) {
  std::vector<double> q(n);
  for (int j = 0; j < n; ++j) q[j] = 0.1 * j - 0.2;
  return q;
}

// A loopback port that refuses connections while the object lives: bound, never listening,
// so no other process can take it meanwhile.
class DeadPort {
 public:
  DeadPort() { fd_ = testing::BindLoopback(SOCK_STREAM, &port_); }
  ~DeadPort() { Release(); }
  // Frees the port for a server to take.
  void Release() {
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
  }
  int port() const { return port_; }
  std::string target() const { return absl::StrCat("127.0.0.1:", port_); }

 private:
  int fd_ = -1;
  int port_ = 0;
};

// One server for the whole suite: starting one warms the model up, which takes seconds.
class PolicyClientTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    server::ServerOptions options = diffclone::testing::TestServerOptions();
    options.batcher.max_queue_delay = std::chrono::microseconds(0);
    server_ = diffclone::testing::StartTestServer(options).release();
  }
  static void TearDownTestSuite() {
    delete server_;
    server_ = nullptr;
  }
  void SetUp() override { ASSERT_NE(server_, nullptr) << "the server did not start"; }

  static std::string Target() { return absl::StrCat("127.0.0.1:", server_->port()); }
  // DDIM with few steps: fast, and deterministic given the seed (eta 0).
  static PolicyClientOptions Options(std::optional<uint64_t> seed = 42) {
    PolicyClientOptions options;
    options.target = Target();
    options.scheduler = "ddim";
    options.num_inference_steps = 4;
    options.seed = seed;
    options.timeout = absl::Seconds(60);
    return options;
  }
  static std::unique_ptr<PolicyClient> NewClient(const PolicyClientOptions& options) {
    absl::StatusOr<std::unique_ptr<PolicyClient>> client = PolicyClient::Create(options);
    EXPECT_TRUE(client.ok()) << client.status();
    return client.ok() ? *std::move(client) : nullptr;
  }

  static server::PolicyServer* server_;
  std::vector<double> joints_ = TestJoints();
  std::vector<uint8_t> pixels_ = TestPixels();
  Observation Obs() const {
    return {.joint_positions = joints_, .image = RgbImageView{64, 48, pixels_}};
  }
};
server::PolicyServer* PolicyClientTest::server_ = nullptr;

TEST_F(PolicyClientTest, WaitForServingSucceeds) {
  std::unique_ptr<PolicyClient> client = NewClient(Options());
  ASSERT_NE(client, nullptr);
  EXPECT_TRUE(client->WaitForServing(absl::Seconds(20)).ok());
}

TEST_F(PolicyClientTest, WaitForServingTimesOutOnADeadTarget) {
  DeadPort dead;
  PolicyClientOptions options = Options();
  options.target = dead.target();
  std::unique_ptr<PolicyClient> client = NewClient(options);
  ASSERT_NE(client, nullptr);
  const absl::Time start = absl::Now();
  absl::Status s = client->WaitForServing(absl::Milliseconds(500));
  const absl::Duration took = absl::Now() - start;
  EXPECT_EQ(s.code(), absl::StatusCode::kDeadlineExceeded) << s;
  EXPECT_THAT(s.message(), HasSubstr(dead.target()));
  EXPECT_THAT(s.message(), HasSubstr("not SERVING"));
  EXPECT_GE(took, absl::Milliseconds(450));
  EXPECT_LT(took, absl::Seconds(5));
}

TEST_F(PolicyClientTest, GetModelInfoDescribesTheModel) {
  std::unique_ptr<PolicyClient> client = NewClient(Options());
  ASSERT_NE(client, nullptr);
  absl::StatusOr<v1::ModelInfo> info = client->GetModelInfo();
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->name(), "pour");
  EXPECT_EQ(info->joint_dim(), 7u);
  EXPECT_EQ(info->horizon(), 16u);
  EXPECT_EQ(info->action_dim(), 7u);
}

TEST_F(PolicyClientTest, ActReturnsAChunkOfTheModelsShape) {
  std::unique_ptr<PolicyClient> client = NewClient(Options());
  ASSERT_NE(client, nullptr);
  absl::StatusOr<ActionChunk> chunk = client->Act(Obs());
  ASSERT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(chunk->horizon, 16);
  EXPECT_EQ(chunk->action_dim, 7);
  EXPECT_EQ(chunk->execute_steps, 8);
  ASSERT_EQ(chunk->actions.size(), 16u * 7u);
  bool any_nonzero = false;
  for (float a : chunk->actions) {
    EXPECT_TRUE(std::isfinite(a));
    any_nonzero |= a != 0;
  }
  EXPECT_TRUE(any_nonzero);
  EXPECT_EQ(chunk->at(3, 5), chunk->actions[3 * 7 + 5]);
  EXPECT_EQ(chunk->at(15, 6), chunk->actions.back());
  EXPECT_EQ(chunk->seed, 42u);
  EXPECT_EQ(chunk->model, "pour");
  EXPECT_GE(chunk->batch_size, 1);
  EXPECT_GT(chunk->server_total_ms, 0);
  // The client's round trip contains the server's time.
  EXPECT_GE(chunk->latency_ms, chunk->server_total_ms);
}

// The library sends what the proto asks for: the same chunk as a hand-built request with the
// raw image, the joints, the scheduler settings and the seed.
TEST_F(PolicyClientTest, ActEqualsTheSameRequestThroughTheStub) {
  std::unique_ptr<PolicyClient> client = NewClient(Options(7));
  ASSERT_NE(client, nullptr);
  absl::StatusOr<ActionChunk> chunk = client->Act(Obs());
  ASSERT_TRUE(chunk.ok()) << chunk.status();

  v1::ActRequest request;
  for (double q : joints_) request.mutable_observation()->add_joint_positions(float(q));
  request.mutable_observation()->set_image(pixels_.data(), pixels_.size());
  request.mutable_observation()->set_image_width(64);
  request.mutable_observation()->set_image_height(48);
  request.set_scheduler(v1::SCHEDULER_DDIM);
  request.set_num_inference_steps(4);
  request.set_seed(7);
  auto stub =
      v1::Policy::NewStub(grpc::CreateChannel(Target(), grpc::InsecureChannelCredentials()));
  grpc::ClientContext context;
  auto reader = stub->Act(&context, request);
  v1::ActResponse response;
  ASSERT_TRUE(reader->Read(&response));
  ASSERT_TRUE(reader->Finish().ok());
  EXPECT_EQ(response.num_inference_steps(), 4u);
  EXPECT_EQ(chunk->actions,
            std::vector<float>(response.actions().begin(), response.actions().end()));
}

TEST_F(PolicyClientTest, FixedSeedIsReproducibleAndAdvancesPerCall) {
  std::unique_ptr<PolicyClient> first = NewClient(Options(42));
  std::unique_ptr<PolicyClient> second = NewClient(Options(42));
  ASSERT_NE(first, nullptr);
  ASSERT_NE(second, nullptr);
  absl::StatusOr<ActionChunk> a0 = first->Act(Obs());
  absl::StatusOr<ActionChunk> a1 = first->Act(Obs());
  absl::StatusOr<ActionChunk> b0 = second->Act(Obs());
  ASSERT_TRUE(a0.ok()) << a0.status();
  ASSERT_TRUE(a1.ok()) << a1.status();
  ASSERT_TRUE(b0.ok()) << b0.status();
  EXPECT_EQ(a0->seed, 42u);
  EXPECT_EQ(a1->seed, 43u);
  EXPECT_EQ(b0->seed, 42u);
  EXPECT_EQ(a0->actions, b0->actions);  // Same seed, same observation: the same chunk.
  EXPECT_NE(a0->actions, a1->actions);  // The next call's seed is the next one.
}

TEST_F(PolicyClientTest, UnsetSeedIsDrawnByTheServer) {
  std::unique_ptr<PolicyClient> client = NewClient(Options(std::nullopt));
  ASSERT_NE(client, nullptr);
  absl::StatusOr<ActionChunk> a = client->Act(Obs());
  absl::StatusOr<ActionChunk> b = client->Act(Obs());
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_NE(a->seed, b->seed);
  EXPECT_NE(a->actions, b->actions);
  // The reported seed reproduces the chunk.
  std::unique_ptr<PolicyClient> again = NewClient(Options(a->seed));
  absl::StatusOr<ActionChunk> c = again->Act(Obs());
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->actions, a->actions);
}

TEST_F(PolicyClientTest, EmbeddingInsteadOfImage) {
  std::unique_ptr<PolicyClient> client = NewClient(Options());
  ASSERT_NE(client, nullptr);
  std::vector<float> embedding(512);
  for (size_t i = 0; i < embedding.size(); ++i) embedding[i] = std::sin(0.37f * i);
  absl::StatusOr<ActionChunk> chunk =
      client->Act({.joint_positions = joints_, .embedding = embedding});
  ASSERT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(chunk->actions.size(), 16u * 7u);
  // A wrong embedding size is the server's INVALID_ARGUMENT, naming the field.
  embedding.resize(10);
  chunk = client->Act({.joint_positions = joints_, .embedding = embedding});
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kInvalidArgument) << chunk.status();
  EXPECT_THAT(chunk.status().message(), HasSubstr("observation.embedding"));
}

// ActAsync copies its inputs: the robot may overwrite its buffers at once.
TEST_F(PolicyClientTest, ActAsyncGivesWhatActGives) {
  std::unique_ptr<PolicyClient> sync_client = NewClient(Options(42));
  std::unique_ptr<PolicyClient> async_client = NewClient(Options(42));
  ASSERT_NE(sync_client, nullptr);
  ASSERT_NE(async_client, nullptr);
  absl::StatusOr<ActionChunk> expected0 = sync_client->Act(Obs());
  absl::StatusOr<ActionChunk> expected1 = sync_client->Act(Obs());
  ASSERT_TRUE(expected0.ok() && expected1.ok());

  std::future<absl::StatusOr<ActionChunk>> f0 = async_client->ActAsync(Obs());
  std::future<absl::StatusOr<ActionChunk>> f1 = async_client->ActAsync(Obs());  // Overlapping.
  std::fill(joints_.begin(), joints_.end(), 1.0);
  std::fill(pixels_.begin(), pixels_.end(), 0);
  absl::StatusOr<ActionChunk> got0 = f0.get();
  absl::StatusOr<ActionChunk> got1 = f1.get();
  ASSERT_TRUE(got0.ok()) << got0.status();
  ASSERT_TRUE(got1.ok()) << got1.status();
  EXPECT_EQ(got0->seed, 42u);  // Seeds go in call order, not completion order.
  EXPECT_EQ(got1->seed, 43u);
  // The two may have shared a batch, whose GEMM shapes can move the last bits.
  EXPECT_LE(diffclone::testing::MaxRelativeError(got0->actions, expected0->actions), 1e-5);
  EXPECT_LE(diffclone::testing::MaxRelativeError(got1->actions, expected1->actions), 1e-5);
  EXPECT_GT(diffclone::testing::MaxRelativeError(got0->actions, got1->actions), 1e-3);
}

TEST_F(PolicyClientTest, ActAsyncMayOutliveTheClient) {
  std::unique_ptr<PolicyClient> client = NewClient(Options());
  ASSERT_NE(client, nullptr);
  std::future<absl::StatusOr<ActionChunk>> f = client->ActAsync(Obs());
  client.reset();
  absl::StatusOr<ActionChunk> chunk = f.get();
  ASSERT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(chunk->actions.size(), 16u * 7u);
}

TEST_F(PolicyClientTest, EncodedImagesAreSentForTheServerToDecode) {
  std::unique_ptr<PolicyClient> client = NewClient(Options());
  ASSERT_NE(client, nullptr);
  const std::string jpeg = diffclone::testing::ReadFile(std::string(DIFFCLONE_SOURCE_DIR) +
                                                        "/tests/data/sim/pour_frame.jpg");
  ASSERT_FALSE(jpeg.empty());
  auto bytes = [](const std::string& s) {
    return std::span<const uint8_t>(reinterpret_cast<const uint8_t*>(s.data()), s.size());
  };
  absl::StatusOr<ActionChunk> chunk =
      client->Act({.joint_positions = joints_, .encoded_image = bytes(jpeg)});
  ASSERT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(chunk->actions.size(), 16u * 7u);
  const std::string garbage = "\xff\xd8 not really a JPEG";
  chunk = client->Act({.joint_positions = joints_, .encoded_image = bytes(garbage)});
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kInvalidArgument) << chunk.status();
  EXPECT_THAT(chunk.status().message(), HasSubstr("observation.image"));
}

// A Control stream answers in order what Act answers, with seeds in call order.
TEST_F(PolicyClientTest, ControlStreamGivesWhatActGivesInOrder) {
  std::unique_ptr<PolicyClient> act_client = NewClient(Options(42));
  std::unique_ptr<PolicyClient> stream_client = NewClient(Options(42));
  ASSERT_NE(act_client, nullptr);
  ASSERT_NE(stream_client, nullptr);
  std::vector<absl::StatusOr<ActionChunk>> expected;
  for (int i = 0; i < 3; ++i) expected.push_back(act_client->Act(Obs()));
  std::unique_ptr<ControlStream> stream = stream_client->OpenControl();
  std::vector<std::future<absl::StatusOr<ActionChunk>>> futures;
  for (int i = 0; i < 3; ++i) futures.push_back(stream->Send(Obs()));  // All in flight at once.
  std::fill(pixels_.begin(), pixels_.end(), 0);                        // Send copied them.
  for (int i = 0; i < 3; ++i) {
    absl::StatusOr<ActionChunk> got = futures[i].get();
    ASSERT_TRUE(got.ok()) << got.status();
    ASSERT_TRUE(expected[i].ok());
    EXPECT_EQ(got->seed, 42u + i);
    EXPECT_GT(got->latency_ms, 0);
    EXPECT_LE(diffclone::testing::MaxRelativeError(got->actions, expected[i]->actions), 1e-5);
  }
  EXPECT_EQ(stream->streams_opened(), 1);
}

// The server refuses a request by ending the stream; the next Send opens a new one.
TEST_F(PolicyClientTest, ControlStreamCarriesOnAfterARefusedRequest) {
  std::unique_ptr<PolicyClient> client = NewClient(Options());
  ASSERT_NE(client, nullptr);
  std::unique_ptr<ControlStream> stream = client->OpenControl();
  std::vector<double> short_joints = {0.1, 0.2};
  absl::StatusOr<ActionChunk> refused =
      stream->Send({.joint_positions = short_joints, .image = RgbImageView{64, 48, pixels_}}).get();
  EXPECT_EQ(refused.status().code(), absl::StatusCode::kInvalidArgument) << refused.status();
  EXPECT_THAT(refused.status().message(), HasSubstr("observation.joint_positions"));
  absl::StatusOr<ActionChunk> next = stream->Send(Obs()).get();
  ASSERT_TRUE(next.ok()) << next.status();
  EXPECT_EQ(stream->streams_opened(), 2);
}

// A robot's stream survives the server being restarted under it.
TEST(ControlStreamTest, ReopensWhenTheServerComesBack) {
  DeadPort reserved;
  const int port = reserved.port();
  reserved.Release();
  auto start = [&] {
    server::ServerOptions options = diffclone::testing::TestServerOptions();
    options.port = port;
    return diffclone::testing::StartTestServer(options);
  };
  std::unique_ptr<server::PolicyServer> server = start();
  ASSERT_NE(server, nullptr);
  auto client = PolicyClient::Create({.target = absl::StrCat("127.0.0.1:", port),
                                      .scheduler = "ddim",
                                      .num_inference_steps = 2,
                                      .timeout = absl::Seconds(30)});
  ASSERT_TRUE(client.ok());
  std::unique_ptr<ControlStream> stream = (*client)->OpenControl();
  std::vector<double> joints = TestJoints();
  std::vector<uint8_t> pixels = TestPixels();
  const Observation obs{.joint_positions = joints, .image = RgbImageView{64, 48, pixels}};
  absl::StatusOr<ActionChunk> first = stream->Send(obs).get();
  ASSERT_TRUE(first.ok()) << first.status();
  server->Drain(absl::Milliseconds(100));
  server.reset();
  absl::StatusOr<ActionChunk> lost = stream->Send(obs).get();
  EXPECT_EQ(lost.status().code(), absl::StatusCode::kUnavailable) << lost.status();
  server = start();
  ASSERT_NE(server, nullptr);
  // The channel reconnects on its own backoff (at most 1 s between attempts), so how many
  // Sends fail before one is answered is scheduling; what is behaviour is that one is, by this
  // stream object, on a stream it opened again. The 60 s bound only stops a hung test.
  absl::StatusOr<ActionChunk> back = absl::UnavailableError("not tried");
  for (const absl::Time give_up = absl::Now() + absl::Seconds(60);
       !back.ok() && absl::Now() < give_up;) {
    back = stream->Send(obs).get();
    if (!back.ok()) {
      EXPECT_EQ(back.status().code(), absl::StatusCode::kUnavailable) << back.status();
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
  }
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->horizon, first->horizon);
  EXPECT_EQ(back->actions.size(), first->actions.size());
  // The first stream broke with the server; answering now took at least one more. (Whether
  // the Send during the outage opened one too depends on when its reader saw the break.)
  EXPECT_GE(stream->streams_opened(), 2);
}

// A Control service that reads requests and never answers.
class SilentControl final : public v1::Policy::Service {
 public:
  grpc::Status Control(grpc::ServerContext* context,
                       grpc::ServerReaderWriter<v1::ActResponse, v1::ActRequest>* stream) override {
    for (v1::ActRequest request; stream->Read(&request);) {
    }
    return context->IsCancelled() ? grpc::Status::CANCELLED : grpc::Status::OK;
  }
};

TEST(ControlStreamTest, ARequestNotAnsweredInTimeIsDeadlineExceeded) {
  SilentControl service;
  int port = 0;
  grpc::ServerBuilder builder;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
  builder.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  auto client = PolicyClient::Create(
      {.target = absl::StrCat("127.0.0.1:", port), .timeout = absl::Milliseconds(300)});
  ASSERT_TRUE(client.ok());
  std::unique_ptr<ControlStream> stream = (*client)->OpenControl();
  std::vector<double> joints = TestJoints();
  std::vector<uint8_t> pixels = TestPixels();
  const auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<ActionChunk> chunk =
      stream->Send({.joint_positions = joints, .image = RgbImageView{64, 48, pixels}}).get();
  const double waited =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kDeadlineExceeded) << chunk.status();
  EXPECT_GE(waited, 0.25);
  EXPECT_LT(waited, 10.0);
  stream.reset();
  server->Shutdown(std::chrono::system_clock::now());
}

TEST_F(PolicyClientTest, WrongJointCountIsInvalidArgumentNamingTheField) {
  std::unique_ptr<PolicyClient> client = NewClient(Options());
  ASSERT_NE(client, nullptr);
  joints_.pop_back();
  absl::StatusOr<ActionChunk> chunk = client->Act(Obs());
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kInvalidArgument) << chunk.status();
  EXPECT_THAT(chunk.status().message(), HasSubstr("observation.joint_positions"));
  EXPECT_THAT(chunk.status().message(), HasSubstr("Act on " + Target()));
  // The same through ActAsync.
  chunk = client->ActAsync(Obs()).get();
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kInvalidArgument) << chunk.status();
}

TEST_F(PolicyClientTest, UnknownModelIsNotFound) {
  PolicyClientOptions options = Options();
  options.model = "scoop";
  std::unique_ptr<PolicyClient> client = NewClient(options);
  ASSERT_NE(client, nullptr);
  absl::StatusOr<ActionChunk> chunk = client->Act(Obs());
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kNotFound) << chunk.status();
  EXPECT_THAT(chunk.status().message(), HasSubstr("scoop"));
  absl::StatusOr<v1::ModelInfo> info = client->GetModelInfo();
  EXPECT_EQ(info.status().code(), absl::StatusCode::kNotFound) << info.status();
  EXPECT_THAT(info.status().message(), HasSubstr("GetModelInfo on " + Target()));
}

TEST_F(PolicyClientTest, DeadTargetIsUnavailable) {
  DeadPort dead;
  PolicyClientOptions options = Options();
  options.target = dead.target();
  options.timeout = absl::Seconds(2);
  std::unique_ptr<PolicyClient> client = NewClient(options);
  ASSERT_NE(client, nullptr);
  absl::StatusOr<ActionChunk> chunk = client->Act(Obs());
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kUnavailable) << chunk.status();
  EXPECT_THAT(chunk.status().message(), HasSubstr("Act on " + dead.target()));
  absl::StatusOr<v1::ModelInfo> info = client->GetModelInfo();
  EXPECT_EQ(info.status().code(), absl::StatusCode::kUnavailable) << info.status();
  EXPECT_THAT(info.status().message(), HasSubstr("GetModelInfo on " + dead.target()));
}

// Checks only the client can make, before anything is sent (and without using up a seed).
TEST_F(PolicyClientTest, BadObservationIsRefusedLocally) {
  std::unique_ptr<PolicyClient> client = NewClient(Options(42));
  ASSERT_NE(client, nullptr);
  std::vector<float> embedding(512, 0.0f);
  struct Case {
    const char* name;
    Observation obs;
    const char* message;
  };
  const Case cases[] = {
      {"neither", {.joint_positions = joints_}, "neither"},
      {"both",
       {.joint_positions = joints_, .image = RgbImageView{64, 48, pixels_}, .embedding = embedding},
       "not both"},
      {"empty image",
       {.joint_positions = joints_, .image = RgbImageView{0, 0, {}}},
       "observation.image: 0 x 0"},
      {"short buffer",
       {.joint_positions = joints_, .image = RgbImageView{64, 49, pixels_}},
       "observation.image: RGB8 of 64 x 49 needs 9408 bytes, got 9216"},
  };
  for (const Case& c : cases) {
    absl::StatusOr<ActionChunk> chunk = client->Act(c.obs);
    EXPECT_EQ(chunk.status().code(), absl::StatusCode::kInvalidArgument) << c.name;
    EXPECT_THAT(chunk.status().message(), HasSubstr(c.message)) << c.name;
  }
  absl::StatusOr<ActionChunk> chunk = client->Act(Obs());
  ASSERT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(chunk->seed, 42u);
}

TEST(PolicyClientOptionsTest, BadOptionsAreRefusedNamingTheOption) {
  const std::pair<std::function<void(PolicyClientOptions*)>, const char*> cases[] = {
      {[](PolicyClientOptions* o) { o->target = ""; }, "target"},
      {[](PolicyClientOptions* o) { o->scheduler = "dpm"; }, "scheduler: 'dpm'"},
      {[](PolicyClientOptions* o) { o->num_inference_steps = -1; }, "num_inference_steps"},
      {[](PolicyClientOptions* o) { o->timeout = absl::ZeroDuration(); }, "timeout"},
      {[](PolicyClientOptions* o) { o->timeout = absl::InfiniteDuration(); }, "timeout"},
  };
  for (const auto& [edit, message] : cases) {
    PolicyClientOptions options{.target = "127.0.0.1:1"};
    edit(&options);
    absl::StatusOr<std::unique_ptr<PolicyClient>> client = PolicyClient::Create(options);
    EXPECT_EQ(client.status().code(), absl::StatusCode::kInvalidArgument) << message;
    EXPECT_THAT(client.status().message(), HasSubstr(message));
  }
  EXPECT_TRUE(PolicyClient::Create({.target = "127.0.0.1:1", .scheduler = "DDIM"}).ok());
  EXPECT_TRUE(PolicyClient::Create({.target = "127.0.0.1:1", .scheduler = "ddpm"}).ok());
}

// A Policy service that answers Act with whatever the test sets.
class FakePolicy final : public v1::Policy::Service {
 public:
  std::vector<v1::ActResponse> responses;
  grpc::Status Act(grpc::ServerContext*, const v1::ActRequest*,
                   grpc::ServerWriter<v1::ActResponse>* writer) override {
    for (const v1::ActResponse& r : responses) writer->Write(r);
    return grpc::Status::OK;
  }
};

// FakePolicy on a loopback port (0: any), with or without the standard health service.
class FakeServer {
 public:
  explicit FakeServer(bool with_health, int port = 0) {
    // A process-wide switch, read when a server is built (PolicyServer::Start sets it too).
    grpc::EnableDefaultHealthCheckService(with_health);
    grpc::ServerBuilder builder;
    builder.AddListeningPort(absl::StrCat("127.0.0.1:", port), grpc::InsecureServerCredentials(),
                             &port_);
    builder.RegisterService(&service_);
    server_ = builder.BuildAndStart();
    EXPECT_NE(server_, nullptr);
    if (server_ != nullptr && with_health) SetServing(false);
  }
  ~FakeServer() {
    if (server_ != nullptr) server_->Shutdown(std::chrono::system_clock::now());
  }
  void SetServing(bool serving) {
    server_->GetHealthCheckService()->SetServingStatus("diffclone.v1.Policy", serving);
  }
  bool ok() const { return server_ != nullptr; }
  std::string target() const { return absl::StrCat("127.0.0.1:", port_); }
  FakePolicy& service() { return service_; }

 private:
  FakePolicy service_;
  std::unique_ptr<grpc::Server> server_;
  int port_ = 0;
};

std::unique_ptr<PolicyClient> ClientFor(const std::string& target) {
  absl::StatusOr<std::unique_ptr<PolicyClient>> client =
      PolicyClient::Create({.target = target, .timeout = absl::Seconds(20)});
  EXPECT_TRUE(client.ok()) << client.status();
  return client.ok() ? *std::move(client) : nullptr;
}

// WaitForServing keeps polling while the server warms up (NOT_SERVING) and returns once it
// serves.
TEST(WaitForServingTest, WaitsThroughNotServing) {
  FakeServer server(/*with_health=*/true);
  ASSERT_TRUE(server.ok());
  std::unique_ptr<PolicyClient> client = ClientFor(server.target());
  ASSERT_NE(client, nullptr);
  std::future<absl::Status> waited =
      std::async(std::launch::async, [&] { return client->WaitForServing(absl::Seconds(60)); });
  ASSERT_EQ(waited.wait_for(std::chrono::milliseconds(500)), std::future_status::timeout);
  server.SetServing(true);
  ASSERT_EQ(waited.wait_for(std::chrono::seconds(2)), std::future_status::ready);
  EXPECT_TRUE(waited.get().ok());
}

// The robot starts first, and fails to connect for a while: it finds the server soon after it
// comes up, thanks to the client's short reconnect backoff. gRPC's default backoff grows
// 1.6x per failure from 1 s (up to 120 s): after 6 s of failures its next try is 2-4 s away.
TEST(WaitForServingTest, FindsALateServerWithinASecondOrSo) {
  DeadPort port;
  std::unique_ptr<PolicyClient> client = ClientFor(port.target());
  ASSERT_NE(client, nullptr);
  std::future<absl::Status> waited =
      std::async(std::launch::async, [&] { return client->WaitForServing(absl::Seconds(60)); });
  ASSERT_EQ(waited.wait_for(std::chrono::seconds(6)), std::future_status::timeout);
  port.Release();
  FakeServer server(/*with_health=*/true, port.port());
  ASSERT_TRUE(server.ok());
  server.SetServing(true);
  const auto up = std::chrono::steady_clock::now();
  ASSERT_EQ(waited.wait_for(std::chrono::seconds(10)), std::future_status::ready);
  const std::chrono::duration<double> found = std::chrono::steady_clock::now() - up;
  EXPECT_TRUE(waited.get().ok());
  EXPECT_LT(found.count(), 2.0) << "seconds from the server's start to WaitForServing's return";
}

TEST(WaitForServingTest, NoHealthServiceIsUnimplementedAtOnce) {
  FakeServer server(/*with_health=*/false);
  ASSERT_TRUE(server.ok());
  std::unique_ptr<PolicyClient> client = ClientFor(server.target());
  ASSERT_NE(client, nullptr);
  const absl::Time start = absl::Now();
  absl::Status s = client->WaitForServing(absl::Seconds(30));
  EXPECT_EQ(s.code(), absl::StatusCode::kUnimplemented) << s;
  EXPECT_THAT(s.message(), HasSubstr(server.target()));
  EXPECT_LT(absl::Now() - start, absl::Seconds(10));
}

class FakeServerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    ASSERT_TRUE(server_.ok());
    client_ = ClientFor(server_.target());
    ASSERT_NE(client_, nullptr);
  }
  static v1::ActResponse Good() {
    v1::ActResponse r;
    r.set_horizon(2);
    r.set_action_dim(3);
    r.set_execute_steps(1);
    for (int i = 0; i < 6; ++i) r.add_actions(0.5f * i);
    r.set_seed(9);
    r.set_batch_size(4);
    r.mutable_timings()->set_total_ms(1.5);
    r.set_model("fake");
    return r;
  }
  absl::StatusOr<ActionChunk> Act() {
    return client_->Act({.joint_positions = joints_, .embedding = embedding_});
  }

  FakeServer server_{/*with_health=*/false};
  std::unique_ptr<PolicyClient> client_;
  std::vector<double> joints_ = TestJoints();
  std::vector<float> embedding_ = std::vector<float>(4, 0.0f);
};

TEST_F(FakeServerTest, AWellFormedResponseIsPassedOn) {
  server_.service().responses = {Good()};
  absl::StatusOr<ActionChunk> chunk = Act();
  ASSERT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(chunk->horizon, 2);
  EXPECT_EQ(chunk->action_dim, 3);
  EXPECT_EQ(chunk->execute_steps, 1);
  EXPECT_EQ(chunk->at(1, 2), 2.5f);
  EXPECT_EQ(chunk->seed, 9u);
  EXPECT_EQ(chunk->batch_size, 4);
  EXPECT_EQ(chunk->server_total_ms, 1.5);
  EXPECT_EQ(chunk->model, "fake");
}

TEST_F(FakeServerTest, AMalformedResponseIsInternalNamingTheField) {
  struct Case {
    const char* name;
    std::function<void(std::vector<v1::ActResponse>*)> edit;
    const char* message;
  };
  const Case cases[] = {
      {"short actions", [](auto* r) { (*r)[0].mutable_actions()->RemoveLast(); },
       "actions has 5 values, horizon x action_dim is 2 x 3"},
      {"no horizon", [](auto* r) { (*r)[0].set_horizon(0); }, "horizon is 0"},
      {"no action_dim", [](auto* r) { (*r)[0].set_action_dim(0); }, "action_dim is 0"},
      {"execute_steps past horizon", [](auto* r) { (*r)[0].set_execute_steps(3); },
       "execute_steps is 3"},
      {"no execute_steps", [](auto* r) { (*r)[0].set_execute_steps(0); }, "execute_steps is 0"},
      {"NaN", [](auto* r) { (*r)[0].set_actions(4, std::nanf("")); }, "actions[4] is nan"},
      {"no response", [](auto* r) { r->clear(); }, "0 responses"},
      {"two responses", [](auto* r) { r->push_back(Good()); }, "2 responses"},
  };
  for (const Case& c : cases) {
    server_.service().responses = {Good()};
    c.edit(&server_.service().responses);
    absl::StatusOr<ActionChunk> chunk = Act();
    EXPECT_EQ(chunk.status().code(), absl::StatusCode::kInternal) << c.name;
    EXPECT_THAT(chunk.status().message(), HasSubstr("Act on " + server_.target())) << c.name;
    EXPECT_THAT(chunk.status().message(), HasSubstr(c.message)) << c.name;
  }
}

// The retry policy every PolicyClient channel has (ApplyRetryPolicy): against a service that
// fails the first attempts of each call as told, and counts the attempts.
class FlakyPolicy final : public v1::Policy::Service {
 public:
  int fail_first = 0;         // Attempts that end UNAVAILABLE.
  bool answer_first = false;  // Whether those send a response before failing.
  std::atomic<int> attempts{0};

  grpc::Status Act(grpc::ServerContext*, const v1::ActRequest*,
                   grpc::ServerWriter<v1::ActResponse>* writer) override {
    v1::ActResponse response;
    if (++attempts <= fail_first) {
      response.set_model("partial");
      if (answer_first) writer->Write(response);
      return grpc::Status(grpc::StatusCode::UNAVAILABLE, "flaky");
    }
    response.set_model("pour");
    writer->Write(response);
    return grpc::Status::OK;
  }
  grpc::Status GetModelInfo(grpc::ServerContext*, const v1::GetModelInfoRequest*,
                            v1::ModelInfo* info) override {
    if (++attempts <= fail_first) return grpc::Status(grpc::StatusCode::UNAVAILABLE, "flaky");
    info->set_name("pour");
    return grpc::Status::OK;
  }
};

class FlakyHealth final : public grpc::health::v1::Health::Service {
 public:
  std::atomic<int> attempts{0};
  grpc::Status Check(grpc::ServerContext*, const grpc::health::v1::HealthCheckRequest*,
                     grpc::health::v1::HealthCheckResponse*) override {
    ++attempts;
    return grpc::Status(grpc::StatusCode::UNAVAILABLE, "flaky");
  }
};

class RetryPolicyTest : public ::testing::Test {
 protected:
  void SetUp() override {
    grpc::EnableDefaultHealthCheckService(false);  // FlakyHealth stands in for it.
    grpc::ServerBuilder builder;
    builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port_);
    builder.RegisterService(&policy_);
    builder.RegisterService(&health_);
    server_ = builder.BuildAndStart();
    ASSERT_NE(server_, nullptr);
    grpc::ChannelArguments args;
    ApplyRetryPolicy(&args);
    channel_ = grpc::CreateCustomChannel(absl::StrCat("127.0.0.1:", port_),
                                         grpc::InsecureChannelCredentials(), args);
  }
  void TearDown() override {
    if (server_ != nullptr) server_->Shutdown(std::chrono::system_clock::now());
  }
  // One Act call: the models of the responses received, and the status.
  std::pair<std::vector<std::string>, grpc::Status> Act() {
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
    auto reader = v1::Policy::NewStub(channel_)->Act(&context, v1::ActRequest());
    std::vector<std::string> models;
    for (v1::ActResponse r; reader->Read(&r);) models.push_back(r.model());
    return {models, reader->Finish()};
  }

  FlakyPolicy policy_;
  FlakyHealth health_;
  int port_ = 0;
  std::unique_ptr<grpc::Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
};

TEST_F(RetryPolicyTest, AFailureBeforeAnyAnswerIsRetried) {
  policy_.fail_first = 2;
  auto [models, status] = Act();
  EXPECT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(models, std::vector<std::string>{"pour"});
  EXPECT_EQ(policy_.attempts, 3);
}

TEST_F(RetryPolicyTest, AtMostThreeAttempts) {
  policy_.fail_first = 10;
  auto [models, status] = Act();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAVAILABLE);
  EXPECT_TRUE(models.empty());
  EXPECT_EQ(policy_.attempts, 3);
}

// Once a response has arrived the call is the client's: never repeated, never answered twice.
TEST_F(RetryPolicyTest, AFailureAfterAnAnswerIsNotRetried) {
  policy_.fail_first = 1;
  policy_.answer_first = true;
  auto [models, status] = Act();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAVAILABLE);
  EXPECT_EQ(models, std::vector<std::string>{"partial"});
  EXPECT_EQ(policy_.attempts, 1);
}

TEST_F(RetryPolicyTest, HealthChecksAreNotRetried) {
  grpc::ClientContext context;
  grpc::health::v1::HealthCheckResponse response;
  const grpc::Status status = grpc::health::v1::Health::NewStub(channel_)->Check(
      &context, grpc::health::v1::HealthCheckRequest(), &response);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAVAILABLE);
  EXPECT_EQ(health_.attempts, 1);
}

TEST_F(RetryPolicyTest, PolicyClientChannelsHaveIt) {
  policy_.fail_first = 1;
  auto client = PolicyClient::Create({.target = absl::StrCat("127.0.0.1:", port_)});
  ASSERT_TRUE(client.ok()) << client.status();
  absl::StatusOr<v1::ModelInfo> info = (*client)->GetModelInfo();
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->name(), "pour");
  EXPECT_EQ(policy_.attempts, 2);
}

}  // namespace
}  // namespace diffclone::client
