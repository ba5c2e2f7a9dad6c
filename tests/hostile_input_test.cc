// The server as a robot's last line of defence: a request that does not parse, a frame that does
// not decode cleanly, a number that is not finite, never gets actions, and never gets silence;
// the metrics say what happened. Each case runs against a real server on loopback; the requests
// that are not protobuf go out as raw bytes through generic calls (tests/raw_call.h).
#include <chrono>
#include <cmath>
#include <cstring>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <google/protobuf/descriptor.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "server/policy_server.h"
#include "server/wire_messages.h"
#include "tests/harness.h"
#include "tests/raw_call.h"

namespace diffclone::server {
namespace {

using diffclone::testing::MetricReaching;
using diffclone::testing::MetricValue;
using diffclone::testing::RawCallResult;
using diffclone::v1::ActRequest;
using diffclone::v1::ActResponse;
using ::testing::HasSubstr;
using ::testing::IsEmpty;
using ::testing::Not;
using ::testing::StartsWith;

constexpr char kAct[] = "/diffclone.v1.Policy/Act";
constexpr char kControl[] = "/diffclone.v1.Policy/Control";
constexpr char kGetModelInfo[] = "/diffclone.v1.Policy/GetModelInfo";

std::string Photo(const std::string& name) {
  return std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/photos/" + name;
}

// A valid request for the tiny model (7 joints, a 512-value embedding), DDIM with 4 steps.
ActRequest EmbeddingRequest(uint64_t seed) {
  ActRequest r;
  for (int j = 0; j < 7; ++j) r.mutable_observation()->add_joint_positions(-0.05f * j);
  for (int i = 0; i < 512; ++i) r.mutable_observation()->add_embedding(std::sin(0.37f * i));
  r.set_scheduler(diffclone::v1::SCHEDULER_DDIM);
  r.set_num_inference_steps(4);
  r.set_seed(seed);
  return r;
}

ActRequest ImageRequest(std::string image) {
  ActRequest r = EmbeddingRequest(3);
  r.mutable_observation()->clear_embedding();
  r.mutable_observation()->set_image(std::move(image));
  return r;
}

// The wire bytes of a length-delimited field: its tag, its length, its bytes.
std::string LengthDelimited(int field, const std::string& bytes) {
  std::string out;
  auto varint = [&out](uint64_t v) {
    while (v >= 0x80) {
      out.push_back(static_cast<char>((v & 0x7f) | 0x80));
      v >>= 7;
    }
    out.push_back(static_cast<char>(v));
  };
  varint((static_cast<uint64_t>(field) << 3) | 2);
  varint(bytes.size());
  return out + bytes;
}

int FieldNumber(const google::protobuf::Descriptor* message, const char* name) {
  const google::protobuf::FieldDescriptor* field = message->FindFieldByName(name);
  EXPECT_NE(field, nullptr) << name;
  return field == nullptr ? 0 : field->number();
}

// Deterministic bytes: the same "random" payloads on every run.
class Bytes {
 public:
  explicit Bytes(uint64_t seed) : state_(seed) {}
  std::string Next(size_t n) {
    std::string out(n, '\0');
    for (char& c : out) {
      state_ = state_ * 6364136223846793005ull + 1442695040888963407ull;
      c = static_cast<char>(state_ >> 56);
    }
    return out;
  }

 private:
  uint64_t state_;
};

class HostileInputTest : public ::testing::Test {
 protected:
  void SetUp() override { Start(diffclone::testing::TestServerOptions()); }
  void Start(const ServerOptions& options) {
    server_ = diffclone::testing::StartTestServer(options);
    ASSERT_NE(server_, nullptr);
    channel_ = grpc::CreateChannel(diffclone::testing::LoopbackTarget(server_->port()),
                                   grpc::InsecureChannelCredentials());
  }
  RawCallResult Raw(const char* method, const std::vector<std::string>& messages,
                    std::chrono::milliseconds timeout = std::chrono::seconds(60)) {
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + timeout);
    return diffclone::testing::RawCall(channel_, &context, method, messages);
  }
  // An Act of `request`, as a client with generated code sends it.
  RawCallResult Act(const ActRequest& request,
                    std::chrono::milliseconds timeout = std::chrono::seconds(60)) {
    return Raw(kAct, {request.SerializeAsString()}, timeout);
  }
  double Requests(const char* method, const char* code) {
    return MetricValue(*server_, absl::StrCat("diffclone_requests_total{code=\"", code,
                                              "\",method=\"", method, "\"}"));
  }
  double RequestsReaching(const char* method, const char* code, double at_least) {
    return MetricReaching(
        *server_,
        absl::StrCat("diffclone_requests_total{code=\"", code, "\",method=\"", method, "\"}"),
        at_least);
  }

  std::unique_ptr<PolicyServer> server_;
  std::shared_ptr<grpc::Channel> channel_;
};

// ---------------------------------------------------------------------------------------------
// Requests that do not parse.

// gRPC 1.51 read a message it could not parse as the client's half-close, so such a stream
// ended OK with no answer: a robot took it for a clean end. Now the stream ends at once with
// INVALID_ARGUMENT, naming the request and where its bytes break, and the good requests that
// follow it are never answered (the stream has ended).
TEST_F(HostileInputTest, ControlStreamEndsWithInvalidArgumentOnAMessageThatDoesNotParse) {
  const std::string good = EmbeddingRequest(1).SerializeAsString();
  RawCallResult ff = Raw(kControl, {std::string(50, '\xff'), good, good});
  EXPECT_EQ(ff.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(ff.status.error_message(),
              StartsWith("request 0: the request is not a valid diffclone.v1.ActRequest (50 "
                         "bytes): byte 0 does not start a valid field tag"));
  EXPECT_THAT(ff.responses, IsEmpty());

  // After a good request: it is answered, then the stream ends naming request 1.
  RawCallResult second = Raw(kControl, {good, std::string(50, '\xff'), good});
  EXPECT_EQ(second.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(second.status.error_message(), StartsWith("request 1: "));
  EXPECT_EQ(second.responses.size(), 1u);

  // 100 random payloads, each before two good requests: never OK, never an answer.
  Bytes bytes(15);
  for (int i = 0; i < 100; ++i) {
    RawCallResult r = Raw(kControl, {bytes.Next(1 + i * 7 % 200), good, good});
    EXPECT_EQ(r.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT)
        << "payload " << i << ": " << r.status.error_message();
    EXPECT_THAT(r.status.error_message(), StartsWith("request 0: ")) << "payload " << i;
    EXPECT_THAT(r.responses, IsEmpty()) << "payload " << i;
  }
  // The server goes on serving, and the metrics count what happened.
  RawCallResult fine = Raw(kControl, {good, good});
  EXPECT_TRUE(fine.status.ok()) << fine.status.error_message();
  EXPECT_EQ(fine.responses.size(), 2u);
  EXPECT_EQ(RequestsReaching("Control", "INVALID_ARGUMENT", 102), 102);
  EXPECT_EQ(RequestsReaching("Control", "OK", 1), 1);
}

// gRPC's default for an Act it could not parse was UNIMPLEMENTED with an empty message. Now each
// is INVALID_ARGUMENT saying where the bytes break: a bad tag, a length past the end (also in a
// nested message), trailing garbage, a string field that is not UTF-8.
TEST_F(HostileInputTest, ActThatDoesNotParseIsInvalidArgumentNamingWhere) {
  const std::string good = EmbeddingRequest(1).SerializeAsString();
  const auto* act = ActRequest::descriptor();
  struct Case {
    const char* what;
    std::string bytes;
    std::string expected;
  };
  const std::vector<Case> cases = {
      {"50 bytes of 0xff", std::string(50, '\xff'),
       "(50 bytes): byte 0 does not start a valid field tag"},
      {"trailing garbage", good + "\xff\xff\xff",
       absl::StrCat("byte ", good.size(), " does not start a valid field tag")},
      {"a nested length past the end",
       LengthDelimited(FieldNumber(act, "observation"), std::string("\x0a\x05"
                                                                    "ab",
                                                                    4)),
       "observation.joint_positions (field 1) at byte 2: its length 5 runs past the end (2 bytes "
       "left)"},
      {"a cut request", good.substr(0, good.size() / 2), "runs past the end"},
      {"invalid UTF-8 in model", good + LengthDelimited(FieldNumber(act, "model"), "\xc3\x28"),
       "string field 'diffclone.v1.ActRequest.model' contains invalid UTF-8 data"},
  };
  for (const Case& c : cases) {
    RawCallResult r = Raw(kAct, {c.bytes});
    EXPECT_EQ(r.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT)
        << c.what << ": " << r.status.error_message();
    EXPECT_THAT(r.status.error_message(), HasSubstr("not a valid diffclone.v1.ActRequest"))
        << c.what;
    EXPECT_THAT(r.status.error_message(), HasSubstr(c.expected)) << c.what;
    EXPECT_THAT(r.responses, IsEmpty()) << c.what;
  }
  RawCallResult info = Raw(kGetModelInfo, {std::string("\x0a\x09pour", 6)});
  EXPECT_EQ(info.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(info.status.error_message(),
              HasSubstr("not a valid diffclone.v1.GetModelInfoRequest (6 bytes): model (field "
                        "1) at byte 0: its length 9 runs past the end (4 bytes left)"));

  RawCallResult fine = Raw(kAct, {good});
  EXPECT_TRUE(fine.status.ok()) << fine.status.error_message();
  EXPECT_EQ(fine.responses.size(), 1u);
  EXPECT_EQ(RequestsReaching("Act", "INVALID_ARGUMENT", cases.size()), cases.size());
  EXPECT_EQ(RequestsReaching("GetModelInfo", "INVALID_ARGUMENT", 1), 1);
}

// Protobuf logs one line per string field with invalid UTF-8 that it parses; a client sending
// such requests in a loop must not fill the server's log. The reason goes into the status.
TEST_F(HostileInputTest, InvalidUtf8IsNotLoggedPerRequest) {
  const std::string bad = EmbeddingRequest(1).SerializeAsString() +
                          LengthDelimited(FieldNumber(ActRequest::descriptor(), "model"), "\xff");
  ::testing::internal::CaptureStderr();
  for (int i = 0; i < 20; ++i) {
    EXPECT_EQ(Raw(kAct, {bad}).status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
    EXPECT_EQ(Raw(kControl, {bad}).status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  }
  const std::string log = ::testing::internal::GetCapturedStderr();
  EXPECT_THAT(log, Not(HasSubstr("UTF-8")));
}

// The walk that names the fault, on its own: well-formed bytes (unknown fields included) have
// none, whatever protobuf then makes of them.
TEST(WireFaultTest, WellFormedBytesHaveNoFault) {
  const auto& act = *ActRequest::descriptor();
  EXPECT_EQ(FindWireFault(EmbeddingRequest(1).SerializeAsString(), act), "");
  EXPECT_EQ(FindWireFault("", act), "");
  EXPECT_EQ(FindWireFault(LengthDelimited(1000, "anything"), act), "");  // An unknown field.
  EXPECT_THAT(FindWireFault(std::string("\x0b", 1), act),                // A group that never ends.
              HasSubstr("a group that never ends"));
  EXPECT_THAT(FindWireFault(std::string("\x0e", 1), act), HasSubstr("wire type 6"));
}

// ---------------------------------------------------------------------------------------------
// Frames that do not decode cleanly.

// A camera that drops half a frame, garbles part of it, or a header that claims more than the
// data holds: each is INVALID_ARGUMENT naming observation.image, never actions from a padded or
// garbage image; the good request beside them in the same batch is answered.
TEST_F(HostileInputTest, FramesThatDoNotDecodeCleanlyAreInvalidArgument) {
  const std::string jpeg = diffclone::testing::ReadFile(Photo("rocket.jpg"));
  const size_t scan = diffclone::testing::JpegScanStart(jpeg);
  ASSERT_NE(scan, std::string::npos);
  ASSERT_GT(jpeg.size(), scan + 1000);
  std::string garbled = jpeg;  // "FF 00" is a stuffed 0xFF: all-ones bits, no valid code.
  for (size_t k = 0; k < 20; k += 2) garbled.replace(scan + 400 + k, 2, std::string("\xff\x00", 2));
  std::string larger = jpeg;  // The frame header claims 4000x4000.
  const size_t sof = larger.find("\xff\xc0");
  ASSERT_NE(sof, std::string::npos);
  larger.replace(sof + 5, 4, std::string("\x0f\xa0\x0f\xa0", 4));
  struct Case {
    const char* what;
    std::string image;
  };
  const std::vector<Case> cases = {
      {"cut after the scan header", jpeg.substr(0, scan + 10)},
      {"cut halfway", jpeg.substr(0, jpeg.size() / 2)},
      {"garbled scan data", garbled},
      {"a header claiming 4000x4000", larger},
  };
  for (const Case& c : cases) {
    RawCallResult bad, good;
    std::thread t([&] { bad = Act(ImageRequest(c.image)); });
    good = Act(ImageRequest(jpeg));
    t.join();
    EXPECT_EQ(bad.status.error_code(), grpc::StatusCode::INVALID_ARGUMENT)
        << c.what << ": " << bad.status.error_message();
    EXPECT_THAT(bad.status.error_message(), HasSubstr("observation.image")) << c.what;
    EXPECT_THAT(bad.status.error_message(), HasSubstr("JPEG")) << c.what;
    EXPECT_THAT(bad.responses, IsEmpty()) << c.what;
    EXPECT_TRUE(good.status.ok()) << c.what << ": " << good.status.error_message();
  }
}

// ---------------------------------------------------------------------------------------------
// Numbers that are not finite.

// The tiny model's bytes with every element of `tensor` set to `value`, checksums made valid
// again: what a diverged training run's exporter writes.
std::string WithTensorFilled(const std::string& weights, const std::string& tensor, float value) {
  nlohmann::json meta = diffclone::testing::WeightsMetadata(weights);
  uint64_t data_offset = 0;
  std::memcpy(&data_offset, weights.data() + 32, 8);
  std::string out = weights;
  bool found = false;
  for (const nlohmann::json& t : meta["tensors"]) {
    if (t["name"] != tensor) continue;
    EXPECT_EQ(t["dtype"], "f32") << tensor;
    const uint64_t offset = data_offset + t["offset"].get<uint64_t>();
    for (uint64_t i = 0; i < t["nbytes"].get<uint64_t>(); i += 4) {
      std::memcpy(out.data() + offset + i, &value, 4);
    }
    found = true;
  }
  EXPECT_TRUE(found) << "the tiny model has no tensor " << tensor;
  return diffclone::testing::WithWeightsMetadata(out, meta);
}

// A checksum only says the bytes are the exporter's. NaN weights are refused at load, naming
// the file and the tensor; the server does not start (SERVING with NaN actions before).
TEST(NonFiniteWeightsTest, NaNInAWeightIsRefusedAtLoadNamingTheTensor) {
  diffclone::testing::TempDir dir;
  const std::string weights = diffclone::testing::ReadFile(diffclone::testing::TinyModel());
  const std::string path = dir.Write(
      "nan.bin", WithTensorFilled(weights, "unet.diffusion_step_encoder.1.weight", std::nanf("")));
  absl::StatusOr<std::unique_ptr<PolicyServer>> server =
      PolicyServer::Start(diffclone::testing::TestServerOptions({path}));
  ASSERT_FALSE(server.ok());
  EXPECT_THAT(server.status().message(), HasSubstr(path));
  EXPECT_THAT(server.status().message(),
              HasSubstr("tensor 'unet.diffusion_step_encoder.1.weight'[0, 0] is not finite"));
}

// Finite weights can still overflow: such a chunk is never sent. Its request fails with
// INTERNAL, diffclone_nonfinite_chunks_total counts it, and the server keeps serving.
TEST_F(HostileInputTest, AChunkThatIsNotFiniteFailsItsRequestWithInternal) {
  diffclone::testing::TempDir dir;
  const std::string weights = diffclone::testing::ReadFile(diffclone::testing::TinyModel());
  // The last layer's weights at the float maximum: its output overflows to infinity.
  const std::string path =
      dir.Write("overflow.bin", WithTensorFilled(weights, "unet.final_conv.1.weight", 3e38f));
  Start(diffclone::testing::TestServerOptions({path}));
  RawCallResult r = Act(EmbeddingRequest(5));
  EXPECT_EQ(r.status.error_code(), grpc::StatusCode::INTERNAL) << r.status.error_message();
  EXPECT_THAT(r.status.error_message(), HasSubstr("non-finite action"));
  EXPECT_THAT(r.responses, IsEmpty());
  EXPECT_EQ(MetricValue(*server_, "diffclone_nonfinite_chunks_total{model=\"pour\"}"), 1);
  EXPECT_EQ(RequestsReaching("Act", "INTERNAL", 1), 1);
}

// ---------------------------------------------------------------------------------------------
// Metrics that tell the truth.

// gRPC reports a deadline that passed as a cancellation, most often as the client's own (its
// deadline timer resets the stream); the metrics tell the two apart.
TEST_F(HostileInputTest, DeadlinesAndCancellationsAreCountedApart) {
  ServerOptions options = diffclone::testing::TestServerOptions();
  options.batcher.max_batch_size = 64;
  options.batcher.max_queue_delay = std::chrono::seconds(8);  // Nothing runs before it.
  Start(options);
  // 2 s: the server counts a cancellation with under 200 ms left as the deadline's, enough for
  // the call's transit on a loaded machine.
  RawCallResult late = Act(EmbeddingRequest(1), std::chrono::seconds(2));
  EXPECT_EQ(late.status.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
  RawCallResult late_stream =
      Raw(kControl, {EmbeddingRequest(2).SerializeAsString()}, std::chrono::seconds(2));
  EXPECT_EQ(late_stream.status.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
  EXPECT_EQ(RequestsReaching("Act", "DEADLINE_EXCEEDED", 1), 1);
  EXPECT_EQ(RequestsReaching("Control", "DEADLINE_EXCEEDED", 1), 1);

  // A client that cancels: CANCELLED.
  grpc::ClientContext context;
  std::thread cancel([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
    context.TryCancel();
  });
  RawCallResult cancelled = diffclone::testing::RawCall(channel_, &context, kAct,
                                                        {EmbeddingRequest(3).SerializeAsString()});
  cancel.join();
  EXPECT_EQ(cancelled.status.error_code(), grpc::StatusCode::CANCELLED);
  EXPECT_EQ(RequestsReaching("Act", "CANCELLED", 1), 1);
  EXPECT_EQ(Requests("Act", "DEADLINE_EXCEEDED"), 1);
}

// ---------------------------------------------------------------------------------------------
// Reproducibility.

std::vector<float> Chunk(const RawCallResult& r, int* batch_size = nullptr) {
  EXPECT_TRUE(r.status.ok()) << r.status.error_message();
  EXPECT_EQ(r.responses.size(), 1u);
  if (r.responses.empty()) return {};
  ActResponse response;
  EXPECT_TRUE(response.ParseFromString(r.responses[0]));
  if (batch_size != nullptr) *batch_size = static_cast<int>(response.batch_size());
  return {response.actions().begin(), response.actions().end()};
}

float MaxAbsDifference(const std::vector<float>& a, const std::vector<float>& b) {
  EXPECT_EQ(a.size(), b.size());
  float max = 0;
  for (size_t i = 0; i < a.size() && i < b.size(); ++i) max = std::max(max, std::abs(a[i] - b[i]));
  return max;
}

// docs/api.md, "seed": the same seeded request gives the same chunk, bit for bit when it runs
// alone again, and within kBatchedBound when other requests share its batch (the kernels'
// summation order follows the batch's shape).
TEST_F(HostileInputTest, TheSameSeedGivesTheSameChunkAloneAndInABatch) {
  constexpr float kBatchedBound = 1e-5f;  // Radians (joint targets): docs/api.md states it.
  ServerOptions options = diffclone::testing::TestServerOptions();
  options.batcher.max_batch_size = 8;
  options.batcher.max_queue_delay = std::chrono::milliseconds(300);
  Start(options);
  const std::string image = diffclone::testing::ReadFile(Photo("rocket.jpg"));
  for (const ActRequest& request : {EmbeddingRequest(7), ImageRequest(image)}) {
    int alone_batch = 0, batched_batch = 0;
    const std::vector<float> first = Chunk(Act(request), &alone_batch);
    const std::vector<float> again = Chunk(Act(request));
    EXPECT_EQ(alone_batch, 1);
    EXPECT_EQ(MaxAbsDifference(first, again), 0.0f) << "the same request alone, twice";

    std::vector<RawCallResult> others(5);
    std::vector<std::thread> threads;
    for (int i = 0; i < 5; ++i) {
      threads.emplace_back([&, i] {
        ActRequest other = request;
        other.set_seed(100 + i);
        other.mutable_observation()->set_joint_positions(0, 0.3f * i);
        others[i] = Act(other);
      });
    }
    const std::vector<float> batched = Chunk(Act(request), &batched_batch);
    for (std::thread& t : threads) t.join();
    EXPECT_GT(batched_batch, 1) << "the request ran alone: nothing to compare";
    const float difference = MaxAbsDifference(first, batched);
    std::printf("%s: max |alone - batched (%d)| = %.3g rad\n",
                request.observation().image().empty() ? "embedding" : "image", batched_batch,
                difference);
    EXPECT_LE(difference, kBatchedBound);
  }
}

}  // namespace
}  // namespace diffclone::server
