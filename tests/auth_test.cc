// Bearer-token authentication (server/auth.h, client/connection.h) and the per-request and
// per-client limits (server/request_limits.h), against real policy servers on loopback serving
// the tiny parity model (tests/fixtures.md); and client-side load balancing over two servers.
// TLS with tokens is in tls_test.cc.
#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "client/connection.h"
#include "client/policy_client.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "server/auth.h"
#include "server/policy_server.h"
#include "tests/harness.h"
#include "tests/reflection_call.h"

namespace diffclone {
namespace {

using server::Authenticator;
using server::PolicyServer;
using server::ServerOptions;
using server::TokenSet;
using ::testing::HasSubstr;
using ::testing::Not;
using v1::ActRequest;
using v1::ActResponse;
namespace health = grpc::health::v1;

constexpr char kTokenA[] = "3f9c1e7a5b2d48e6a0c4b9d17e2f5a83";
constexpr char kTokenB[] = "Zm9vYmFyYmF6cXV4LXJvYm90LWI_~+/==";
constexpr char kTokenC[] = "c0ffee00c0ffee00c0ffee00c0ffee00";
constexpr char kWrongToken[] = "3f9c1e7a5b2d48e6a0c4b9d17e2f5a84";  // kTokenA's last digit off.

using testing::MetricReaching;
using testing::TinyModel;

using testing::TempDir;

std::string TokensFile() {
  return absl::StrCat("# Robots of the lab.\n", "robot-a ", kTokenA, "\n", "\n", "  robot-b\t",
                      kTokenB, "  \r\n", "# A token without a name:\n", kTokenC, "\n");
}

// One compute thread and no batching delay: these tests are about the calls, not the batches.
ServerOptions TinyServer() {
  ServerOptions options = testing::TestServerOptions();
  options.threads = 1;
  options.batcher.max_queue_delay = std::chrono::microseconds(0);
  return options;
}

std::string Target(const PolicyServer& server) { return absl::StrCat("127.0.0.1:", server.port()); }

ActRequest EmbeddingRequest(int steps = 2) {
  ActRequest r;
  for (int j = 0; j < 7; ++j) r.mutable_observation()->add_joint_positions(0.1f * j);
  for (int i = 0; i < 512; ++i) r.mutable_observation()->add_embedding(0.01f * (i % 13));
  r.set_scheduler(v1::SCHEDULER_DDIM);
  r.set_num_inference_steps(steps);
  r.set_seed(5);
  return r;
}

void PrepareContext(grpc::ClientContext* context, const std::string& authorization) {
  context->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
  if (!authorization.empty()) context->AddMetadata("authorization", authorization);
}

std::string Bearer(const std::string& token) { return absl::StrCat("Bearer ", token); }

grpc::Status CallAct(v1::Policy::Stub& stub, const ActRequest& request,
                     const std::string& authorization, int* responses = nullptr) {
  grpc::ClientContext context;
  PrepareContext(&context, authorization);
  auto reader = stub.Act(&context, request);
  ActResponse response;
  int n = 0;
  while (reader->Read(&response)) ++n;
  if (responses != nullptr) *responses = n;
  return reader->Finish();
}

grpc::Status CallGetModelInfo(v1::Policy::Stub& stub, const std::string& authorization) {
  grpc::ClientContext context;
  PrepareContext(&context, authorization);
  v1::ModelInfo info;
  return stub.GetModelInfo(&context, v1::GetModelInfoRequest(), &info);
}

grpc::Status CallListModels(v1::Policy::Stub& stub, const std::string& authorization) {
  grpc::ClientContext context;
  PrepareContext(&context, authorization);
  v1::ListModelsResponse models;
  return stub.ListModels(&context, v1::ListModelsRequest(), &models);
}

// A Control stream that has had one request answered, so the server holds it.
struct OpenStream {
  grpc::ClientContext context;
  std::unique_ptr<grpc::ClientReaderWriter<ActRequest, ActResponse>> stream;
};

// Opens a stream and has one request answered: OK, or the status the server refused it with.
grpc::Status Open(v1::Policy::Stub& stub, const std::string& authorization, OpenStream* s) {
  PrepareContext(&s->context, authorization);
  s->stream = stub.Control(&s->context);
  s->stream->Write(EmbeddingRequest());
  ActResponse response;
  if (s->stream->Read(&response)) return grpc::Status::OK;
  return s->stream->Finish();
}

// Ends an open stream from the client's side; the server's status.
grpc::Status Close(OpenStream* s) {
  s->stream->WritesDone();
  ActResponse response;
  while (s->stream->Read(&response)) {
  }
  return s->stream->Finish();
}

grpc::Status CallControl(v1::Policy::Stub& stub, const std::string& authorization) {
  OpenStream s;
  grpc::Status status = Open(stub, authorization, &s);
  return status.ok() ? Close(&s) : status;
}

grpc::Status HealthCheck(const std::shared_ptr<grpc::Channel>& channel) {
  auto stub = health::Health::NewStub(channel);
  grpc::ClientContext context;
  PrepareContext(&context, "");
  health::HealthCheckRequest request;
  request.set_service("diffclone.v1.Policy");
  health::HealthCheckResponse response;
  grpc::Status status = stub->Check(&context, request, &response);
  if (status.ok() && response.status() != health::HealthCheckResponse::SERVING) {
    return grpc::Status(grpc::StatusCode::FAILED_PRECONDITION, "not SERVING");
  }
  return status;
}

// Server reflection's list_services (tests/reflection_call.h) with `authorization`: the raw
// response and the call's status.
grpc::Status ListServices(const std::shared_ptr<grpc::Channel>& channel,
                          const std::string& authorization, std::string* response) {
  grpc::ClientContext context;
  PrepareContext(&context, authorization);
  return testing::ListServices(channel, &context, response);
}

// ---------------------------------------------------------------------------------------------
// The tokens file.

TEST(TokenSetTest, ParsesNamesCommentsBlankLinesAndCrlf) {
  absl::StatusOr<TokenSet> set = TokenSet::Parse(TokensFile(), "tokens.txt");
  ASSERT_TRUE(set.ok()) << set.status();
  EXPECT_EQ(set->size(), 3u);
  ASSERT_NE(set->Find(kTokenA), nullptr);
  EXPECT_EQ(*set->Find(kTokenA), "robot-a");
  ASSERT_NE(set->Find(kTokenB), nullptr);
  EXPECT_EQ(*set->Find(kTokenB), "robot-b");
  ASSERT_NE(set->Find(kTokenC), nullptr);
  EXPECT_EQ(*set->Find(kTokenC), "line 6");  // Named after its line.
  EXPECT_EQ(set->Find(kWrongToken), nullptr);
  EXPECT_EQ(set->Find(""), nullptr);
  EXPECT_EQ(set->Find(std::string(kTokenA) + " "), nullptr);
  EXPECT_EQ(set->Find(std::string(kTokenA).substr(1)), nullptr);
  // Names may repeat: such clients share their per-client limits.
  set = TokenSet::Parse(absl::StrCat("arm ", kTokenA, "\narm ", kTokenB, "\n"), "t");
  ASSERT_TRUE(set.ok()) << set.status();
  EXPECT_EQ(*set->Find(kTokenB), "arm");
}

TEST(TokenSetTest, ErrorsNameTheFileAndLineButNeverTheToken) {
  const std::string secret = "SECRETSECRETSECRET";
  struct Case {
    std::string text;
    std::string message;
  };
  const Case cases[] = {
      {absl::StrCat("# ok\n", "robot-a ", kTokenA, " # trailing comment\n"),
       "tokens.txt:2: expected TOKEN or NAME TOKEN, got 5 words"},
      {absl::StrCat("robot-a ", secret, "!x\n"),
       "tokens.txt:1: the token has a character a bearer token cannot hold at position 19"},
      {absl::StrCat("\n\nrobot-a ", secret, "=x\n"), "tokens.txt:3: the token has a character"},
      {absl::StrCat("=", secret, "\n"), "tokens.txt:1: the token has a character"},
      {"robot-a SECRET12345\n", "tokens.txt:1: the token is 11 characters; use 16 to 1024"},
      {absl::StrCat("robot-a ", std::string(1025, 'S'), "\n"), "the token is 1025 characters"},
      {absl::StrCat("robot-a ", secret, "\n#\nrobot-b ", secret, "\n"),
       "tokens.txt:3: the same token as line 1"},
      {absl::StrCat("robot*a ", secret, "\n"),
       "tokens.txt:1: the client name has a character other than letters, digits and ._-:@/+ at "
       "position 6"},
      {absl::StrCat(std::string(129, 'n'), " ", secret, "\n"),
       "tokens.txt:1: the client name is 129 characters; at most 128"},
      {"", "tokens.txt: holds no tokens"},
      {"# only comments\n\n   \n", "tokens.txt: holds no tokens"},
  };
  for (const Case& c : cases) {
    absl::StatusOr<TokenSet> set = TokenSet::Parse(c.text, "tokens.txt");
    ASSERT_FALSE(set.ok()) << c.message;
    EXPECT_EQ(set.status().code(), absl::StatusCode::kInvalidArgument) << c.message;
    EXPECT_THAT(std::string(set.status().message()), HasSubstr(c.message));
    EXPECT_THAT(std::string(set.status().message()), Not(HasSubstr("SECRET")));
  }
}

TEST(TokenSetTest, FileErrorsNameTheFlagAndPath) {
  TempDir dir;
  const std::string missing = dir.path() + "/missing.txt";
  absl::StatusOr<TokenSet> set = TokenSet::ReadFile(missing);
  EXPECT_THAT(std::string(set.status().message()),
              HasSubstr("auth tokens file (--auth_tokens) '" + missing + "': no such file"));
  set = TokenSet::ReadFile(dir.path());
  EXPECT_THAT(std::string(set.status().message()), HasSubstr("is a directory"));
  set = TokenSet::ReadFile("/dev/zero");
  EXPECT_THAT(std::string(set.status().message()), HasSubstr("too large for a tokens file"));
  const std::string bad = dir.Write("bad.txt", absl::StrCat("robot-a ", kTokenA, "\nshort\n"));
  set = TokenSet::ReadFile(bad);
  EXPECT_THAT(std::string(set.status().message()),
              HasSubstr("auth tokens file (--auth_tokens) " + bad + ":2: the token is 5"));
  set = TokenSet::ReadFile(dir.Write("good.txt", TokensFile()));
  ASSERT_TRUE(set.ok()) << set.status();
  EXPECT_EQ(set->size(), 3u);
}

TEST(AuthenticatorTest, SaysWhatIsMissingOrWrong) {
  TempDir dir;
  absl::StatusOr<std::unique_ptr<Authenticator>> auth =
      Authenticator::Create(dir.Write("tokens.txt", TokensFile()));
  ASSERT_TRUE(auth.ok()) << auth.status();
  using Values = std::vector<std::string>;  // Owned: the cases' views point into them.
  const std::string a = Bearer(kTokenA), wrong = Bearer(kWrongToken);
  struct Case {
    Values values;
    std::string message;
  };
  const Case cases[] = {
      {Values{}, "authorization metadata: missing"},
      {Values{a, a}, "authorization metadata: sent 2 times; send it once"},
      {Values{""}, "authorization metadata: holds no token"},
      {Values{"Bearer"}, "holds no token"},
      {Values{"Bearer   "}, "holds no token"},
      {Values{kTokenA}, "is not of the form \"Bearer TOKEN\""},
      {Values{absl::StrCat("Basic ", kTokenA)}, "is not of the form \"Bearer TOKEN\""},
      {Values{absl::StrCat("Bearer:", kTokenA)}, "is not of the form"},
      {Values{wrong}, "authorization metadata: the bearer token is not valid on this server"},
  };
  for (const Case& c : cases) {
    const std::vector<absl::string_view> views(c.values.begin(), c.values.end());
    absl::StatusOr<std::string> who = (*auth)->AuthenticateValues(views);
    ASSERT_FALSE(who.ok()) << c.message;
    EXPECT_EQ(who.status().code(), absl::StatusCode::kUnauthenticated);
    EXPECT_THAT(std::string(who.status().message()), HasSubstr(c.message));
    EXPECT_THAT(std::string(who.status().message()), HasSubstr("\"authorization: Bearer TOKEN\""));
    EXPECT_THAT(std::string(who.status().message()), Not(HasSubstr("3f9c1e7a")));
  }
  // The scheme's case and the blanks around the token do not matter.
  for (const std::string& value :
       {a, absl::StrCat("bearer ", kTokenA), absl::StrCat("BEARER \t", kTokenA, " ")}) {
    absl::StatusOr<std::string> who = (*auth)->AuthenticateValues({value});
    ASSERT_TRUE(who.ok()) << value << ": " << who.status();
    EXPECT_EQ(*who, "robot-a");
  }
  EXPECT_EQ(*(*auth)->AuthenticateValues({Bearer(kTokenC)}), "line 6");
}

TEST(PeerHostTest, DropsThePort) {
  EXPECT_EQ(server::PeerHost("ipv4:10.0.0.7:41234"), "10.0.0.7");
  EXPECT_EQ(server::PeerHost("ipv6:[::1]:5000"), "::1");
  EXPECT_EQ(server::PeerHost("ipv6:%5B::1%5D:5000"), "::1");
  EXPECT_EQ(server::PeerHost("ipv6:%5Bfe80::1%25eth0%5D:5000"), "fe80::1%eth0");
  EXPECT_EQ(server::PeerHost("unix:/run/policy.sock"), "unix:/run/policy.sock");
}

// ---------------------------------------------------------------------------------------------
// A server with tokens.

class AuthServerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new TempDir();
    ServerOptions options = TinyServer();
    options.auth_tokens_file = dir_->Write("tokens.txt", TokensFile());
    options.limits.max_streams_per_client = 2;
    server_ = testing::StartTestServer(options).release();
  }
  static void TearDownTestSuite() {
    delete server_;
    delete dir_;
    server_ = nullptr;
  }
  void SetUp() override {
    ASSERT_NE(server_, nullptr);
    channel_ = grpc::CreateChannel(Target(*server_), grpc::InsecureChannelCredentials());
    stub_ = v1::Policy::NewStub(channel_);
  }
  client::PolicyClientOptions ClientOptions() const {
    return {.target = Target(*server_),
            .scheduler = "ddim",
            .num_inference_steps = 2,
            .timeout = absl::Seconds(60)};
  }

  static TempDir* dir_;
  static PolicyServer* server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::Policy::Stub> stub_;
};
TempDir* AuthServerTest::dir_ = nullptr;
PolicyServer* AuthServerTest::server_ = nullptr;

TEST_F(AuthServerTest, EveryPolicyCallNeedsAValidToken) {
  struct Case {
    const char* name;
    std::string authorization;
    std::string message;  // Empty: accepted.
  };
  const Case cases[] = {
      {"no token", "", "authorization metadata: missing"},
      {"wrong token", Bearer(kWrongToken), "the bearer token is not valid on this server"},
      {"no scheme", kTokenA, "is not of the form \"Bearer TOKEN\""},
      {"robot-a", Bearer(kTokenA), ""},
      {"robot-b", Bearer(kTokenB), ""},
      {"unnamed", Bearer(kTokenC), ""},
  };
  for (const Case& c : cases) {
    int responses = -1;
    const grpc::Status act = CallAct(*stub_, EmbeddingRequest(), c.authorization, &responses);
    const grpc::Status control = CallControl(*stub_, c.authorization);
    const grpc::Status info = CallGetModelInfo(*stub_, c.authorization);
    const grpc::Status list = CallListModels(*stub_, c.authorization);
    for (const auto& [call, status] :
         {std::pair{"Act", act}, std::pair{"Control", control}, std::pair{"GetModelInfo", info},
          std::pair{"ListModels", list}}) {
      if (c.message.empty()) {
        EXPECT_TRUE(status.ok()) << c.name << ", " << call << ": " << status.error_message();
      } else {
        EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAUTHENTICATED) << c.name << ", " << call;
        EXPECT_THAT(status.error_message(), HasSubstr(c.message)) << c.name << ", " << call;
        EXPECT_THAT(status.error_message(), Not(HasSubstr("3f9c1e7a"))) << c.name;
      }
    }
    EXPECT_EQ(responses, c.message.empty() ? 1 : 0) << c.name;
  }
  // Rejected calls are counted by method and code.
  for (const char* method : {"Act", "Control", "GetModelInfo", "ListModels"}) {
    EXPECT_GE(
        MetricReaching(*server_,
                       absl::StrCat("diffclone_requests_total{code=\"UNAUTHENTICATED\",method=\"",
                                    method, "\"}"),
                       3),
        3)
        << method;
  }
}

TEST_F(AuthServerTest, HealthNeedsNoToken) {
  EXPECT_TRUE(HealthCheck(channel_).ok());
  auto client = client::PolicyClient::Create(ClientOptions());
  ASSERT_TRUE(client.ok()) << client.status();
  EXPECT_TRUE((*client)->WaitForServing(absl::Seconds(20)).ok());
  // ... but the policy does.
  EXPECT_EQ((*client)->GetModelInfo().status().code(), absl::StatusCode::kUnauthenticated);
}

TEST_F(AuthServerTest, ReflectionNeedsAToken) {
  std::string response;
  grpc::Status status = ListServices(channel_, "", &response);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAUTHENTICATED) << status.error_message();
  EXPECT_THAT(status.error_message(), HasSubstr("authorization metadata: missing"));
  // The answer was replaced by an in-band error: nothing of the services leaks.
  EXPECT_THAT(response, Not(HasSubstr("diffclone.v1.Policy")));
  EXPECT_THAT(response, HasSubstr("authorization metadata: missing"));
  EXPECT_GE(MetricReaching(*server_,
                           "diffclone_requests_total{code=\"UNAUTHENTICATED\",method="
                           "\"ServerReflectionInfo\"}",
                           1),
            1);

  response.clear();
  status = ListServices(channel_, Bearer(kWrongToken), &response);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_THAT(response, Not(HasSubstr("diffclone.v1.Policy")));

  // A stream that asks nothing has no answer to replace: it gets the status alone, with the
  // same message (docs/api.md, "Authentication").
  grpc::ClientContext silent;
  PrepareContext(&silent, "");
  testing::RawCallResult asked_nothing =
      testing::RawCall(channel_, &silent, testing::kReflectionMethod, {});
  EXPECT_EQ(asked_nothing.status.error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_THAT(asked_nothing.status.error_message(), HasSubstr("authorization metadata: missing"));
  EXPECT_TRUE(asked_nothing.responses.empty());

  response.clear();
  status = ListServices(channel_, Bearer(kTokenB), &response);
  EXPECT_TRUE(status.ok()) << status.error_message();
  EXPECT_THAT(response, HasSubstr("diffclone.v1.Policy"));
}

TEST_F(AuthServerTest, PolicyClientSendsItsToken) {
  client::PolicyClientOptions options = ClientOptions();
  options.bearer_token = kTokenA;
  auto client = client::PolicyClient::Create(options);
  ASSERT_TRUE(client.ok()) << client.status();
  ASSERT_TRUE((*client)->WaitForServing(absl::Seconds(20)).ok());
  absl::StatusOr<v1::ModelInfo> info = (*client)->GetModelInfo();
  ASSERT_TRUE(info.ok()) << info.status();
  std::vector<double> joints(info->joint_dim(), 0.1);
  std::vector<float> embedding(info->embedding_dim(), 0.5f);
  const client::Observation obs{.joint_positions = joints, .embedding = embedding};
  absl::StatusOr<client::ActionChunk> chunk = (*client)->Act(obs);
  EXPECT_TRUE(chunk.ok()) << chunk.status();
  chunk = (*client)->ActAsync(obs).get();
  EXPECT_TRUE(chunk.ok()) << chunk.status();
  std::unique_ptr<client::ControlStream> stream = (*client)->OpenControl();
  for (int i = 0; i < 3; ++i) {
    chunk = stream->Send(obs).get();
    EXPECT_TRUE(chunk.ok()) << chunk.status();
  }
  EXPECT_EQ(stream->streams_opened(), 1);

  // From a file, in either of its forms.
  TempDir dir;
  for (const std::string& text :
       {absl::StrCat(kTokenB, "\n"), absl::StrCat("# mine\n\nrobot-b ", kTokenB, "\n")}) {
    options = ClientOptions();
    options.token_file = dir.Write("robot.token", text);
    client = client::PolicyClient::Create(options);
    ASSERT_TRUE(client.ok()) << client.status();
    chunk = (*client)->Act(obs);
    EXPECT_TRUE(chunk.ok()) << chunk.status();
    stream = (*client)->OpenControl();
    chunk = stream->Send(obs).get();
    EXPECT_TRUE(chunk.ok()) << chunk.status();
  }

  // A wrong token: every call is UNAUTHENTICATED, with the call and target first.
  options = ClientOptions();
  options.bearer_token = kWrongToken;
  client = client::PolicyClient::Create(options);
  ASSERT_TRUE(client.ok()) << client.status();
  chunk = (*client)->Act(obs);
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kUnauthenticated);
  EXPECT_THAT(std::string(chunk.status().message()), HasSubstr("Act on " + Target(*server_)));
  EXPECT_THAT(std::string(chunk.status().message()), HasSubstr("not valid"));
  stream = (*client)->OpenControl();
  chunk = stream->Send(obs).get();
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kUnauthenticated);
  EXPECT_THAT(std::string(chunk.status().message()), HasSubstr("Control on"));
}

TEST(PolicyClientTokenTest, BadTokenOptionsAreRefusedAtCreate) {
  TempDir dir;
  struct Case {
    client::PolicyClientOptions options;
    std::string message;
  };
  const std::string two = dir.Write("two.token", absl::StrCat(kTokenA, "\n# x\n", kTokenB, "\n"));
  const std::string none = dir.Write("none.token", "# nothing here\n\n");
  const std::string bad = dir.Write("bad.token", "robot-a SECRET\"TOKEN\n");
  const std::string words = dir.Write("words.token", "a b c\n");
  const Case cases[] = {
      {{.target = "127.0.0.1:1", .bearer_token = kTokenA, .token_file = two},
       "bearer_token and token_file (--token_file) are both set"},
      {{.target = "127.0.0.1:1", .bearer_token = "has space"},
       "bearer_token: the token has a character a bearer token cannot hold at position 4"},
      {{.target = "127.0.0.1:1", .token_file = dir.path() + "/missing.token"},
       "token_file (--token_file) '" + dir.path() + "/missing.token': no such file"},
      {{.target = "127.0.0.1:1", .token_file = dir.path()}, "is a directory"},
      // A file without an end (or a wrong path into /dev) is refused, not read forever.
      {{.target = "127.0.0.1:1", .token_file = "/dev/zero"},
       "'/dev/zero': too large for a token file"},
      {{.target = "127.0.0.1:1", .token_file = two},
       "'" + two + "': holds more than one token (lines 1 and 3)"},
      {{.target = "127.0.0.1:1", .token_file = none}, "'" + none + "': holds no token"},
      {{.target = "127.0.0.1:1", .token_file = bad},
       "'" + bad +
           "', line 1: the token has a character a bearer token cannot hold at "
           "position 7"},
      {{.target = "127.0.0.1:1", .token_file = words}, "line 1: expected TOKEN or NAME TOKEN"},
      {{.target = "127.0.0.1:1", .load_balancing = "random"},
       "load_balancing (--load_balancing): 'random' is not \"\" (gRPC's default), "
       "\"pick_first\" or \"round_robin\""},
  };
  for (const Case& c : cases) {
    auto client = client::PolicyClient::Create(c.options);
    ASSERT_FALSE(client.ok()) << c.message;
    EXPECT_EQ(client.status().code(), absl::StatusCode::kInvalidArgument) << c.message;
    EXPECT_THAT(std::string(client.status().message()), HasSubstr(c.message));
    EXPECT_THAT(std::string(client.status().message()), Not(HasSubstr("SECRET")));
  }
}

TEST_F(AuthServerTest, StreamsPerClientCountByTokenName) {
  // A stream an earlier test cancelled may take a moment to end on the server.
  for (int i = 0; i < 100 && server_->service().StreamsOf("client 'robot-a'") != 0; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  // The limit is 2 per name: robot-a's third stream is refused while robot-b opens its own.
  std::vector<std::unique_ptr<OpenStream>> a;
  for (int i = 0; i < 2; ++i) {
    a.push_back(std::make_unique<OpenStream>());
    grpc::Status s = Open(*stub_, Bearer(kTokenA), a.back().get());
    ASSERT_TRUE(s.ok()) << i << ": " << s.error_message();
  }
  EXPECT_EQ(server_->service().StreamsOf("client 'robot-a'"), 2);
  OpenStream third;
  grpc::Status refused = Open(*stub_, Bearer(kTokenA), &third);
  EXPECT_EQ(refused.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << refused.error_message();
  EXPECT_THAT(refused.error_message(),
              HasSubstr("client 'robot-a' already has 2 open Control streams, the server's "
                        "limit per client (--max_streams_per_client)"));
  OpenStream b;
  grpc::Status other = Open(*stub_, Bearer(kTokenB), &b);
  EXPECT_TRUE(other.ok()) << other.error_message();
  EXPECT_TRUE(Close(&b).ok());
  // Closing one frees its slot at once.
  EXPECT_TRUE(Close(a[0].get()).ok());
  OpenStream again;
  grpc::Status reopened = Open(*stub_, Bearer(kTokenA), &again);
  EXPECT_TRUE(reopened.ok()) << reopened.error_message();
  EXPECT_TRUE(Close(&again).ok());
  EXPECT_TRUE(Close(a[1].get()).ok());
  EXPECT_EQ(server_->service().StreamsOf("client 'robot-a'"), 0);
}

// SIGHUP's path: the file is read again; a bad file leaves the tokens in use.
TEST(AuthReloadTest, ReloadSwapsTheTokens) {
  TempDir dir;
  ServerOptions options = TinyServer();
  options.auth_tokens_file = dir.Write("tokens.txt", absl::StrCat("robot-a ", kTokenA, "\n"));
  std::unique_ptr<PolicyServer> server = testing::StartTestServer(options);
  ASSERT_NE(server, nullptr);
  auto stub =
      v1::Policy::NewStub(grpc::CreateChannel(Target(*server), grpc::InsecureChannelCredentials()));
  EXPECT_TRUE(CallGetModelInfo(*stub, Bearer(kTokenA)).ok());
  EXPECT_EQ(CallGetModelInfo(*stub, Bearer(kTokenB)).error_code(),
            grpc::StatusCode::UNAUTHENTICATED);

  dir.Write("tokens.txt", absl::StrCat("robot-b ", kTokenB, "\n"));
  ASSERT_TRUE(server->ReloadAuthTokens().ok());
  EXPECT_EQ(CallGetModelInfo(*stub, Bearer(kTokenA)).error_code(),
            grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_TRUE(CallGetModelInfo(*stub, Bearer(kTokenB)).ok());

  dir.Write("tokens.txt", "robot-c tooshort\n");
  absl::Status s = server->ReloadAuthTokens();
  EXPECT_THAT(std::string(s.message()), HasSubstr("tokens.txt:1: the token is 8 characters"));
  EXPECT_TRUE(CallGetModelInfo(*stub, Bearer(kTokenB)).ok());

  std::unique_ptr<PolicyServer> open = testing::StartTestServer(TinyServer());
  ASSERT_NE(open, nullptr);
  EXPECT_EQ(open->ReloadAuthTokens().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(open->authenticator(), nullptr);
}

// A bad tokens file fails the start before any model loads.
TEST(AuthStartTest, BadTokensFileFailsTheStartFirst) {
  ServerOptions options = TinyServer();
  options.weights = {"/nonexistent/model.bin"};
  options.auth_tokens_file = "/nonexistent/tokens.txt";
  absl::StatusOr<std::unique_ptr<PolicyServer>> server = PolicyServer::Start(options);
  ASSERT_FALSE(server.ok());
  EXPECT_THAT(
      std::string(server.status().message()),
      HasSubstr("auth tokens file (--auth_tokens) '/nonexistent/tokens.txt': no such file"));
}

// The binary: --auth_tokens over plaintext warns; SIGHUP reloads; SIGTERM still drains.
TEST(AuthProcessTest, WarnsOverPlaintextAndReloadsOnSighup) {
  TempDir dir;
  const std::string tokens = dir.Write("tokens.txt", absl::StrCat("robot-a ", kTokenA, "\n"));
  const std::string err_path = dir.path() + "/stderr.txt";
  int out[2];
  ASSERT_EQ(pipe(out), 0);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_adddup2(&actions, out[1], STDOUT_FILENO);
  posix_spawn_file_actions_addclose(&actions, out[0]);
  posix_spawn_file_actions_addopen(&actions, STDERR_FILENO, err_path.c_str(),
                                   O_WRONLY | O_CREAT | O_TRUNC, 0600);
  const std::string binary = testing::BinaryPath("server/diffclone_server");
  std::vector<std::string> args = {binary,
                                   "--weights=" + TinyModel(),
                                   "--host=127.0.0.1",
                                   "--port=0",
                                   "--metrics_port=-1",
                                   "--threads=1",
                                   "--auth_tokens=" + tokens};
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  pid_t pid;
  ASSERT_EQ(posix_spawn(&pid, binary.c_str(), &actions, nullptr, argv.data(), environ), 0);
  posix_spawn_file_actions_destroy(&actions);
  close(out[1]);
  FILE* child_out = fdopen(out[0], "r");
  char line[1024] = {0};
  ASSERT_NE(fgets(line, sizeof(line), child_out), nullptr)
      << "errno " << errno << "; stderr: " << testing::ReadFile(err_path);
  const std::string serving = line;
  EXPECT_THAT(serving, HasSubstr(", 1 bearer token"));
  const size_t colon = serving.rfind("127.0.0.1:");
  ASSERT_NE(colon, std::string::npos) << serving;
  const int port = std::stoi(serving.substr(colon + 10));
  EXPECT_THAT(testing::ReadFile(err_path),
              HasSubstr("warning: --auth_tokens without --tls_cert/--tls_key"));

  auto stub = v1::Policy::NewStub(
      grpc::CreateChannel(absl::StrCat("127.0.0.1:", port), grpc::InsecureChannelCredentials()));
  EXPECT_TRUE(CallGetModelInfo(*stub, Bearer(kTokenA)).ok());
  dir.Write("tokens.txt", absl::StrCat("robot-b ", kTokenB, "\nrobot-c ", kTokenC, "\n"));
  // To every thread: the kernel may deliver a process's signal to any thread that does not
  // block it, libraries' threads started before main (OpenBLAS's) included, and the server
  // must reload, not die, whichever gets it.
  int threads = 0;
  for (const auto& task :
       std::filesystem::directory_iterator(absl::StrCat("/proc/", pid, "/task"))) {
    const pid_t tid = std::stoi(task.path().filename().string());
    if (syscall(SYS_tgkill, pid, tid, SIGHUP) == 0) ++threads;
  }
  ASSERT_GT(threads, 1);
  ASSERT_NE(fgets(line, sizeof(line), child_out), nullptr)
      << "errno " << errno << "; stderr: " << testing::ReadFile(err_path);
  EXPECT_THAT(std::string(line), HasSubstr("SIGHUP: 2 bearer tokens from " + tokens));
  EXPECT_EQ(CallGetModelInfo(*stub, Bearer(kTokenA)).error_code(),
            grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_TRUE(CallGetModelInfo(*stub, Bearer(kTokenC)).ok());

  ASSERT_EQ(kill(pid, SIGTERM), 0);
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  ASSERT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), 0);
  fclose(child_out);
}

// ---------------------------------------------------------------------------------------------
// Limits.

class LimitsTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    ServerOptions options = TinyServer();
    options.limits.max_image_width = 300;
    options.limits.max_image_height = 280;
    options.limits.max_image_pixels = 260 * 260;
    options.limits.max_samples = 2;
    options.limits.max_steps = 5;
    options.limits.max_streams_per_client = 2;
    server_ = testing::StartTestServer(options).release();
  }
  static void TearDownTestSuite() {
    delete server_;
    server_ = nullptr;
  }
  void SetUp() override {
    ASSERT_NE(server_, nullptr);
    stub_ = v1::Policy::NewStub(
        grpc::CreateChannel(Target(*server_), grpc::InsecureChannelCredentials()));
  }
  static ActRequest RawImageRequest(int width, int height) {
    ActRequest r = EmbeddingRequest();
    r.mutable_observation()->clear_embedding();
    r.mutable_observation()->set_image(std::string(size_t(width) * height * 3, '\x60'));
    r.mutable_observation()->set_image_width(width);
    r.mutable_observation()->set_image_height(height);
    return r;
  }

  static PolicyServer* server_;
  std::unique_ptr<v1::Policy::Stub> stub_;
};
PolicyServer* LimitsTest::server_ = nullptr;

TEST_F(LimitsTest, EachLimitNamesItsFieldAndFlag) {
  // rocket.jpg is 640 x 427: over the width limit, known from its header.
  ActRequest jpeg = EmbeddingRequest();
  jpeg.mutable_observation()->clear_embedding();
  jpeg.mutable_observation()->set_image(
      testing::ReadFile(std::string(DIFFCLONE_SOURCE_DIR) + "/tests/data/photos/rocket.jpg"));
  ActRequest samples = EmbeddingRequest();
  samples.set_num_samples(3);
  ActRequest steps = EmbeddingRequest(6);
  ActRequest default_steps = EmbeddingRequest(0);  // The tiny model's default is 50.
  ActRequest ddpm = EmbeddingRequest(0);
  ddpm.set_scheduler(v1::SCHEDULER_DDPM);
  struct Case {
    const char* name;
    ActRequest request;
    std::string message;
  };
  const Case cases[] = {
      {"raw too wide", RawImageRequest(301, 260),
       "observation.image: 301 x 260 is wider than the server's limit of 300 pixels "
       "(--max_image_width)"},
      {"raw too tall", RawImageRequest(260, 281),
       "observation.image: 260 x 281 is taller than the server's limit of 280 pixels "
       "(--max_image_height)"},
      {"raw too many pixels", RawImageRequest(300, 260),
       "observation.image: 300 x 260 is 78000 pixels, over the server's limit of 67600 "
       "(--max_image_pixels)"},
      {"encoded too wide", jpeg,
       "observation.image: 640 x 427 is wider than the server's limit of 300 pixels "
       "(--max_image_width)"},
      {"samples", samples, "num_samples: 3 is over the server's limit of 2 (--max_samples)"},
      {"steps", steps, "num_inference_steps: 6 is over the server's limit of 5 (--max_steps)"},
      {"default steps", default_steps,
       "num_inference_steps: unset, so model 'pour''s default of 50 applies, which is over the "
       "server's limit of 5 (--max_steps); set num_inference_steps to at most 5"},
      {"ddpm default steps", ddpm, "(--max_steps)"},
  };
  for (const Case& c : cases) {
    int responses = -1;
    grpc::Status status = CallAct(*stub_, c.request, "", &responses);
    EXPECT_EQ(status.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << c.name;
    EXPECT_THAT(status.error_message(), HasSubstr(c.message)) << c.name;
    EXPECT_EQ(responses, 0) << c.name;
  }
  // At the limits: accepted.
  for (const ActRequest& ok : {RawImageRequest(260, 260), EmbeddingRequest(5)}) {
    ActRequest r = ok;
    r.set_num_samples(2);
    int responses = -1;
    grpc::Status status = CallAct(*stub_, r, "", &responses);
    EXPECT_TRUE(status.ok()) << status.error_message();
    EXPECT_EQ(responses, 2);
  }
  // A Control stream's request is checked the same way (and ends the stream).
  OpenStream s;
  PrepareContext(&s.context, "");
  s.stream = stub_->Control(&s.context);
  s.stream->Write(steps);
  ActResponse response;
  EXPECT_FALSE(s.stream->Read(&response));
  grpc::Status status = s.stream->Finish();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(status.error_message(), HasSubstr("request 0: num_inference_steps: 6 is over"));
}

TEST_F(LimitsTest, StreamsPerClientCountByAddressWithoutTokens) {
  const std::string client = "client address 127.0.0.1";
  std::vector<std::unique_ptr<OpenStream>> open;
  for (int i = 0; i < 2; ++i) {
    open.push_back(std::make_unique<OpenStream>());
    grpc::Status s = Open(*stub_, "", open.back().get());
    ASSERT_TRUE(s.ok()) << i << ": " << s.error_message();
  }
  EXPECT_EQ(server_->service().StreamsOf(client), 2);
  // A new channel is the same client: the limit is per address, not per connection.
  auto other_stub = v1::Policy::NewStub(
      grpc::CreateCustomChannel(Target(*server_), grpc::InsecureChannelCredentials(), [] {
        grpc::ChannelArguments args;
        args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
        return args;
      }()));
  for (v1::Policy::Stub* stub : {stub_.get(), other_stub.get()}) {
    OpenStream refused;
    grpc::Status s = Open(*stub, "", &refused);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
    EXPECT_THAT(s.error_message(),
                HasSubstr(client + " already has 2 open Control streams, the server's limit per "
                                   "client (--max_streams_per_client); end one before opening "
                                   "another"));
  }
  EXPECT_GE(MetricReaching(*server_,
                           "diffclone_requests_total{code=\"RESOURCE_EXHAUSTED\","
                           "method=\"Control\"}",
                           2),
            2);
  // Act is not limited by streams.
  EXPECT_TRUE(CallAct(*stub_, EmbeddingRequest(), "").ok());

  // Through the client library: the refusal fails the request, and once a stream ends the
  // next Send opens a new one that is accepted.
  auto policy = client::PolicyClient::Create(
      {.target = Target(*server_), .scheduler = "ddim", .num_inference_steps = 2});
  ASSERT_TRUE(policy.ok()) << policy.status();
  std::vector<double> joints(7, 0.1);
  std::vector<float> embedding(512, 0.5f);
  const client::Observation obs{.joint_positions = joints, .embedding = embedding};
  std::unique_ptr<client::ControlStream> stream = (*policy)->OpenControl();
  absl::StatusOr<client::ActionChunk> chunk = stream->Send(obs).get();
  EXPECT_EQ(chunk.status().code(), absl::StatusCode::kResourceExhausted) << chunk.status();
  EXPECT_TRUE(Close(open[0].get()).ok());
  chunk = stream->Send(obs).get();
  EXPECT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(stream->streams_opened(), 2);
  stream.reset();
  EXPECT_TRUE(Close(open[1].get()).ok());
  // Every slot comes back, also from a stream the client cancelled.
  for (int i = 0; i < 100 && server_->service().StreamsOf(client) != 0; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  EXPECT_EQ(server_->service().StreamsOf(client), 0);
}

// ---------------------------------------------------------------------------------------------
// Client-side load balancing: one target that resolves to two servers, each serving another
// default model, so every chunk says which server computed it.

class LoadBalancingTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    for (const char* file : {"model.bin", "model_scoop.bin"}) {
      ServerOptions options = TinyServer();
      options.weights = {TinyModel(file)};
      servers_.push_back(testing::StartTestServer(options).release());
    }
  }
  static void TearDownTestSuite() {
    for (PolicyServer* s : servers_) delete s;
    servers_.clear();
  }
  void SetUp() override {
    for (PolicyServer* s : servers_) ASSERT_NE(s, nullptr);
  }
  // "ipv4:127.0.0.1:P1,127.0.0.1:P2": gRPC's static list of addresses.
  static std::string BothServers() {
    return absl::StrCat("ipv4:127.0.0.1:", servers_[0]->port(), ",127.0.0.1:", servers_[1]->port());
  }
  static std::unique_ptr<client::PolicyClient> Client(const std::string& load_balancing) {
    auto client = client::PolicyClient::Create({.target = BothServers(),
                                                .scheduler = "ddim",
                                                .num_inference_steps = 2,
                                                .timeout = absl::Seconds(60),
                                                .load_balancing = load_balancing});
    EXPECT_TRUE(client.ok()) << client.status();
    if (!client.ok()) return nullptr;
    EXPECT_TRUE((*client)->WaitForServing(absl::Seconds(20)).ok());
    return *std::move(client);
  }
  static constexpr char kActsOk[] = "diffclone_requests_total{code=\"OK\",method=\"Act\"}";
  static double ActsServed(PolicyServer* s) {
    return std::max(0.0, testing::MetricValue(*s, kActsOk));
  }

  static std::vector<PolicyServer*> servers_;
};
std::vector<PolicyServer*> LoadBalancingTest::servers_;

TEST_F(LoadBalancingTest, RoundRobinSpreadsCallsOverEveryAddress) {
  std::unique_ptr<client::PolicyClient> client = Client("round_robin");
  ASSERT_NE(client, nullptr);
  std::vector<double> joints(7, 0.1);
  std::vector<float> embedding(512, 0.5f);
  const client::Observation obs{.joint_positions = joints, .embedding = embedding};
  const double before[2] = {ActsServed(servers_[0]), ActsServed(servers_[1])};
  // round_robin picks among the connections that are ready; give the second a moment.
  std::multiset<std::string> models;
  for (int i = 0; i < 200 && (models.count("pour") < 3 || models.count("scoop") < 3); ++i) {
    absl::StatusOr<client::ActionChunk> chunk = client->Act(obs);
    ASSERT_TRUE(chunk.ok()) << chunk.status();
    models.insert(chunk->model);
    if (models.count("scoop") == 0 || models.count("pour") == 0) {
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
  }
  EXPECT_GE(models.count("pour"), 3u);
  EXPECT_GE(models.count("scoop"), 3u);
  // Once both are ready, calls alternate.
  std::vector<std::string> next;
  for (int i = 0; i < 6; ++i) next.push_back(client->Act(obs)->model);
  for (int i = 1; i < 6; ++i) EXPECT_NE(next[i], next[i - 1]) << i;
  // Each server's own count agrees.
  for (int i : {0, 1}) {
    EXPECT_GE(MetricReaching(*servers_[i], kActsOk, before[i] + 3) - before[i], 3) << i;
  }
  // Control streams too: consecutive streams go to the next server.
  std::set<std::string> stream_models;
  for (int i = 0; i < 4; ++i) {
    std::unique_ptr<client::ControlStream> stream = client->OpenControl();
    absl::StatusOr<client::ActionChunk> chunk = stream->Send(obs).get();
    ASSERT_TRUE(chunk.ok()) << chunk.status();
    stream_models.insert(chunk->model);
  }
  EXPECT_EQ(stream_models, (std::set<std::string>{"pour", "scoop"}));
}

TEST_F(LoadBalancingTest, PickFirstStaysOnOneServer) {
  for (const std::string policy : {"", "pick_first"}) {
    std::unique_ptr<client::PolicyClient> client = Client(policy);
    ASSERT_NE(client, nullptr);
    std::vector<double> joints(7, 0.1);
    std::vector<float> embedding(512, 0.5f);
    const client::Observation obs{.joint_positions = joints, .embedding = embedding};
    std::set<std::string> models;
    for (int i = 0; i < 10; ++i) {
      absl::StatusOr<client::ActionChunk> chunk = client->Act(obs);
      ASSERT_TRUE(chunk.ok()) << chunk.status();
      models.insert(chunk->model);
    }
    EXPECT_EQ(models.size(), 1u) << "'" << policy << "'";
  }
}

TEST(LoadBalancingOptionTest, SetsThePolicyName) {
  auto policy_of = [](const grpc::ChannelArguments& args) -> std::string {
    const grpc_channel_args c = args.c_channel_args();
    for (size_t i = 0; i < c.num_args; ++i) {
      if (std::string(c.args[i].key) == GRPC_ARG_LB_POLICY_NAME) return c.args[i].value.string;
    }
    return "(unset)";
  };
  grpc::ChannelArguments args;
  EXPECT_TRUE(client::ApplyLoadBalancing("", &args).ok());
  EXPECT_EQ(policy_of(args), "(unset)");
  ASSERT_TRUE(client::ApplyLoadBalancing("round_robin", &args).ok());
  EXPECT_EQ(policy_of(args), "round_robin");
  EXPECT_EQ(client::ApplyLoadBalancing("grpclb", &args).code(), absl::StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace diffclone
