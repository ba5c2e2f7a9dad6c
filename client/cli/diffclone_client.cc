// diffclone_client: talks to a running diffclone_server from the command line.
//   diffclone_client health --target HOST:PORT     exit 0 when SERVING (a container probe)
//   diffclone_client info   --target HOST:PORT     the loaded models, as JSON
//   diffclone_client act    --target HOST:PORT --image F --joints ...   one chunk, as JSON
#include <cmath>
#include <iostream>
#include <optional>
#include <string>
#include <vector>

#include <google/protobuf/util/json_util.h>
#include <grpcpp/grpcpp.h>
#include <nlohmann/json.hpp>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/status/status.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/time/time.h"
#include "client/connection.h"
#include "client/connection_flags.h"
#include "client/tls.h"
#include "common/file.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "grpc/health/v1/health.grpc.pb.h"

ABSL_FLAG(std::string, target, "localhost:50051",
          "The server, HOST:PORT, or any gRPC target (dns:///policy:50051).");
ABSL_FLAG(absl::Duration, timeout, absl::Seconds(30), "Deadline of each call.");
ABSL_FLAG(std::string, service, "diffclone.v1.Policy",
          "health: the service to check (\"\" for the whole server).");
ABSL_FLAG(std::string, model, "", "act/info: the model (default: the server's default).");
ABSL_FLAG(std::string, image, "", "act: camera image (JPEG or PNG), sent as is.");
ABSL_FLAG(std::string, joints, "",
          "act: joint positions in radians, comma-separated (default: zeros).");
ABSL_FLAG(std::string, scheduler, "", "act: ddpm or ddim (default: the model's).");
ABSL_FLAG(int, steps, 0, "act: denoising steps (default: the model's).");
ABSL_FLAG(int, samples, 1, "act: action chunks to sample.");
ABSL_FLAG(std::optional<uint64_t>, seed, std::nullopt,
          "act: seed of the sampling noise (default: the server draws one and reports it).");
namespace {

namespace v1 = diffclone::v1;

// "Bearer TOKEN" from --token_file, or empty.
std::string g_authorization;

int Fail(const std::string& message, int code = 1) {
  std::cerr << "diffclone_client: " << message << "\n";
  return code;
}

int FailCall(const char* call, const grpc::Status& status) {
  return Fail(absl::StrCat(call, " on ", absl::GetFlag(FLAGS_target), ": ",
                           absl::StatusCodeToString(absl::StatusCode(status.error_code())), ": ",
                           status.error_message()));
}

// Every call's deadline, and its token when there is one (health checks too: harmless).
void SetDeadline(grpc::ClientContext* context) {
  context->set_deadline(std::chrono::system_clock::now() +
                        absl::ToChronoNanoseconds(absl::GetFlag(FLAGS_timeout)));
  if (!g_authorization.empty()) {
    context->AddMetadata(diffclone::client::kAuthorizationMetadata, g_authorization);
  }
}

std::string ToJson(const google::protobuf::Message& message) {
  std::string json;
  google::protobuf::util::JsonPrintOptions options;
  options.always_print_primitive_fields = true;
  options.preserve_proto_field_names = true;
  (void)google::protobuf::util::MessageToJsonString(message, &json, options);
  return json;
}

int Health(const std::shared_ptr<grpc::Channel>& channel) {
  auto stub = grpc::health::v1::Health::NewStub(channel);
  grpc::ClientContext context;
  SetDeadline(&context);
  grpc::health::v1::HealthCheckRequest request;
  request.set_service(absl::GetFlag(FLAGS_service));
  grpc::health::v1::HealthCheckResponse response;
  if (grpc::Status s = stub->Check(&context, request, &response); !s.ok()) {
    return FailCall("health check", s);
  }
  const std::string name =
      grpc::health::v1::HealthCheckResponse::ServingStatus_Name(response.status());
  std::cout << name << "\n";
  return response.status() == grpc::health::v1::HealthCheckResponse::SERVING ? 0 : 1;
}

int Info(v1::Policy::Stub& stub) {
  grpc::ClientContext context;
  SetDeadline(&context);
  v1::ListModelsResponse response;
  if (grpc::Status s = stub.ListModels(&context, v1::ListModelsRequest(), &response); !s.ok()) {
    return FailCall("ListModels", s);
  }
  std::cout << ToJson(response) << "\n";
  return 0;
}

int Act(v1::Policy::Stub& stub) {
  grpc::ClientContext info_context;
  SetDeadline(&info_context);
  v1::GetModelInfoRequest info_request;
  info_request.set_model(absl::GetFlag(FLAGS_model));
  v1::ModelInfo info;
  if (grpc::Status s = stub.GetModelInfo(&info_context, info_request, &info); !s.ok()) {
    return FailCall("GetModelInfo", s);
  }

  v1::ActRequest request;
  request.set_model(absl::GetFlag(FLAGS_model));
  v1::Observation* obs = request.mutable_observation();
  for (absl::string_view part :
       absl::StrSplit(absl::GetFlag(FLAGS_joints), ',', absl::SkipEmpty())) {
    float v;
    if (!absl::SimpleAtof(part, &v)) {
      return Fail(absl::StrCat("--joints: '", part, "' is not a number"), 2);
    }
    obs->add_joint_positions(v);
  }
  if (obs->joint_positions_size() == 0) {
    for (uint32_t j = 0; j < info.joint_dim(); ++j) obs->add_joint_positions(0);
  }
  if (const std::string path = absl::GetFlag(FLAGS_image); !path.empty()) {
    absl::StatusOr<std::string> bytes = diffclone::ReadWholeFile(path);
    if (!bytes.ok()) return Fail(absl::StrCat("--image ", bytes.status().message()), 2);
    obs->set_image(*std::move(bytes));
  } else {
    for (uint32_t i = 0; i < info.embedding_dim(); ++i) obs->add_embedding(0);
  }
  const std::string scheduler = absl::GetFlag(FLAGS_scheduler);
  if (scheduler == "ddim") {
    request.set_scheduler(v1::SCHEDULER_DDIM);
  } else if (scheduler == "ddpm") {
    request.set_scheduler(v1::SCHEDULER_DDPM);
  } else if (!scheduler.empty()) {
    return Fail(absl::StrCat("--scheduler: '", scheduler, "' is not ddpm or ddim"), 2);
  }
  if (absl::GetFlag(FLAGS_steps) < 0) return Fail("--steps must be >= 0", 2);
  if (absl::GetFlag(FLAGS_samples) < 1) return Fail("--samples must be >= 1", 2);
  request.set_num_inference_steps(absl::GetFlag(FLAGS_steps));
  request.set_num_samples(absl::GetFlag(FLAGS_samples));
  if (absl::GetFlag(FLAGS_seed).has_value()) request.set_seed(*absl::GetFlag(FLAGS_seed));

  grpc::ClientContext context;
  SetDeadline(&context);
  std::unique_ptr<grpc::ClientReader<v1::ActResponse>> reader = stub.Act(&context, request);
  v1::ActResponse response;
  nlohmann::json chunks = nlohmann::json::array();
  while (reader->Read(&response)) {
    nlohmann::json rows = nlohmann::json::array();
    for (uint32_t t = 0; t < response.horizon(); ++t) {
      rows.push_back(
          std::vector<float>(response.actions().begin() + t * response.action_dim(),
                             response.actions().begin() + (t + 1) * response.action_dim()));
    }
    chunks.push_back({{"actions", rows},
                      {"sample_index", response.sample_index()},
                      {"seed", response.seed()},
                      {"model", response.model()},
                      {"execute_steps", response.execute_steps()},
                      {"batch_size", response.batch_size()},
                      {"timing_ms", nlohmann::json::parse(ToJson(response.timings()))}});
  }
  if (grpc::Status s = reader->Finish(); !s.ok()) return FailCall("Act", s);
  std::cout << (chunks.size() == 1 ? chunks[0] : chunks).dump() << "\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "Calls a running diffclone_server:\n"
      "  diffclone_client health [--target HOST:PORT] [--service NAME]   exit 0 when SERVING\n"
      "  diffclone_client info   [--target HOST:PORT]                    loaded models (JSON)\n"
      "  diffclone_client act    [--target HOST:PORT] [--image F] [--joints j1,...]\n"
      "      [--scheduler ddpm|ddim] [--steps N] [--samples N] [--seed S]\n"
      "TLS: --tls_ca CA.pem [--tls_server_name NAME]; mutual TLS adds --tls_cert and --tls_key.\n"
      "A server with --auth_tokens needs --token_file FILE. --load_balancing round_robin\n"
      "spreads calls over every address the target resolves to.\n"
      "act prints {\"actions\": [[action_dim floats] x horizon], ...}; without --image it sends\n"
      "a zero embedding. Exit codes: 0 ok, 1 the call failed (or NOT_SERVING), 2 bad usage.");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  if (args.size() != 2) return Fail("give one command: health, info or act (see --help)", 2);
  const std::string command = args[1];
  const diffclone::client::ClientTlsOptions tls = diffclone::client::TlsOptionsFromFlags();
  if (const std::string path = diffclone::client::TokenFileFromFlags(); !path.empty()) {
    absl::StatusOr<std::string> token = diffclone::client::ReadBearerTokenFile(path);
    if (!token.ok()) return Fail(std::string(token.status().message()), 2);
    g_authorization = diffclone::client::BearerAuthorization(*token);
  }
  grpc::ChannelArguments channel_args;
  if (absl::Status s = diffclone::client::ApplyLoadBalancing(
          diffclone::client::LoadBalancingFromFlags(), &channel_args);
      !s.ok()) {
    return Fail(std::string(s.message()), 2);
  }
  absl::StatusOr<std::shared_ptr<grpc::Channel>> made =
      diffclone::client::MakeChannel(absl::GetFlag(FLAGS_target), tls, channel_args);
  if (!made.ok()) return Fail(std::string(made.status().message()), 2);
  const std::shared_ptr<grpc::Channel>& channel = *made;
  if (command == "health") return Health(channel);
  auto stub = v1::Policy::NewStub(channel);
  if (command == "info") return Info(*stub);
  if (command == "act") return Act(*stub);
  return Fail(absl::StrCat("unknown command '", command, "' (health, info or act)"), 2);
}
