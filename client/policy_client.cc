#include "client/policy_client.h"

#include <chrono>
#include <cmath>
#include <system_error>
#include <thread>
#include <utility>

#include <grpcpp/grpcpp.h>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "client/policy_channel.h"
#include "common/status_macros.h"

namespace diffclone::client {

namespace health = grpc::health::v1;

constexpr char kServiceName[] = "diffclone.v1.Policy";

namespace internal {

absl::Status CallError(absl::string_view call, const std::string& target,
                       const grpc::Status& status) {
  return absl::Status(static_cast<absl::StatusCode>(status.error_code()),
                      absl::StrCat(call, " on ", target, ": ", status.error_message()));
}

absl::Status Malformed(absl::string_view call, const std::string& target, absl::string_view what) {
  return absl::InternalError(absl::StrCat(call, " on ", target, ": malformed response: ", what));
}

void SetDeadline(grpc::ClientContext* context, absl::Duration timeout) {
  context->set_deadline(std::chrono::system_clock::now() + absl::ToChronoNanoseconds(timeout));
}

void PrepareContext(grpc::ClientContext* context, const PolicyChannel& channel,
                    absl::Duration timeout) {
  SetDeadline(context, timeout);
  if (!channel.authorization.empty()) {
    context->AddMetadata(kAuthorizationMetadata, channel.authorization);
  }
}

absl::StatusOr<ActionChunk> ToChunk(absl::string_view call, const std::string& target,
                                    const v1::ActResponse& r) {
  auto malformed = [&](absl::string_view what) { return Malformed(call, target, what); };
  if (r.horizon() == 0) return malformed("horizon is 0");
  if (r.action_dim() == 0) return malformed("action_dim is 0");
  if (uint64_t{r.horizon()} * r.action_dim() != static_cast<uint64_t>(r.actions_size())) {
    return malformed(absl::StrCat("actions has ", r.actions_size(),
                                  " values, horizon x action_dim is ", r.horizon(), " x ",
                                  r.action_dim()));
  }
  if (r.execute_steps() == 0 || r.execute_steps() > r.horizon()) {
    return malformed(absl::StrCat("execute_steps is ", r.execute_steps(), ", not in [1, horizon ",
                                  r.horizon(), "]"));
  }
  for (int i = 0; i < r.actions_size(); ++i) {
    if (!std::isfinite(r.actions(i))) {
      return malformed(absl::StrCat("actions[", i, "] is ", r.actions(i)));
    }
  }
  ActionChunk chunk;
  chunk.horizon = static_cast<int>(r.horizon());
  chunk.action_dim = static_cast<int>(r.action_dim());
  chunk.execute_steps = static_cast<int>(r.execute_steps());
  chunk.actions.assign(r.actions().begin(), r.actions().end());
  chunk.seed = r.seed();
  chunk.batch_size = static_cast<int>(r.batch_size());
  chunk.server_total_ms = r.timings().total_ms();
  chunk.model = r.model();
  return chunk;
}

}  // namespace internal

namespace {

using internal::CallError;
using internal::PrepareContext;

absl::StatusOr<v1::Scheduler> ParseScheduler(const std::string& text) {
  const std::string name = absl::AsciiStrToLower(text);
  if (name.empty()) return v1::SCHEDULER_UNSPECIFIED;
  if (name == "ddpm") return v1::SCHEDULER_DDPM;
  if (name == "ddim") return v1::SCHEDULER_DDIM;
  return absl::InvalidArgumentError(
      absl::StrCat("scheduler: '", text, "' is not \"\", \"ddpm\" or \"ddim\""));
}

}  // namespace

absl::StatusOr<ActionChunk> PolicyClient::RunAct(const Channel& channel,
                                                 const v1::ActRequest& request) {
  grpc::ClientContext context;
  PrepareContext(&context, channel, channel.timeout);
  const auto start = std::chrono::steady_clock::now();
  std::unique_ptr<grpc::ClientReader<v1::ActResponse>> reader =
      channel.policy->Act(&context, request);
  // num_samples is 1, so one response and the end of the stream; reading to the end (rather
  // than stopping after one) lets Finish return the server's status.
  v1::ActResponse response;
  int responses = 0;
  double latency_ms = 0;
  for (v1::ActResponse next; reader->Read(&next); ++responses) {
    if (responses == 0) {
      latency_ms =
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start)
              .count();
      response = std::move(next);
    }
  }
  if (grpc::Status s = reader->Finish(); !s.ok()) return CallError("Act", channel.target, s);
  if (responses != 1) {
    return internal::Malformed("Act", channel.target,
                               absl::StrCat(responses, " responses for num_samples 1"));
  }
  absl::StatusOr<ActionChunk> chunk = internal::ToChunk("Act", channel.target, response);
  if (chunk.ok()) chunk->latency_ms = latency_ms;
  return chunk;
}

absl::StatusOr<std::unique_ptr<PolicyClient>> PolicyClient::Create(
    const PolicyClientOptions& options) {
  if (options.target.empty()) {
    return absl::InvalidArgumentError("target: empty; give HOST:PORT");
  }
  DC_ASSIGN_OR_RETURN(v1::Scheduler scheduler, ParseScheduler(options.scheduler));
  if (options.min_inference_steps < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("min_inference_steps: ", options.min_inference_steps, " is negative"));
  }
  if (options.eta.has_value() && !(*options.eta >= 0 && *options.eta <= 1)) {
    return absl::InvalidArgumentError(absl::StrCat("eta: ", *options.eta, " is not in [0, 1]"));
  }
  if (options.num_inference_steps < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("num_inference_steps: ", options.num_inference_steps, " is negative"));
  }
  if (options.timeout <= absl::ZeroDuration() || options.timeout == absl::InfiniteDuration()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "timeout: ", absl::FormatDuration(options.timeout), " is not positive and finite"));
  }
  if (!options.bearer_token.empty() && !options.token_file.empty()) {
    return absl::InvalidArgumentError(
        "bearer_token and token_file (--token_file) are both set; give one");
  }
  std::string token = options.bearer_token;
  if (!token.empty()) {
    DC_RETURN_IF_ERROR(CheckBearerToken(token, "bearer_token"));
  } else if (!options.token_file.empty()) {
    DC_ASSIGN_OR_RETURN(token, ReadBearerTokenFile(options.token_file));
  }
  grpc::ChannelArguments args;
  // gRPC backs off up to 120 s between reconnections by default; a robot should find a
  // restarted server within a second, and one channel per robot costs the server nothing.
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, 1000);
  DC_RETURN_IF_ERROR(ApplyLoadBalancing(options.load_balancing, &args));
  ApplyRetryPolicy(&args);
  DC_ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> grpc_channel,
                      MakeChannel(options.target, options.tls, args));
  auto channel = std::make_shared<Channel>();
  channel->target = options.target;
  channel->timeout = options.timeout;
  if (!token.empty()) channel->authorization = BearerAuthorization(token);
  channel->channel = std::move(grpc_channel);
  channel->policy = v1::Policy::NewStub(channel->channel);
  channel->health = health::Health::NewStub(channel->channel);
  return std::unique_ptr<PolicyClient>(new PolicyClient(options, scheduler, std::move(channel)));
}

PolicyClient::PolicyClient(const PolicyClientOptions& options, v1::Scheduler scheduler,
                           std::shared_ptr<const Channel> channel)
    : options_(options), scheduler_(scheduler), channel_(std::move(channel)) {}

PolicyClient::~PolicyClient() = default;

absl::Status PolicyClient::WaitForServing(absl::Duration timeout) {
  const absl::Time end = absl::Now() + timeout;
  std::string last = "no answer";
  while (true) {
    const absl::Duration left = end - absl::Now();
    if (left <= absl::ZeroDuration()) break;
    grpc::ClientContext context;
    // Wait for the connection instead of failing fast, so a server that is still starting
    // is found as soon as it listens.
    context.set_wait_for_ready(true);
    PrepareContext(&context, *channel_, left);
    health::HealthCheckRequest request;
    request.set_service(kServiceName);
    health::HealthCheckResponse response;
    const grpc::Status s = channel_->health->Check(&context, request, &response);
    if (s.ok() && response.status() == health::HealthCheckResponse::SERVING) {
      return absl::OkStatus();
    }
    if (s.error_code() == grpc::StatusCode::UNIMPLEMENTED) {
      return CallError("WaitForServing (grpc.health.v1.Health/Check)", channel_->target, s);
    }
    last = s.ok() ? health::HealthCheckResponse::ServingStatus_Name(response.status())
                  : absl::StrCat(
                        absl::StatusCodeToString(static_cast<absl::StatusCode>(s.error_code())),
                        ": ", s.error_message());
    // NOT_SERVING (warming up) answers at once: poll, but not in a busy loop.
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return absl::DeadlineExceededError(
      absl::StrCat("WaitForServing on ", channel_->target, ": ", kServiceName,
                   " not SERVING after ", absl::FormatDuration(timeout), " (last: ", last, ")"));
}

absl::StatusOr<v1::ModelInfo> PolicyClient::GetModelInfo() {
  grpc::ClientContext context;
  PrepareContext(&context, *channel_, channel_->timeout);
  v1::GetModelInfoRequest request;
  request.set_model(options_.model);
  v1::ModelInfo info;
  if (grpc::Status s = channel_->policy->GetModelInfo(&context, request, &info); !s.ok()) {
    return CallError("GetModelInfo", channel_->target, s);
  }
  return info;
}

absl::StatusOr<v1::ActRequest> PolicyClient::MakeRequest(const Observation& observation) {
  // The server checks the joint count and finiteness against the model. These checks are the
  // ones only the client can make: with width or height 0 the server would take the pixels
  // for a JPEG or PNG file.
  const bool has_image = observation.image.has_value();
  const bool has_encoded = !observation.encoded_image.empty();
  const int inputs = int{has_image} + int{has_encoded} + int{!observation.embedding.empty()};
  if (inputs != 1) {
    return absl::InvalidArgumentError(
        inputs == 0 ? "observation: set image, encoded_image or embedding (neither is set)"
                    : "observation: set one of image, encoded_image and embedding, not both");
  }
  v1::ActRequest request;
  request.set_model(options_.model);
  v1::Observation* obs = request.mutable_observation();
  obs->mutable_joint_positions()->Reserve(static_cast<int>(observation.joint_positions.size()));
  for (double q : observation.joint_positions) obs->add_joint_positions(static_cast<float>(q));
  if (has_image) {
    const RgbImageView& image = *observation.image;
    if (image.width <= 0 || image.height <= 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("observation.image: ", image.width, " x ", image.height, " is empty"));
    }
    const uint64_t bytes =
        uint64_t{3} * static_cast<uint64_t>(image.width) * static_cast<uint64_t>(image.height);
    if (image.rgb.size() != bytes) {
      return absl::InvalidArgumentError(absl::StrCat("observation.image: RGB8 of ", image.width,
                                                     " x ", image.height, " needs ", bytes,
                                                     " bytes, got ", image.rgb.size()));
    }
    obs->set_image(image.rgb.data(), image.rgb.size());
    obs->set_image_width(static_cast<uint32_t>(image.width));
    obs->set_image_height(static_cast<uint32_t>(image.height));
  } else if (has_encoded) {
    obs->set_image(observation.encoded_image.data(), observation.encoded_image.size());
  } else {
    obs->mutable_embedding()->Add(observation.embedding.begin(), observation.embedding.end());
  }
  if (observation.soft_overlap_steps < 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.soft_overlap_steps: ", observation.soft_overlap_steps, " is negative"));
  }
  request.mutable_prefix_actions()->Add(observation.prefix_actions.begin(),
                                        observation.prefix_actions.end());
  request.set_soft_overlap_steps(static_cast<uint32_t>(observation.soft_overlap_steps));
  if (observation.priority < 0 || observation.priority > 9) {
    return absl::InvalidArgumentError(
        absl::StrCat("observation.priority: ", observation.priority, " is outside [0, 9]"));
  }
  request.set_priority(static_cast<uint32_t>(observation.priority));
  if (observation.latency_budget_ms < 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.latency_budget_ms: ", observation.latency_budget_ms, " is negative"));
  }
  request.set_latency_budget_ms(static_cast<uint32_t>(observation.latency_budget_ms));
  request.set_min_inference_steps(static_cast<uint32_t>(options_.min_inference_steps));
  request.set_num_samples(1);
  request.set_scheduler(scheduler_);
  request.set_num_inference_steps(static_cast<uint32_t>(options_.num_inference_steps));
  if (options_.eta.has_value()) request.set_eta(*options_.eta);
  // Taken last, so a call refused above does not use up a seed.
  const uint64_t index = next_request_.fetch_add(1);
  if (options_.seed.has_value()) request.set_seed(*options_.seed + index);
  return request;
}

absl::StatusOr<ActionChunk> PolicyClient::Act(const Observation& observation) {
  DC_ASSIGN_OR_RETURN(v1::ActRequest request, MakeRequest(observation));
  return RunAct(*channel_, request);
}

std::unique_ptr<ControlStream> PolicyClient::OpenControl() {
  return std::unique_ptr<ControlStream>(new ControlStream(this));
}

std::future<absl::StatusOr<ActionChunk>> PolicyClient::ActAsync(const Observation& observation) {
  auto ready = [](absl::Status status) {
    std::promise<absl::StatusOr<ActionChunk>> promise;
    promise.set_value(std::move(status));
    return promise.get_future();
  };
  // The request owns copies of the joints and pixels, so the caller may reuse its buffers.
  absl::StatusOr<v1::ActRequest> request = MakeRequest(observation);
  if (!request.ok()) return ready(request.status());
  try {
    return std::async(std::launch::async, [channel = channel_, request = *std::move(request)] {
      return RunAct(*channel, request);
    });
  } catch (const std::system_error& e) {  // No thread could be started.
    return ready(absl::ResourceExhaustedError(
        absl::StrCat("Act on ", channel_->target, ": cannot start a thread: ", e.what())));
  }
}

}  // namespace diffclone::client
