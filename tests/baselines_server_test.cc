// The baselines served (docs/baselines.md): a real gRPC server on a loopback port serving a
// diffusion model, a BC and a VINN model side by side (tiny fixtures, all on the same narrow
// spatial-softmax ResNet-18: tests/fixtures.md), called through the generated stubs. The
// sampling fields of a request are ignored by the deterministic kinds; initial_noise is refused.
#include <atomic>
#include <cmath>
#include <cstdio>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include "diffclone/v1/policy.grpc.pb.h"
#include "server/policy_server.h"
#include "tests/harness.h"

namespace diffclone::server {
namespace {

using diffclone::testing::FixtureDir;
using diffclone::testing::LoadNpy;
using diffclone::testing::ReadFile;
using diffclone::v1::ActRequest;
using diffclone::v1::ActResponse;
namespace v1 = diffclone::v1;

constexpr int kJoints = 7, kEmbedding = 32, kChunk = 16 * 7;

using diffclone::testing::TinyModel;

struct ActResult {
  grpc::Status status;
  std::vector<ActResponse> responses;
};

ActResult CallAct(v1::Policy::Stub& stub, const ActRequest& request) {
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
  ActResult result;
  std::unique_ptr<grpc::ClientReader<ActResponse>> reader = stub.Act(&context, request);
  ActResponse response;
  while (reader->Read(&response)) result.responses.push_back(response);
  result.status = reader->Finish();
  return result;
}

std::vector<float> Actions(const ActResponse& r) {
  return {r.actions().begin(), r.actions().end()};
}

class BaselineServerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    // The diffusion model first: it is the default.
    ServerOptions options = diffclone::testing::TestServerOptions(
        {TinyModel("model_spatial.bin"), TinyModel("model_bc.bin"), TinyModel("model_vinn.bin")});
    options.threads = 2;
    options.batcher.max_batch_size = 8;
    server_ = diffclone::testing::StartTestServer(options).release();
    if (server_ == nullptr) return;
    channel_ = new std::shared_ptr<grpc::Channel>(grpc::CreateChannel(
        absl::StrCat("127.0.0.1:", server_->port()), grpc::InsecureChannelCredentials()));
  }
  static void TearDownTestSuite() {
    delete channel_;
    delete server_;
  }
  void SetUp() override {
    ASSERT_NE(server_, nullptr);
    stub_ = v1::Policy::NewStub(*channel_);
  }

  // Observation b of the reference (joints + the reference encoder's keypoints).
  static ActRequest EmbeddingRequest(const std::string& model, int b) {
    const NpyArray obs = LoadNpy(FixtureDir("tiny") + "/ref/baseline_obs.npy");
    ActRequest r;
    r.set_model(model);
    const float* row = obs.f32.data() + b * (kJoints + kEmbedding);
    for (int j = 0; j < kJoints; ++j) r.mutable_observation()->add_joint_positions(row[j]);
    for (int i = 0; i < kEmbedding; ++i) r.mutable_observation()->add_embedding(row[kJoints + i]);
    return r;
  }
  static std::vector<float> Expected(const std::string& model, int b) {
    const NpyArray ref =
        LoadNpy(FixtureDir("tiny") +
                (model == "pour_bc" ? "/ref/bc_actions.npy" : "/ref/vinn_actions.npy"));
    return {ref.f32.begin() + b * kChunk, ref.f32.begin() + (b + 1) * kChunk};
  }
  v1::ModelInfo Info(const std::string& model) {
    grpc::ClientContext context;
    v1::GetModelInfoRequest request;
    request.set_model(model);
    v1::ModelInfo info;
    EXPECT_TRUE(stub_->GetModelInfo(&context, request, &info).ok()) << model;
    return info;
  }

  static PolicyServer* server_;
  static std::shared_ptr<grpc::Channel>* channel_;
  std::unique_ptr<v1::Policy::Stub> stub_;
};

PolicyServer* BaselineServerTest::server_ = nullptr;
std::shared_ptr<grpc::Channel>* BaselineServerTest::channel_ = nullptr;

TEST_F(BaselineServerTest, ModelInfoReportsEachKind) {
  grpc::ClientContext context;
  v1::ListModelsResponse list;
  ASSERT_TRUE(stub_->ListModels(&context, v1::ListModelsRequest(), &list).ok());
  ASSERT_EQ(list.models_size(), 3);
  EXPECT_EQ(list.models(0).name(), "pour");
  EXPECT_EQ(list.models(0).policy_kind(), "diffusion");
  EXPECT_EQ(list.models(1).policy_kind(), "bc_mlp");
  EXPECT_EQ(list.models(2).policy_kind(), "vinn");

  const v1::ModelInfo diffusion = Info("");
  EXPECT_EQ(diffusion.default_scheduler(), v1::SCHEDULER_DDPM);
  EXPECT_EQ(diffusion.num_train_timesteps(), 100u);
  EXPECT_GT(diffusion.unet_parameters(), 0u);
  EXPECT_TRUE(diffusion.supports_prefix_actions());

  const v1::ModelInfo bc = Info("pour_bc");
  EXPECT_EQ(bc.policy_kind(), "bc_mlp");
  EXPECT_EQ(std::vector<uint32_t>(bc.bc_hidden_dims().begin(), bc.bc_hidden_dims().end()),
            (std::vector<uint32_t>{64, 48}));
  const v1::ModelInfo vinn = Info("pour_vinn");
  EXPECT_EQ(vinn.policy_kind(), "vinn");
  EXPECT_EQ(vinn.vinn_k(), 5u);
  EXPECT_EQ(vinn.vinn_keys(), 584u);
  for (const v1::ModelInfo* info : {&bc, &vinn}) {
    SCOPED_TRACE(info->name());
    EXPECT_FALSE(info->is_default());
    EXPECT_EQ(info->joint_dim(), 7u);
    EXPECT_EQ(info->embedding_dim(), 32u);
    EXPECT_TRUE(info->has_encoder());
    EXPECT_EQ(info->encoder(), "resnet18");
    EXPECT_EQ(info->horizon(), 16u);
    EXPECT_EQ(info->execute_steps(), 8u);
    EXPECT_EQ(info->default_scheduler(), v1::SCHEDULER_UNSPECIFIED);
    EXPECT_EQ(info->default_num_inference_steps(), 0u);
    EXPECT_EQ(info->num_train_timesteps(), 0u);
    EXPECT_EQ(info->unet_parameters(), 0u);
    EXPECT_EQ(info->weights_dtype(), "f32");
  }
}

// The served chunk is the reference's, for embedding requests.
TEST_F(BaselineServerTest, BaselinesAnswerWithTheReferenceChunks) {
  for (const std::string model : {"pour_bc", "pour_vinn"}) {
    for (int b = 0; b < 3; ++b) {
      SCOPED_TRACE(model + " observation " + std::to_string(b));
      ActRequest request = EmbeddingRequest(model, b);
      request.mutable_observation()->set_timestamp_ns(77 + b);
      ActResult result = CallAct(*stub_, request);
      ASSERT_TRUE(result.status.ok()) << result.status.error_message();
      ASSERT_EQ(result.responses.size(), 1u);
      const ActResponse& r = result.responses[0];
      EXPECT_EQ(r.model(), model);
      EXPECT_EQ(r.horizon(), 16u);
      EXPECT_EQ(r.action_dim(), 7u);
      EXPECT_EQ(r.execute_steps(), 8u);
      EXPECT_EQ(r.scheduler(), v1::SCHEDULER_UNSPECIFIED);
      EXPECT_EQ(r.num_inference_steps(), 0u);
      EXPECT_EQ(r.seed(), 0u);  // none asked, none drawn
      EXPECT_EQ(r.observation_timestamp_ns(), 77 + b);
      EXPECT_LE(diffclone::testing::MaxRelativeError(Actions(r), Expected(model, b)), 1e-5);
    }
  }
}

// The same camera frame to all three models: each answers a chunk of the same shape.
TEST_F(BaselineServerTest, AllThreeKindsServeTheSameImage) {
  std::vector<std::vector<float>> chunks;
  for (const std::string model : {"pour", "pour_bc", "pour_vinn"}) {
    SCOPED_TRACE(model);
    ActRequest request;
    request.set_model(model);
    for (int j = 0; j < kJoints; ++j) request.mutable_observation()->add_joint_positions(0.1f * j);
    request.mutable_observation()->set_image(
        ReadFile(FixtureDir("tiny") + "/images/rocket_640x480.jpg"));
    request.set_scheduler(v1::SCHEDULER_DDIM);
    request.set_num_inference_steps(10);
    request.set_seed(5);
    ActResult result = CallAct(*stub_, request);
    ASSERT_TRUE(result.status.ok()) << result.status.error_message();
    ASSERT_EQ(result.responses.size(), 1u);
    const ActResponse& r = result.responses[0];
    ASSERT_EQ(r.actions_size(), kChunk);
    for (float a : r.actions()) EXPECT_TRUE(std::isfinite(a));
    EXPECT_GT(r.timings().encode_ms(), 0);
    EXPECT_EQ(r.scheduler(), model == "pour" ? v1::SCHEDULER_DDIM : v1::SCHEDULER_UNSPECIFIED);
    EXPECT_EQ(r.num_inference_steps(), model == "pour" ? 10u : 0u);
    EXPECT_EQ(r.seed(), 5u);
    chunks.push_back(Actions(r));
  }
  EXPECT_NE(chunks[0], chunks[1]);
  EXPECT_NE(chunks[1], chunks[2]);
}

// Scheduler, steps, eta and seed are ignored by BC and VINN (even values a diffusion model
// refuses); num_samples gives identical chunks; initial_noise is refused.
TEST_F(BaselineServerTest, SamplingFieldsAreIgnoredAndNoiseIsRefused) {
  for (const std::string model : {"pour_bc", "pour_vinn"}) {
    SCOPED_TRACE(model);
    const std::vector<float> expected =
        Actions(CallAct(*stub_, EmbeddingRequest(model, 1)).responses.at(0));
    ActRequest ddim = EmbeddingRequest(model, 1);
    ddim.set_scheduler(v1::SCHEDULER_DDIM);
    ddim.set_num_inference_steps(100000);  // over any num_train_timesteps
    ddim.set_eta(3.0f);                    // outside [0, 1]
    ddim.set_seed(41);
    ddim.set_num_samples(3);
    ActResult result = CallAct(*stub_, ddim);
    ASSERT_TRUE(result.status.ok()) << result.status.error_message();
    ASSERT_EQ(result.responses.size(), 3u);
    for (int i = 0; i < 3; ++i) {
      const ActResponse& r = result.responses[i];
      EXPECT_EQ(r.sample_index(), uint32_t(i));
      EXPECT_EQ(r.seed(), 41u + i);  // echoed: seed + sample_index
      EXPECT_EQ(r.scheduler(), v1::SCHEDULER_UNSPECIFIED);
      EXPECT_EQ(Actions(r), expected);
    }

    ActRequest noisy = EmbeddingRequest(model, 1);
    for (int i = 0; i < kChunk; ++i) noisy.add_initial_noise(0.5f);
    ActResult refused = CallAct(*stub_, noisy);
    EXPECT_EQ(refused.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
    EXPECT_NE(refused.status.error_message().find("initial_noise: model '" + model + "' is a"),
              std::string::npos)
        << refused.status.error_message();
    EXPECT_NE(refused.status.error_message().find("deterministic"), std::string::npos);

    // Nor can it continue a prefix (ModelInfo says so).
    EXPECT_FALSE(Info(model).supports_prefix_actions());
    ActRequest prefixed = EmbeddingRequest(model, 1);
    for (int i = 0; i < 3 * 7; ++i) prefixed.add_prefix_actions(0.1f);
    ActResult no_prefix = CallAct(*stub_, prefixed);
    EXPECT_EQ(no_prefix.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
    EXPECT_NE(no_prefix.status.error_message().find("prefix_actions: a "), std::string::npos)
        << no_prefix.status.error_message();

    // The observation is still checked as for any model.
    ActRequest short_joints = EmbeddingRequest(model, 0);
    short_joints.mutable_observation()->mutable_joint_positions()->RemoveLast();
    EXPECT_EQ(CallAct(*stub_, short_joints).status.error_code(),
              grpc::StatusCode::INVALID_ARGUMENT);
  }
  // The diffusion model still refuses what it cannot do.
  ActRequest bad = EmbeddingRequest("pour", 0);
  bad.set_num_inference_steps(100000);
  EXPECT_EQ(CallAct(*stub_, bad).status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
}

// Many clients at once on all three models: BC and VINN requests batch together (whatever
// their sampling fields) and each gets its own observation's chunk.
TEST_F(BaselineServerTest, ConcurrentClientsGetTheirOwnChunks) {
  std::vector<std::thread> threads;
  std::atomic<int> failures{0}, batched{0};
  for (int t = 0; t < 9; ++t) {
    threads.emplace_back([&, t] {
      auto stub = v1::Policy::NewStub(*channel_);
      const std::string model = t % 3 == 0 ? "pour" : t % 3 == 1 ? "pour_bc" : "pour_vinn";
      for (int i = 0; i < 6; ++i) {
        const int b = (t + i) % 3;
        ActRequest request = EmbeddingRequest(model, b);
        request.set_scheduler(i % 2 ? v1::SCHEDULER_DDIM : v1::SCHEDULER_DDPM);
        request.set_num_inference_steps(i % 2 ? 4 : 3);
        request.set_seed(t * 100 + i);
        ActResult result = CallAct(*stub, request);
        if (!result.status.ok() || result.responses.size() != 1) {
          ++failures;
          continue;
        }
        if (result.responses[0].batch_size() > 1) ++batched;
        if (model != "pour" && diffclone::testing::MaxRelativeError(Actions(result.responses[0]),
                                                                    Expected(model, b)) > 1e-5) {
          ++failures;
        }
      }
    });
  }
  for (std::thread& t : threads) t.join();
  EXPECT_EQ(failures.load(), 0);
  std::printf("%d of 54 answers came from batches of more than one\n", batched.load());
}

TEST_F(BaselineServerTest, ControlStreamsWorkOnABaseline) {
  grpc::ClientContext context;
  auto stream = stub_->Control(&context);
  for (int b = 0; b < 3; ++b) ASSERT_TRUE(stream->Write(EmbeddingRequest("pour_vinn", b)));
  stream->WritesDone();
  ActResponse response;
  for (int b = 0; b < 3; ++b) {
    ASSERT_TRUE(stream->Read(&response));
    EXPECT_EQ(response.request_index(), uint64_t(b));
    EXPECT_LE(diffclone::testing::MaxRelativeError(Actions(response), Expected("pour_vinn", b)),
              1e-5);
  }
  EXPECT_FALSE(stream->Read(&response));
  grpc::Status status = stream->Finish();
  EXPECT_TRUE(status.ok()) << status.error_message();
}

}  // namespace
}  // namespace diffclone::server
