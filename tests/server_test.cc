// The policy server end to end: a real gRPC server on a loopback port, serving the exported
// tiny parity model (tests/fixtures.md), called through the generated stubs.
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <limits>
#include <map>
#include <mutex>
#include <thread>

#include <gmock/gmock.h>
#include <google/protobuf/util/json_util.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "client/loadgen/load_runner.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "server/policy_server.h"
#include "tests/harness.h"
#include "tests/reflection_call.h"

// Last: <resolv.h>, which httplib includes, defines a macro `_res` that breaks Eigen's headers.
#include <httplib.h>

namespace diffclone::server {

// gtest prints the mode (in failures, and after each case's name), not its bytes.
void PrintTo(BatchingMode mode, std::ostream* out) { *out << BatchingModeName(mode); }

namespace {

using diffclone::testing::ReadFile;
using diffclone::testing::TinyModel;
using diffclone::testing::WaitFor;
using diffclone::v1::ActRequest;
using diffclone::v1::ActResponse;
namespace v1 = diffclone::v1;

constexpr int kJoints = 7;
constexpr int kChunk = 16 * 7;

std::string Photo(const std::string& name) {
  return std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/photos/" + name;
}

ActRequest ImageRequest(uint64_t seed) {
  ActRequest r;
  for (int j = 0; j < kJoints; ++j) r.mutable_observation()->add_joint_positions(0.1f * j);
  r.mutable_observation()->set_image(ReadFile(Photo("rocket.jpg")));
  r.set_scheduler(v1::SCHEDULER_DDIM);
  r.set_num_inference_steps(10);
  r.set_seed(seed);
  return r;
}

ActRequest EmbeddingRequest(uint64_t seed, int embedding_dim = 512) {
  ActRequest r;
  for (int j = 0; j < kJoints; ++j) r.mutable_observation()->add_joint_positions(-0.05f * j);
  for (int i = 0; i < embedding_dim; ++i) {
    r.mutable_observation()->add_embedding(std::sin(0.37f * i));
  }
  r.set_scheduler(v1::SCHEDULER_DDIM);
  r.set_num_inference_steps(4);
  r.set_seed(seed);
  return r;
}

struct ActResult {
  grpc::Status status;
  std::vector<ActResponse> responses;
};

ActResult CallAct(v1::Policy::Stub& stub, const ActRequest& request,
                  std::chrono::milliseconds timeout = std::chrono::seconds(60),
                  grpc::ClientContext* context = nullptr) {
  grpc::ClientContext own;
  if (context == nullptr) context = &own;
  context->set_deadline(std::chrono::system_clock::now() + timeout);
  ActResult result;
  std::unique_ptr<grpc::ClientReader<ActResponse>> reader = stub.Act(context, request);
  ActResponse response;
  while (reader->Read(&response)) result.responses.push_back(response);
  result.status = reader->Finish();
  return result;
}

// Every case runs in both batching modes (docs/architecture.md, "Batching").
class ServerTest : public ::testing::TestWithParam<BatchingMode> {
 protected:
  void StartServer(ServerOptions options) {
    options.port = 0;
    options.host = "127.0.0.1";
    options.batcher.batching = GetParam();
    if (options.metrics_port != -1) options.metrics_port = 0;
    server_ = diffclone::testing::StartTestServer(options);
    ASSERT_NE(server_, nullptr);
    channel_ = grpc::CreateChannel(absl::StrCat("127.0.0.1:", server_->port()),
                                   grpc::InsecureChannelCredentials());
    stub_ = v1::Policy::NewStub(channel_);
  }
  void StartTiny(int max_batch_size = 8, int delay_us = 2000, int max_queue = 256) {
    ServerOptions options;
    options.weights = {TinyModel()};
    options.batcher.max_batch_size = max_batch_size;
    options.batcher.max_queue_delay = std::chrono::microseconds(delay_us);
    options.batcher.max_queue = max_queue;
    StartServer(options);
  }
  ModelBatcher& Batcher() { return *server_->registry().models().front()->batcher; }
  // Serves `*wide`, 64 samples of DDIM-20 (the whole set at max_batch_size 64), and returns
  // the server's mean U-Net pass so far in ms, as /metrics has it (0 if the call failed).
  double MeasurePassAt64Rows(ActRequest* wide) {
    *wide = EmbeddingRequest(1);
    wide->set_num_samples(64);
    wide->set_num_inference_steps(20);
    const ActResult result = CallAct(*stub_, *wide);
    EXPECT_TRUE(result.status.ok()) << result.status.error_message();
    if (!result.status.ok()) return 0;
    return 1e3 * Metric("diffclone_unet_pass_seconds_sum{model=\"pour\"}") /
           Metric("diffclone_unet_pass_seconds_count{model=\"pour\"}");
  }
  std::string Metrics() {
    httplib::Client http("127.0.0.1", server_->metrics_port());
    httplib::Result res = http.Get("/metrics");
    if (!res || res->status != 200) return "";
    return res->body;
  }
  // The value of one exposition line `series value`, or NaN when absent.
  double Metric(const std::string& series) {
    const std::string text = Metrics();
    const size_t at = text.find(series + " ");
    if (at == std::string::npos) return std::nan("");
    return std::stod(text.substr(at + series.size() + 1));
  }

  std::unique_ptr<PolicyServer> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::Policy::Stub> stub_;
};

// What only step batching does (deadlines shorten its schedules).
class StepServerTest : public ServerTest {};

TEST_P(ServerTest, ModelInfoDescribesTheModel) {
  StartTiny();
  grpc::ClientContext context;
  v1::GetModelInfoRequest request;
  v1::ModelInfo info;
  ASSERT_TRUE(stub_->GetModelInfo(&context, request, &info).ok());
  EXPECT_EQ(info.name(), "pour");
  EXPECT_TRUE(info.is_default());
  EXPECT_EQ(info.joint_dim(), 7u);
  EXPECT_EQ(info.embedding_dim(), 512u);
  EXPECT_TRUE(info.has_encoder());
  EXPECT_EQ(info.encoder(), "resnet18");
  EXPECT_EQ(info.horizon(), 16u);
  EXPECT_EQ(info.action_dim(), 7u);
  EXPECT_EQ(info.execute_steps(), 8u);
  EXPECT_EQ(info.default_scheduler(), v1::SCHEDULER_DDPM);
  EXPECT_EQ(info.default_num_inference_steps(), 50u);
  EXPECT_EQ(info.num_train_timesteps(), 100u);
  EXPECT_EQ(info.weights_dtype(), "f32");
  EXPECT_GT(info.unet_parameters(), 0u);
  EXPECT_EQ(info.max_batch_size(), 8u);
  EXPECT_EQ(info.encoder_precision(), "f32");  // An f32 file: the parity mode.
  EXPECT_EQ(info.unet_precision(), "f32/f32");
  EXPECT_EQ(info.batching(), BatchingModeName(GetParam()));

  grpc::ClientContext list_context;
  v1::ListModelsResponse list;
  ASSERT_TRUE(stub_->ListModels(&list_context, v1::ListModelsRequest(), &list).ok());
  ASSERT_EQ(list.models_size(), 1);
  EXPECT_EQ(list.models(0).name(), "pour");
}

TEST_P(ServerTest, HealthIsServingAfterStart) {
  StartTiny();
  auto health = grpc::health::v1::Health::NewStub(channel_);
  for (const std::string service : {"", "diffclone.v1.Policy"}) {
    grpc::ClientContext context;
    grpc::health::v1::HealthCheckRequest request;
    request.set_service(service);
    grpc::health::v1::HealthCheckResponse response;
    ASSERT_TRUE(health->Check(&context, request, &response).ok()) << service;
    EXPECT_EQ(response.status(), grpc::health::v1::HealthCheckResponse::SERVING) << service;
  }
  EXPECT_EQ(Metric("diffclone_ready"), 1);
}

// Server reflection answers list_services with our service and health, as grpcurl and ghz
// ask it (tests/reflection_call.h).
TEST_P(ServerTest, ReflectionListsTheServices) {
  StartTiny();
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
  std::string response;
  grpc::Status status = testing::ListServices(channel_, &context, &response);
  EXPECT_NE(response.find("diffclone.v1.Policy"), std::string::npos);
  EXPECT_NE(response.find("grpc.health.v1.Health"), std::string::npos);
  EXPECT_TRUE(status.ok()) << status.error_message();
}

// The server's chunk for an image and a seed is the CLI's: same decoder, encoder and noise.
TEST_P(ServerTest, ActWithSeedEqualsDiffcloneInfer) {
  StartTiny();
  ActRequest request = ImageRequest(11);
  request.mutable_observation()->set_timestamp_ns(123456789);
  ActResult result = CallAct(*stub_, request);
  ASSERT_TRUE(result.status.ok()) << result.status.error_message();
  ASSERT_EQ(result.responses.size(), 1u);
  const ActResponse& r = result.responses[0];
  EXPECT_EQ(r.horizon(), 16u);
  EXPECT_EQ(r.action_dim(), 7u);
  EXPECT_EQ(r.execute_steps(), 8u);
  ASSERT_EQ(r.actions_size(), kChunk);
  EXPECT_EQ(r.model(), "pour");
  EXPECT_EQ(r.model_version(), server_->registry().models()[0]->policy->config().version);
  EXPECT_EQ(r.seed(), 11u);
  EXPECT_EQ(r.scheduler(), v1::SCHEDULER_DDIM);
  EXPECT_EQ(r.num_inference_steps(), 10u);
  EXPECT_EQ(r.batch_size(), 1u);
  EXPECT_EQ(r.observation_timestamp_ns(), 123456789);
  EXPECT_GT(r.timings().encode_ms(), 0);
  EXPECT_GT(r.timings().denoise_ms(), 0);
  EXPECT_GE(r.timings().total_ms(), r.timings().denoise_ms());

  const diffclone::testing::ProgramResult cli_run = diffclone::testing::RunProgram(
      diffclone::testing::BinaryPath("model/diffclone_infer") + " --weights " + TinyModel() +
      " --image " + Photo("rocket.jpg") +
      " --joints 0,0.1,0.2,0.3,0.4,0.5,0.6 --scheduler ddim --steps 10 --seed 11");
  ASSERT_EQ(cli_run.exit_code, 0) << cli_run.output;
  const std::string& out = cli_run.output;
  const nlohmann::json cli = nlohmann::json::parse(out);
  std::vector<float> expected;
  for (const auto& row : cli["actions"]) {
    for (float v : row) expected.push_back(v);
  }
  ASSERT_EQ(expected.size(), size_t(kChunk));
  const std::vector<float> actual(r.actions().begin(), r.actions().end());
  EXPECT_LE(diffclone::testing::MaxRelativeError(actual, expected), 1e-5);
}

TEST_P(ServerTest, ActStreamsEverySampleWithItsSeed) {
  StartTiny();
  ActRequest request = EmbeddingRequest(100);
  request.set_num_samples(3);
  ActResult result = CallAct(*stub_, request);
  ASSERT_TRUE(result.status.ok()) << result.status.error_message();
  ASSERT_EQ(result.responses.size(), 3u);
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(result.responses[i].sample_index(), uint32_t(i));
    EXPECT_EQ(result.responses[i].seed(), 100u + i);
  }
  // Different seeds, different chunks; sample 1 is what seed 101 alone gives.
  EXPECT_NE(result.responses[0].actions(0), result.responses[1].actions(0));
  ActResult alone = CallAct(*stub_, EmbeddingRequest(101));
  ASSERT_TRUE(alone.status.ok());
  const std::vector<float> a(result.responses[1].actions().begin(),
                             result.responses[1].actions().end());
  const std::vector<float> b(alone.responses[0].actions().begin(),
                             alone.responses[0].actions().end());
  EXPECT_LE(diffclone::testing::MaxRelativeError(a, b), 1e-5);
}

TEST_P(ServerTest, UnsetSeedIsDrawnAndReported) {
  StartTiny();
  ActRequest request = EmbeddingRequest(0);
  request.clear_seed();
  ActResult first = CallAct(*stub_, request);
  ActResult second = CallAct(*stub_, request);
  ASSERT_TRUE(first.status.ok() && second.status.ok());
  EXPECT_NE(first.responses[0].seed(), second.responses[0].seed());
  // The reported seed reproduces the chunk.
  ActResult again = CallAct(*stub_, EmbeddingRequest(first.responses[0].seed()));
  ASSERT_TRUE(again.status.ok());
  EXPECT_EQ(again.responses[0].actions(5), first.responses[0].actions(5));
}

TEST_P(ServerTest, InitialNoiseIsUsed) {
  StartTiny();
  ActRequest a = EmbeddingRequest(1), b = EmbeddingRequest(2);
  for (int i = 0; i < kChunk; ++i) {
    a.add_initial_noise(std::cos(0.1f * i));
    b.add_initial_noise(std::cos(0.1f * i));
  }
  a.set_scheduler(v1::SCHEDULER_DDIM);  // eta 0: only x_T is random.
  b.set_scheduler(v1::SCHEDULER_DDIM);
  ActResult ra = CallAct(*stub_, a), rb = CallAct(*stub_, b);
  ASSERT_TRUE(ra.status.ok() && rb.status.ok());
  for (int i = 0; i < kChunk; ++i) {
    ASSERT_EQ(ra.responses[0].actions(i), rb.responses[0].actions(i)) << i;
  }
}

// Continuing the motion: a request's prefix is the start of its chunk, inside a batch next to
// requests without one, and the same seed gives the same chunk alone and batched.
TEST_P(ServerTest, PrefixActionsBeginTheChunkInsideABatch) {
  StartTiny(/*max_batch_size=*/8, /*delay_us=*/200000);
  constexpr int kRows = 4, kDim = 7;
  std::vector<float> prefix;
  for (int i = 0; i < kRows * kDim; ++i) prefix.push_back(0.3f * std::sin(0.5f * i));
  auto prefixed = [&](uint64_t seed) {
    ActRequest r = EmbeddingRequest(seed);
    for (float v : prefix) r.add_prefix_actions(v);
    return r;
  };
  for (v1::Scheduler scheduler : {v1::SCHEDULER_DDIM, v1::SCHEDULER_DDPM}) {
    SCOPED_TRACE(v1::Scheduler_Name(scheduler));
    ActRequest with = prefixed(11), without = EmbeddingRequest(12);
    with.set_scheduler(scheduler);
    without.set_scheduler(scheduler);
    ActResult batched_with, batched_without;
    std::thread other([&] { batched_without = CallAct(*stub_, without); });
    batched_with = CallAct(*stub_, with);
    other.join();
    ASSERT_TRUE(batched_with.status.ok()) << batched_with.status.error_message();
    ASSERT_TRUE(batched_without.status.ok()) << batched_without.status.error_message();
    const ActResponse& r = batched_with.responses.at(0);
    EXPECT_EQ(r.batch_size(), 2u);  // Both in one U-Net pass (the 200 ms window).
    for (int i = 0; i < kRows * kDim; ++i) {
      EXPECT_NEAR(r.actions(i), prefix[i], 1e-5) << i;
    }
    ActResult alone = CallAct(*stub_, with);
    ASSERT_TRUE(alone.status.ok());
    EXPECT_EQ(alone.responses.at(0).batch_size(), 1u);
    for (int i = 0; i < kChunk; ++i) {
      EXPECT_NEAR(alone.responses[0].actions(i), r.actions(i), 1e-5) << i;
    }
  }
  v1::ModelInfo info;
  grpc::ClientContext context;
  ASSERT_TRUE(stub_->GetModelInfo(&context, v1::GetModelInfoRequest(), &info).ok());
  EXPECT_TRUE(info.supports_prefix_actions());
}

TEST_P(ServerTest, ControlAnswersEachAskingRequestInOrder) {
  StartTiny();
  grpc::ClientContext context;
  auto stream = stub_->Control(&context);
  ActRequest first = EmbeddingRequest(1);
  first.mutable_observation()->set_timestamp_ns(10);
  ActRequest observe = EmbeddingRequest(2);
  observe.set_observe_only(true);
  ActRequest third = ImageRequest(3);
  third.set_num_samples(2);
  third.mutable_observation()->set_timestamp_ns(30);
  ASSERT_TRUE(stream->Write(first));
  ASSERT_TRUE(stream->Write(observe));
  ASSERT_TRUE(stream->Write(third));
  std::vector<ActResponse> responses;
  ActResponse response;
  for (int i = 0; i < 3 && stream->Read(&response); ++i) responses.push_back(response);
  stream->WritesDone();
  EXPECT_FALSE(stream->Read(&response));
  grpc::Status status = stream->Finish();
  ASSERT_TRUE(status.ok()) << status.error_message();
  ASSERT_EQ(responses.size(), 3u);
  EXPECT_EQ(responses[0].request_index(), 0u);
  EXPECT_EQ(responses[0].observation_timestamp_ns(), 10);
  EXPECT_EQ(responses[1].request_index(), 2u);
  EXPECT_EQ(responses[1].sample_index(), 0u);
  EXPECT_EQ(responses[2].request_index(), 2u);
  EXPECT_EQ(responses[2].sample_index(), 1u);
  EXPECT_EQ(responses[2].observation_timestamp_ns(), 30);
  for (const ActResponse& r : responses) EXPECT_EQ(r.actions_size(), kChunk);
}

TEST_P(ServerTest, ControlEndsWithTheFieldOfABadRequest) {
  StartTiny();
  grpc::ClientContext context;
  auto stream = stub_->Control(&context);
  ASSERT_TRUE(stream->Write(EmbeddingRequest(1)));
  ActResponse response;
  ASSERT_TRUE(stream->Read(&response));
  ActRequest bad = EmbeddingRequest(2);
  bad.mutable_observation()->add_joint_positions(0);
  stream->Write(bad);
  EXPECT_FALSE(stream->Read(&response));
  grpc::Status status = stream->Finish();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(status.error_message().find("request 1: observation.joint_positions"),
            std::string::npos)
      << status.error_message();
}

// 32 robots at once: every call succeeds and the batcher puts several in one batch.
TEST_P(ServerTest, ConcurrentClientsAreBatched) {
  StartTiny(/*max_batch_size=*/8, /*delay_us=*/5000);
  constexpr int kClients = 32, kCallsEach = 3;
  std::atomic<int> failures{0}, max_batch{0};
  std::vector<std::thread> clients;
  for (int c = 0; c < kClients; ++c) {
    clients.emplace_back([&, c] {
      auto stub = v1::Policy::NewStub(channel_);
      for (int k = 0; k < kCallsEach; ++k) {
        ActRequest request = c % 4 == 0 ? ImageRequest(c) : EmbeddingRequest(c);
        request.set_scheduler(v1::SCHEDULER_DDIM);
        request.set_num_inference_steps(4);
        ActResult result = CallAct(*stub, request);
        if (!result.status.ok() || result.responses.size() != 1 ||
            result.responses[0].actions_size() != kChunk) {
          ++failures;
          continue;
        }
        int b = int(result.responses[0].batch_size()), seen = max_batch.load();
        while (b > seen && !max_batch.compare_exchange_weak(seen, b)) {
        }
      }
    });
  }
  for (auto& t : clients) t.join();
  EXPECT_EQ(failures.load(), 0);
  EXPECT_GT(max_batch.load(), 1);
  EXPECT_LE(max_batch.load(), 8);
  const std::string metrics = Metrics();
  EXPECT_EQ(Metric("diffclone_requests_total{code=\"OK\",method=\"Act\"}"), kClients * kCallsEach)
      << metrics;
  EXPECT_EQ(Metric("diffclone_samples_total{model=\"pour\"}"), kClients * kCallsEach);
  // Fewer batches than samples: some ran together.
  EXPECT_LT(Metric("diffclone_batch_size_count{model=\"pour\"}"), kClients * kCallsEach);
  EXPECT_LT(Metric("diffclone_batch_size_bucket{model=\"pour\",le=\"1\"}"),
            Metric("diffclone_batch_size_count{model=\"pour\"}"));
}

struct BadCase {
  std::string name;
  std::function<void(ActRequest*)> mutate;
  grpc::StatusCode code;
  std::string field;  // The error message must contain this.
};

TEST_P(ServerTest, BadInputGetsAClearErrorAndTheServerKeepsServing) {
  StartTiny();
  const std::vector<BadCase> cases = {
      {"too few joints",
       [](ActRequest* r) { r->mutable_observation()->mutable_joint_positions()->RemoveLast(); },
       grpc::INVALID_ARGUMENT, "observation.joint_positions: got 6 values"},
      {"NaN joint",
       [](ActRequest* r) {
         r->mutable_observation()->set_joint_positions(2, std::numeric_limits<float>::quiet_NaN());
       },
       grpc::INVALID_ARGUMENT, "observation.joint_positions[2]"},
      {"Inf embedding",
       [](ActRequest* r) {
         r->mutable_observation()->clear_image();
         for (int i = 0; i < 512; ++i) r->mutable_observation()->add_embedding(0);
         r->mutable_observation()->set_embedding(7, std::numeric_limits<float>::infinity());
       },
       grpc::INVALID_ARGUMENT, "observation.embedding[7]"},
      {"short embedding",
       [](ActRequest* r) {
         r->mutable_observation()->clear_image();
         r->mutable_observation()->add_embedding(1);
       },
       grpc::INVALID_ARGUMENT, "observation.embedding: got 1 values"},
      {"image and embedding",
       [](ActRequest* r) {
         for (int i = 0; i < 512; ++i) r->mutable_observation()->add_embedding(0);
       },
       grpc::INVALID_ARGUMENT, "not both"},
      {"empty image", [](ActRequest* r) { r->mutable_observation()->clear_image(); },
       grpc::INVALID_ARGUMENT, "observation.image is empty"},
      {"not an image", [](ActRequest* r) { r->mutable_observation()->set_image("hello robot"); },
       grpc::INVALID_ARGUMENT, "observation.image"},
      {"absurd raw size",
       [](ActRequest* r) {
         r->mutable_observation()->set_image_width(100000);
         r->mutable_observation()->set_image_height(100000);
       },
       grpc::INVALID_ARGUMENT, "observation.image: 100000 x 100000"},
      {"raw size mismatch",
       [](ActRequest* r) {
         r->mutable_observation()->set_image(std::string(100, '\0'));
         r->mutable_observation()->set_image_width(10);
         r->mutable_observation()->set_image_height(10);
       },
       grpc::INVALID_ARGUMENT, "needs 300 bytes, got 100"},
      {"sliver of an image",
       [](ActRequest* r) {
         r->mutable_observation()->set_image(std::string(129 * 3, '\x40'));
         r->mutable_observation()->set_image_width(1);
         r->mutable_observation()->set_image_height(129);
       },
       grpc::INVALID_ARGUMENT, "too elongated for the encoder"},
      {"width without height", [](ActRequest* r) { r->mutable_observation()->set_image_width(10); },
       grpc::INVALID_ARGUMENT, "observation.image_width and observation.image_height"},
      {"unknown model", [](ActRequest* r) { r->set_model("scoop"); }, grpc::NOT_FOUND,
       "model: no model named 'scoop' (loaded: pour)"},
      {"too many samples", [](ActRequest* r) { r->set_num_samples(65); }, grpc::INVALID_ARGUMENT,
       "num_samples: 65"},
      {"too many steps", [](ActRequest* r) { r->set_num_inference_steps(101); },
       grpc::INVALID_ARGUMENT, "num_inference_steps: 101"},
      {"eta above 1", [](ActRequest* r) { r->set_eta(1.5f); }, grpc::INVALID_ARGUMENT, "eta = 1.5"},
      {"unknown scheduler", [](ActRequest* r) { r->set_scheduler(static_cast<v1::Scheduler>(7)); },
       grpc::INVALID_ARGUMENT, "scheduler: unknown value 7"},
      {"wrong noise size", [](ActRequest* r) { r->add_initial_noise(0.5f); },
       grpc::INVALID_ARGUMENT, "initial_noise: got 1 values, expected 112"},
      {"prefix not whole rows",
       [](ActRequest* r) {
         for (int i = 0; i < 10; ++i) r->add_prefix_actions(0.1f);
       },
       grpc::INVALID_ARGUMENT, "prefix_actions: 10 values are not whole rows of action_dim 7"},
      {"prefix longer than the horizon",
       [](ActRequest* r) {
         for (int i = 0; i < 17 * 7; ++i) r->add_prefix_actions(0.1f);
       },
       grpc::INVALID_ARGUMENT, "at most the horizon's 16 rows"},
      {"NaN in the prefix",
       [](ActRequest* r) {
         for (int i = 0; i < 2 * 7; ++i) r->add_prefix_actions(0.1f);
         r->set_prefix_actions(9, std::numeric_limits<float>::quiet_NaN());
       },
       grpc::INVALID_ARGUMENT, "prefix_actions[1, 2] is not finite"},
      {"soft rows beyond the prefix",
       [](ActRequest* r) {
         for (int i = 0; i < 2 * 7; ++i) r->add_prefix_actions(0.1f);
         r->set_soft_overlap_steps(3);
       },
       grpc::INVALID_ARGUMENT, "soft_overlap_steps: 3 is not in [0, 2]"},
  };
  for (const BadCase& c : cases) {
    ActRequest request = ImageRequest(1);
    c.mutate(&request);
    ActResult result = CallAct(*stub_, request);
    EXPECT_EQ(result.status.error_code(), c.code)
        << c.name << ": " << result.status.error_message();
    EXPECT_NE(result.status.error_message().find(c.field), std::string::npos)
        << c.name << ": " << result.status.error_message();
    EXPECT_TRUE(result.responses.empty()) << c.name;
  }
  ActResult good = CallAct(*stub_, ImageRequest(2));
  EXPECT_TRUE(good.status.ok()) << good.status.error_message();
  EXPECT_GE(Metric("diffclone_requests_total{code=\"INVALID_ARGUMENT\",method=\"Act\"}"), 14);
}

// A JPEG whose header is fine but whose data is not fails alone, in the batcher; the request
// batched with it gets its chunk.
TEST_P(ServerTest, CorruptImageFailsOnlyItsOwnRequest) {
  StartTiny(/*max_batch_size=*/8, /*delay_us=*/200000);
  std::string corrupt = ReadFile(Photo("rocket.jpg"));
  ASSERT_GT(corrupt.size(), 2000u);
  corrupt.resize(1000);  // Header kept, scan data cut.
  ActRequest bad = ImageRequest(1);
  bad.mutable_observation()->set_image(corrupt);
  ActResult bad_result, good_result;
  std::thread t([&] { bad_result = CallAct(*stub_, bad); });
  std::thread u([&] { good_result = CallAct(*stub_, ImageRequest(2)); });
  t.join();
  u.join();
  EXPECT_TRUE(good_result.status.ok()) << good_result.status.error_message();
  EXPECT_EQ(bad_result.status.error_code(), grpc::INVALID_ARGUMENT);
  EXPECT_NE(bad_result.status.error_message().find("observation.image"), std::string::npos)
      << bad_result.status.error_message();
  EXPECT_TRUE(bad_result.responses.empty());
  std::string garbage = ReadFile(Photo("rocket.jpg")).substr(0, 600);
  garbage += std::string(4000, '\x55');
  bad.mutable_observation()->set_image(garbage);
  ActResult second = CallAct(*stub_, bad);
  EXPECT_EQ(second.status.error_code(), grpc::INVALID_ARGUMENT) << second.status.error_message();
  EXPECT_TRUE(CallAct(*stub_, ImageRequest(3)).status.ok());
}

TEST_P(ServerTest, OversizedMessageIsResourceExhausted) {
  ServerOptions options;
  options.weights = {TinyModel()};
  options.max_message_bytes = 1 << 20;
  StartServer(options);
  ActRequest request = ImageRequest(1);
  request.mutable_observation()->set_image(std::string(2 << 20, 'x'));
  ActResult result = CallAct(*stub_, request);
  EXPECT_EQ(result.status.error_code(), grpc::RESOURCE_EXHAUSTED) << result.status.error_message();
  EXPECT_TRUE(CallAct(*stub_, ImageRequest(2)).status.ok());
}

// A request whose deadline passes while it waits for company leaves before any compute.
TEST_P(ServerTest, ExpiredRequestIsDroppedBeforeCompute) {
  StartTiny(/*max_batch_size=*/64, /*delay_us=*/3000000);
  ActResult result = CallAct(*stub_, EmbeddingRequest(1), std::chrono::milliseconds(300));
  EXPECT_EQ(result.status.error_code(), grpc::DEADLINE_EXCEEDED);
  EXPECT_TRUE(WaitFor([&] { return Batcher().queue_depth() == 0; }));
  // Well before the 3 s batching delay: the deadline, not the batch, removed it.
  EXPECT_EQ(Metric("diffclone_samples_total{model=\"pour\"}"), 0);
  EXPECT_EQ(Metric("diffclone_denoise_seconds_count{model=\"pour\"}"), 0);
}

TEST_P(ServerTest, FullQueueRefusesAtOnce) {
  StartTiny(/*max_batch_size=*/64, /*delay_us=*/2000000, /*max_queue=*/2);
  ActResult a, b;
  std::thread ta([&] { a = CallAct(*stub_, EmbeddingRequest(1)); });
  std::thread tb([&] { b = CallAct(*stub_, EmbeddingRequest(2)); });
  ASSERT_TRUE(WaitFor([&] { return Batcher().queue_depth() == 2; }));
  const auto t0 = std::chrono::steady_clock::now();
  ActResult c = CallAct(*stub_, EmbeddingRequest(3));
  const auto waited = std::chrono::steady_clock::now() - t0;
  EXPECT_EQ(c.status.error_code(), grpc::RESOURCE_EXHAUSTED);
  EXPECT_NE(c.status.error_message().find("--max_queue"), std::string::npos);
  EXPECT_LT(waited, std::chrono::milliseconds(1000));  // Refused, not queued.
  ta.join();
  tb.join();
  EXPECT_TRUE(a.status.ok()) << a.status.error_message();
  EXPECT_TRUE(b.status.ok()) << b.status.error_message();
  EXPECT_EQ(a.responses[0].batch_size(), 2u);
}

TEST_P(ServerTest, CancelledCallFreesItsQueueSlot) {
  StartTiny(/*max_batch_size=*/64, /*delay_us=*/1000000, /*max_queue=*/1);
  grpc::ClientContext context;
  ActResult cancelled;
  std::thread t([&] {
    cancelled = CallAct(*stub_, EmbeddingRequest(1), std::chrono::seconds(60), &context);
  });
  ASSERT_TRUE(WaitFor([&] { return Batcher().queue_depth() == 1; }));
  context.TryCancel();
  t.join();
  EXPECT_EQ(cancelled.status.error_code(), grpc::CANCELLED);
  ASSERT_TRUE(WaitFor([&] { return Batcher().queue_depth() == 0; }));
  ActResult next = CallAct(*stub_, EmbeddingRequest(2));
  EXPECT_TRUE(next.status.ok()) << next.status.error_message();
  EXPECT_EQ(Metric("diffclone_samples_total{model=\"pour\"}"), 1);
}

TEST_P(ServerTest, DrainFinishesQueuedCallsThenRefuses) {
  StartTiny(/*max_batch_size=*/64, /*delay_us=*/1000000);
  ActResult queued;
  std::thread t([&] { queued = CallAct(*stub_, EmbeddingRequest(1)); });
  ASSERT_TRUE(WaitFor([&] { return Batcher().queue_depth() == 1; }));
  server_->Drain(absl::Seconds(10));
  t.join();
  EXPECT_TRUE(queued.status.ok()) << queued.status.error_message();
  ActResult after = CallAct(*stub_, EmbeddingRequest(2), std::chrono::seconds(2));
  EXPECT_FALSE(after.status.ok());
}

TEST_P(ServerTest, DrainEndsControlStreamsAfterTheirRequest) {
  StartTiny();
  grpc::ClientContext context;
  auto stream = stub_->Control(&context);
  ASSERT_TRUE(stream->Write(EmbeddingRequest(1)));
  ActResponse response;
  ASSERT_TRUE(stream->Read(&response));
  std::thread drain([&] { server_->Drain(absl::Seconds(10)); });
  EXPECT_FALSE(stream->Read(&response));
  grpc::Status status = stream->Finish();
  drain.join();
  EXPECT_EQ(status.error_code(), grpc::UNAVAILABLE) << status.error_message();
}

// diffclone_loadgen's engine against the real server: Act and Control, every call OK,
// batching visible in what the server reports.
TEST_P(ServerTest, LoadGeneratorRunsActAndControl) {
  StartTiny(/*max_batch_size=*/8, /*delay_us=*/2000);
  for (loadgen::CallKind kind : {loadgen::CallKind::kAct, loadgen::CallKind::kControl}) {
    loadgen::LoadOptions options;
    options.call = kind;
    options.request = EmbeddingRequest(1);
    options.concurrency = 8;
    options.total = 64;
    absl::StatusOr<loadgen::LoadResult> result = loadgen::RunLoad(options, channel_);
    ASSERT_TRUE(result.ok()) << result.status();
    const loadgen::LoadReport& report = result->report;
    EXPECT_EQ(report.count, 64u);
    ASSERT_EQ(report.status_code_distribution.size(), 1u);
    EXPECT_EQ(report.status_code_distribution.begin()->first, "OK");
    EXPECT_EQ(report.status_code_distribution.begin()->second, 64u);
    EXPECT_GT(report.rps, 0);
    EXPECT_LE(report.fastest_ns, report.average_ns);
    EXPECT_LE(report.average_ns, report.slowest_ns);
    uint64_t responses = 0, batched = 0;
    for (const auto& [size, n] : report.batch_size_distribution) {
      responses += n;
      if (size > 1) batched += n;
    }
    EXPECT_EQ(responses, 64u);
    EXPECT_GT(batched, 0u);
  }
}

// deploy/ghz's request files are requests this server accepts, as ghz would send them.
TEST_P(ServerTest, GhzRecipeRequestsAreServed) {
  StartTiny();
  const std::string ghz_dir = std::string(DIFFCLONE_SOURCE_DIR) + "/deploy/ghz";
  std::vector<std::pair<std::string, ActRequest>> requests;
  ActRequest from_json;
  ASSERT_TRUE(
      google::protobuf::util::JsonStringToMessage(ReadFile(ghz_dir + "/act.json"), &from_json)
          .ok());
  requests.emplace_back("act.json", from_json);
  const nlohmann::json config = nlohmann::json::parse(ReadFile(ghz_dir + "/ghz.json"));
  EXPECT_EQ(config["call"], "diffclone.v1.Policy.Act");
  ActRequest from_config;
  ASSERT_TRUE(
      google::protobuf::util::JsonStringToMessage(config["data"].dump(), &from_config).ok());
  requests.emplace_back("ghz.json", from_config);
  // The script's --bare output: the binary message ghz's -B sends (after its length prefix).
  const std::string out = ::testing::TempDir() + "/act_bare.bin";
  const std::string cmd = ghz_dir + "/make_act_request.sh --image " + Photo("chelsea.jpg") +
                          " --samples 2 --bare -o " + out;
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  ActRequest from_script;
  ASSERT_TRUE(from_script.ParseFromString(ReadFile(out)));
  EXPECT_EQ(from_script.num_samples(), 2u);
  requests.emplace_back("make_act_request.sh", from_script);
  for (const auto& [name, request] : requests) {
    ActResult result = CallAct(*stub_, request);
    EXPECT_TRUE(result.status.ok()) << name << ": " << result.status.error_message();
    EXPECT_EQ(result.responses.size(), std::max(1u, request.num_samples())) << name;
  }
}

TEST_P(ServerTest, ServesTwoModelsSideBySide) {
  ServerOptions options;
  options.weights = {TinyModel(), TinyModel("model_scoop.bin")};
  StartServer(options);
  grpc::ClientContext context;
  v1::ListModelsResponse list;
  ASSERT_TRUE(stub_->ListModels(&context, v1::ListModelsRequest(), &list).ok());
  ASSERT_EQ(list.models_size(), 2);
  EXPECT_EQ(list.models(1).name(), "scoop");
  EXPECT_FALSE(list.models(1).is_default());
  EXPECT_EQ(list.models(1).weights_dtype(), "f16");
  ActRequest request = EmbeddingRequest(5);
  request.set_model("scoop");
  ActResult scoop = CallAct(*stub_, request);
  ASSERT_TRUE(scoop.status.ok()) << scoop.status.error_message();
  EXPECT_EQ(scoop.responses[0].model(), "scoop");
  request.set_model("nope");
  ActResult missing = CallAct(*stub_, request);
  EXPECT_EQ(missing.status.error_code(), grpc::NOT_FOUND);
  EXPECT_NE(missing.status.error_message().find("loaded: pour, scoop"), std::string::npos);
}

// A long DDPM-100 batch is running when a short DDIM request arrives. Step batching lets it
// join at the next U-Net pass and answers it while the long rows go on; request batching
// makes it wait for the whole long batch (its settings differ) and then for its own.
TEST_P(ServerTest, AShortRequestOvertakesALongBatchOnlyWithStepBatching) {
  StartTiny(/*max_batch_size=*/64, /*delay_us=*/0);
  ActRequest long_request = EmbeddingRequest(1);
  long_request.set_scheduler(v1::SCHEDULER_DDPM);
  long_request.set_num_inference_steps(100);
  long_request.set_num_samples(32);
  ActRequest short_request = EmbeddingRequest(2);  // DDIM-4.
  using Steady = std::chrono::steady_clock;
  ActResult long_result, short_result;
  Steady::time_point long_done, short_done;
  std::thread long_call([&] {
    long_result = CallAct(*stub_, long_request);
    long_done = Steady::now();
  });
  ASSERT_TRUE(WaitFor([&] { return Batcher().running_rows() == 32; }));
  short_result = CallAct(*stub_, short_request);
  short_done = Steady::now();
  long_call.join();
  ASSERT_TRUE(long_result.status.ok()) << long_result.status.error_message();
  ASSERT_TRUE(short_result.status.ok()) << short_result.status.error_message();
  ASSERT_EQ(long_result.responses.size(), 32u);
  const ActResponse& short_response = short_result.responses.at(0);
  EXPECT_EQ(short_response.num_inference_steps(), 4u);
  // It arrived at the start of the long loop: step batching answers it in a few passes,
  // request batching after what is left of that loop.
  const double long_loop_ms = long_result.responses[0].timings().denoise_ms();
  if (GetParam() == BatchingMode::kStep) {
    EXPECT_LT(short_done, long_done);
    EXPECT_EQ(short_response.batch_size(), 33u);  // It shared passes with the long rows.
    EXPECT_LT(short_response.timings().total_ms(), long_loop_ms / 2);
  } else {
    EXPECT_EQ(short_response.batch_size(), 1u);
    EXPECT_GT(short_response.timings().queue_ms(), long_loop_ms / 2);
  }
}

// Priority: with the running set full, queued requests join in priority order, first come
// first served within one. The order is the server's: each request starts at its arrival plus
// its queue_ms (the order in which the client threads see their answers is the scheduler's).
TEST_P(ServerTest, AHighPriorityRequestIsServedBeforeEarlierLowOnes) {
  StartTiny(/*max_batch_size=*/8, /*delay_us=*/0);
  auto ddpm100 = [](ActRequest r) {
    r.set_scheduler(v1::SCHEDULER_DDPM);
    r.set_num_inference_steps(100);
    r.set_num_samples(8);  // The whole running set (or batch), for 100 passes.
    return r;
  };
  std::thread blocking(
      [&] { EXPECT_TRUE(CallAct(*stub_, ddpm100(EmbeddingRequest(1))).status.ok()); });
  ASSERT_TRUE(WaitFor([&] { return Batcher().running_rows() == 8; }));
  using Steady = std::chrono::steady_clock;
  const Steady::time_point first_sent = Steady::now();
  std::map<std::string, double> queue_ms;
  std::mutex mu;
  std::vector<std::thread> calls;
  auto call = [&](const std::string& name, uint32_t priority) {
    // Each fills the set and runs 100 passes: the three run one after another, each far longer
    // than the few milliseconds between their arrivals.
    ActRequest r = ddpm100(EmbeddingRequest(10 + calls.size()));
    r.set_priority(priority);
    calls.emplace_back([&, name, r] {
      ActResult result = CallAct(*stub_, r);
      ASSERT_TRUE(result.status.ok()) << name << ": " << result.status.error_message();
      std::lock_guard<std::mutex> lock(mu);
      queue_ms[name] = result.responses.at(0).timings().queue_ms();
    });
    const int queued = static_cast<int>(calls.size());
    ASSERT_TRUE(WaitFor([&] { return Batcher().queue_depth() == queued; })) << name;
  };
  call("low 1", 0);
  call("low 2", 0);
  call("high", 5);
  // The three arrived within this span, in this order.
  const double arrivals_ms =
      std::chrono::duration<double, std::milli>(Steady::now() - first_sent).count();
  ASSERT_EQ(Batcher().running_rows(), 8) << "the blocker finished before all three were queued";
  blocking.join();
  for (std::thread& t : calls) t.join();
  ASSERT_EQ(queue_ms.size(), 3u);
  // "high" (arrived last) started before "low 1": low 1's wait exceeds high's by more than the
  // arrivals' span. "low 2" (arrived after low 1) started after it: it waited no less.
  const std::string waits =
      absl::StrCat("queue_ms: low 1 ", queue_ms["low 1"], ", low 2 ", queue_ms["low 2"], ", high ",
                   queue_ms["high"], "; arrivals within ", arrivals_ms, " ms");
  EXPECT_GT(queue_ms["low 1"], queue_ms["high"] + arrivals_ms) << waits;
  EXPECT_GE(queue_ms["low 2"], queue_ms["low 1"]) << waits;
}

TEST_P(ServerTest, AQueueTimeoutRefusesARequestThatWaitedTooLong) {
  StartTiny(/*max_batch_size=*/64, /*delay_us=*/3000000);  // The queue holds it 3 s.
  ActRequest request = EmbeddingRequest(1);
  request.set_queue_timeout_ms(200);
  ActResult result = CallAct(*stub_, request);
  EXPECT_EQ(result.status.error_code(), grpc::DEADLINE_EXCEEDED);
  EXPECT_THAT(result.status.error_message(), ::testing::HasSubstr("queue_timeout_ms"));
  EXPECT_EQ(Metric("diffclone_samples_total{model=\"pour\"}"), 0);
}

// Deadline-aware denoising (step batching): a request that cannot be on time even at its
// min_inference_steps is refused at once, before any compute; request batching has no
// estimates and computes it (it is on time here: its deadline is only the budget).
TEST_P(ServerTest, ARequestThatCannotBeOnTimeIsRefusedBeforeCompute) {
  StartTiny();
  ActRequest request = EmbeddingRequest(1);
  request.set_scheduler(v1::SCHEDULER_DDPM);
  request.set_num_inference_steps(100);
  request.set_min_inference_steps(100);
  request.set_latency_budget_ms(1);  // 100 U-Net passes in a millisecond: never.
  ActResult result = CallAct(*stub_, request);
  if (GetParam() == BatchingMode::kRequest) {
    // No planner: the budget passes while it is computed or queued.
    EXPECT_FALSE(result.status.ok());
    return;
  }
  EXPECT_EQ(result.status.error_code(), grpc::DEADLINE_EXCEEDED);
  EXPECT_THAT(result.status.error_message(), ::testing::HasSubstr("min_inference_steps"));
  EXPECT_THAT(result.status.error_message(), ::testing::HasSubstr("before any compute"));
  EXPECT_EQ(Metric("diffclone_deadline_refusals_total{model=\"pour\"}"), 1);
  EXPECT_EQ(Metric("diffclone_samples_total{model=\"pour\"}"), 0);
  EXPECT_EQ(Metric("diffclone_unet_pass_seconds_count{model=\"pour\"}"), 0);
}

// A request whose budget fits fewer steps than it asks for, but at least its minimum, gets a
// shorter DDIM schedule, and the response says which. The budget is set from the server's
// own measured pass time, with room for the call itself; a pass slowed past the planner's
// margin by other work on the machine can still make it late, so it has three tries.
TEST_P(StepServerTest, ARequestIsGivenFewerStepsToMeetItsDeadline) {
  StartTiny(/*max_batch_size=*/64, /*delay_us=*/0);
  ActRequest wide;
  const double pass_ms = MeasurePassAt64Rows(&wide);
  ASSERT_GT(pass_ms, 0);
  ActRequest request = wide;
  request.set_scheduler(v1::SCHEDULER_DDPM);
  request.set_num_inference_steps(100);
  request.set_min_inference_steps(2);
  // Room for about 40 of the 100 passes.
  const int budget_ms = std::max(20, static_cast<int>(40 * pass_ms));
  request.set_latency_budget_ms(budget_ms);
  ActResult result;
  for (int attempt = 0; attempt < 3; ++attempt) {
    result = CallAct(*stub_, request);
    if (result.status.ok()) break;
  }
  ASSERT_TRUE(result.status.ok()) << result.status.error_message() << " (budget " << budget_ms
                                  << " ms, pass " << pass_ms << " ms)";
  ASSERT_EQ(result.responses.size(), 64u);
  const ActResponse& r = result.responses[0];
  EXPECT_EQ(r.scheduler(), v1::SCHEDULER_DDIM);
  EXPECT_GE(r.num_inference_steps(), 2u);
  EXPECT_LT(r.num_inference_steps(), 100u);
  EXPECT_GE(Metric("diffclone_shortened_requests_total{model=\"pour\"}"), 1);
  std::printf("budget %d ms, pass %.2f ms at 64 rows: %u steps\n", budget_ms, pass_ms,
              r.num_inference_steps());
}

// Deadlines planned again before every pass: a request queued behind a full running set, with
// a budget it would miss if the set ran its 100 steps, is given room by the set itself, which
// finishes in fewer steps (its own deadline is far off, but its min_inference_steps allows it),
// and both are answered. Budgets come from the server's own measured pass time, as above.
TEST_P(StepServerTest, ARunningSetIsShortenedForARequestQueuedBehindIt) {
  StartTiny(/*max_batch_size=*/64, /*delay_us=*/0);
  ActRequest wide;  // The whole set: the next request cannot join it.
  const double pass_ms = MeasurePassAt64Rows(&wide);
  ASSERT_GT(pass_ms, 0);
  ActRequest long_request = wide;
  long_request.set_scheduler(v1::SCHEDULER_DDPM);
  long_request.set_num_inference_steps(100);
  long_request.set_min_inference_steps(2);
  long_request.set_latency_budget_ms(60000);  // Its own deadline never binds.
  ActRequest queued = EmbeddingRequest(2);
  queued.set_num_samples(64);
  queued.set_num_inference_steps(10);
  queued.set_min_inference_steps(2);
  // Behind the long set's 100 passes it would be late; after 20 of them it has room.
  const int budget_ms = std::max(50, static_cast<int>(60 * pass_ms));
  queued.set_latency_budget_ms(budget_ms);
  ActResult long_result, queued_result;
  double shortened = 0;  // Requests, not rows: the 64-sample set counts once.
  for (int attempt = 0; attempt < 3; ++attempt) {
    const double shortened_before = Metric("diffclone_shortened_requests_total{model=\"pour\"}");
    std::thread long_call([&] { long_result = CallAct(*stub_, long_request); });
    const bool running = WaitFor([&] { return Batcher().running_rows() == 64; });
    if (running) queued_result = CallAct(*stub_, queued);
    long_call.join();
    ASSERT_TRUE(running);
    shortened = Metric("diffclone_shortened_requests_total{model=\"pour\"}") - shortened_before;
    if (queued_result.status.ok() && long_result.status.ok() &&
        long_result.responses.at(0).num_inference_steps() < 100) {
      break;
    }
  }
  ASSERT_TRUE(long_result.status.ok()) << long_result.status.error_message();
  ASSERT_TRUE(queued_result.status.ok()) << queued_result.status.error_message() << " (budget "
                                         << budget_ms << " ms, pass " << pass_ms << " ms)";
  const ActResponse& long_response = long_result.responses.at(0);
  EXPECT_EQ(long_response.scheduler(), v1::SCHEDULER_DDIM);
  EXPECT_GE(long_response.num_inference_steps(), 2u);
  EXPECT_LT(long_response.num_inference_steps(), 100u);
  const uint32_t queued_steps = queued_result.responses.at(0).num_inference_steps();
  EXPECT_GE(queued_steps, 2u);
  EXPECT_EQ(shortened, queued_steps < 10 ? 2 : 1);
  std::printf("budget %d ms, pass %.2f ms at 64 rows: the set ran %u steps, the queued one %u\n",
              budget_ms, pass_ms, long_response.num_inference_steps(),
              queued_result.responses.at(0).num_inference_steps());
}

// The load generator's open loop against the real server: Poisson arrivals at a small rate,
// the deadline and priority fields accepted, every response's steps reported and the budget
// counted.
TEST_P(ServerTest, LoadGeneratorOpenLoopWithDeadlineFields) {
  StartTiny(/*max_batch_size=*/8, /*delay_us=*/2000);
  loadgen::LoadOptions options;
  options.arrival = loadgen::Arrival::kPoisson;
  options.rps = 20;  // Per client: 80 calls per second offered in all.
  options.concurrency = 4;
  options.total = 40;
  options.request = EmbeddingRequest(1);  // DDIM-4
  options.request.set_min_inference_steps(2);
  options.request.set_priority(5);
  options.request.set_queue_timeout_ms(10000);
  options.request.set_latency_budget_ms(10000);
  absl::StatusOr<loadgen::LoadResult> result = loadgen::RunLoad(options, channel_);
  ASSERT_TRUE(result.ok()) << result.status();
  const loadgen::LoadReport& report = result->report;
  EXPECT_EQ(report.count, 40u);
  EXPECT_EQ(report.status_code_distribution, (std::map<std::string, uint64_t>{{"OK", 40}}));
  uint64_t responses = 0;
  for (const auto& [steps, n] : report.inference_steps_distribution) {
    EXPECT_GE(steps, 2u);
    EXPECT_LE(steps, 4u);
    responses += n;
  }
  EXPECT_EQ(responses, 40u);
  ASSERT_TRUE(report.budget.has_value());
  EXPECT_EQ(report.budget->within, 40u);
  EXPECT_DOUBLE_EQ(report.budget->fraction, 1.0);
}

// Under a budget the server cannot meet at full steps: each call is shortened (never below
// min_inference_steps) or refused as DeadlineExceeded, and the budget figures add up.
TEST_P(ServerTest, LoadGeneratorTightBudgetIsShortenedOrRefused) {
  StartTiny(/*max_batch_size=*/8, /*delay_us=*/2000);
  loadgen::LoadOptions options;
  options.arrival = loadgen::Arrival::kPoisson;
  options.rps = 50;
  options.concurrency = 16;
  options.total = 200;
  options.request = EmbeddingRequest(1);
  options.request.set_num_inference_steps(50);
  options.request.set_min_inference_steps(2);
  options.request.set_latency_budget_ms(5);
  absl::StatusOr<loadgen::LoadResult> result = loadgen::RunLoad(options, channel_);
  ASSERT_TRUE(result.ok()) << result.status();
  const loadgen::LoadReport& report = result->report;
  EXPECT_EQ(report.count, 200u);
  for (const auto& [code, n] : report.status_code_distribution) {
    EXPECT_TRUE(code == "OK" || code == "DeadlineExceeded") << code << ": " << n;
  }
  for (const auto& [steps, n] : report.inference_steps_distribution) {
    EXPECT_GE(steps, 2u);
    EXPECT_LE(steps, 50u);
  }
  ASSERT_TRUE(report.budget.has_value());
  EXPECT_EQ(report.budget->within + report.budget->late + report.budget->failed, 200u);
}

std::string ModeName(const ::testing::TestParamInfo<BatchingMode>& info) {
  return BatchingModeName(info.param);
}
INSTANTIATE_TEST_SUITE_P(Batching, ServerTest,
                         ::testing::Values(BatchingMode::kStep, BatchingMode::kRequest), ModeName);
INSTANTIATE_TEST_SUITE_P(Batching, StepServerTest, ::testing::Values(BatchingMode::kStep),
                         ModeName);

TEST(ServerStartTest, SameTaskTwiceIsAnErrorNamingBothFiles) {
  ServerOptions options;
  options.weights = {TinyModel(), TinyModel("model_bf16.bin")};
  options.port = 0;
  options.metrics_port = -1;
  absl::StatusOr<std::unique_ptr<PolicyServer>> server = PolicyServer::Start(options);
  ASSERT_FALSE(server.ok());
  EXPECT_NE(server.status().message().find("model_bf16.bin"), std::string::npos);
  EXPECT_NE(server.status().message().find("model.bin"), std::string::npos);
  EXPECT_NE(server.status().message().find("'pour'"), std::string::npos);
}

TEST(ServerStartTest, MissingWeightsFileIsNamed) {
  ServerOptions options;
  options.weights = {"/nonexistent/pour.bin"};
  options.port = 0;
  options.metrics_port = -1;
  absl::StatusOr<std::unique_ptr<PolicyServer>> server = PolicyServer::Start(options);
  ASSERT_FALSE(server.ok());
  EXPECT_NE(server.status().message().find("/nonexistent/pour.bin"), std::string::npos);
}

// The binary: SIGTERM lets the call in flight finish, then it exits 0.
TEST(ServerProcessTest, SigtermDrainsAndExitsZero) {
  int out[2];
  ASSERT_EQ(pipe(out), 0);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_adddup2(&actions, out[1], STDOUT_FILENO);
  posix_spawn_file_actions_addclose(&actions, out[0]);
  const std::string binary = std::string(DIFFCLONE_BINARY_DIR) + "/server/diffclone_server";
  const std::string weights = "--weights=" + TinyModel();
  std::vector<std::string> args = {binary,
                                   weights,
                                   "--host=127.0.0.1",
                                   "--port=0",
                                   "--metrics_port=-1",
                                   "--max_queue_delay_us=1000000",
                                   "--max_batch_size=64",
                                   "--grace_period=20s"};
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  pid_t pid;
  ASSERT_EQ(posix_spawn(&pid, binary.c_str(), &actions, nullptr, argv.data(), environ), 0);
  posix_spawn_file_actions_destroy(&actions);
  close(out[1]);
  FILE* child_out = fdopen(out[0], "r");
  char line[1024] = {0};
  ASSERT_NE(fgets(line, sizeof(line), child_out), nullptr);
  const std::string serving = line;
  const size_t colon = serving.rfind("127.0.0.1:");
  ASSERT_NE(colon, std::string::npos) << serving;
  const int port = std::stoi(serving.substr(colon + 10));
  auto channel =
      grpc::CreateChannel(absl::StrCat("127.0.0.1:", port), grpc::InsecureChannelCredentials());
  auto stub = v1::Policy::NewStub(channel);
  ActResult in_flight;
  std::thread t([&] { in_flight = CallAct(*stub, EmbeddingRequest(1)); });
  // The call waits ~1 s for company in the queue; SIGTERM arrives meanwhile.
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  ASSERT_EQ(kill(pid, SIGTERM), 0);
  t.join();
  EXPECT_TRUE(in_flight.status.ok()) << in_flight.status.error_message();
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  ASSERT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), 0);
  std::string rest;
  while (fgets(line, sizeof(line), child_out) != nullptr) rest += line;
  fclose(child_out);
  EXPECT_NE(rest.find("draining"), std::string::npos) << rest;
}

}  // namespace
}  // namespace diffclone::server
