#include "server/policy_server.h"

#include <limits>
#include <thread>

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/health_check_service_interface.h>

#include "absl/strings/str_cat.h"

namespace diffclone::server {
namespace {

constexpr char kServiceName[] = "diffclone.v1.Policy";

// gRPC's channel arguments are int milliseconds; INT_MAX is its own "never".
int ChannelArgMillis(absl::Duration d) {
  if (d >= absl::Milliseconds(std::numeric_limits<int>::max())) {
    return std::numeric_limits<int>::max();
  }
  return static_cast<int>(absl::ToInt64Milliseconds(d));
}

void SetHealth(grpc::Server* server, bool serving) {
  grpc::HealthCheckServiceInterface* health = server->GetHealthCheckService();
  if (health == nullptr) return;
  health->SetServingStatus(serving);  // "" and every service.
  health->SetServingStatus(kServiceName, serving);
}

}  // namespace

absl::StatusOr<std::unique_ptr<PolicyServer>> PolicyServer::Start(const ServerOptions& options) {
  if (options.max_connection_age < absl::Milliseconds(1)) {
    return absl::InvalidArgumentError(
        "--max_connection_age must be at least 1ms (inf: connections are never aged out)");
  }
  if (options.max_connection_age_grace < absl::ZeroDuration()) {
    return absl::InvalidArgumentError(
        "--max_connection_age_grace must not be negative (inf: calls end on their own)");
  }
  // Before the models load, so a wrong certificate or key fails at once.
  absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> credentials =
      MakeServerCredentials(options.tls);
  if (!credentials.ok()) return credentials.status();
  std::unique_ptr<Authenticator> auth;
  if (!options.auth_tokens_file.empty()) {  // Also before the models: a bad file fails at once.
    absl::StatusOr<std::unique_ptr<Authenticator>> created =
        Authenticator::Create(options.auth_tokens_file);
    if (!created.ok()) return created.status();
    auth = *std::move(created);
  }
  auto server = std::unique_ptr<PolicyServer>(new PolicyServer());
  server->auth_ = std::move(auth);
  server->metrics_registry_ = std::make_unique<ServerMetrics>();
  const int threads =
      options.threads > 0 ? options.threads : std::max(1, int(std::thread::hardware_concurrency()));
  BatcherOptions batcher = options.batcher;
  batcher.max_image_pixels = options.limits.max_image_pixels;
  absl::StatusOr<std::unique_ptr<ModelRegistry>> registry = ModelRegistry::Load(
      options.weights,
      PolicyOptions{.num_threads = threads, .encoder_precision = options.encoder_precision},
      batcher, server->metrics_registry_.get());
  if (!registry.ok()) return registry.status();
  server->registry_ = *std::move(registry);
  server->service_ =
      std::make_unique<PolicyService>(server->registry_.get(), server->metrics_registry_.get(),
                                      options.limits, server->auth_.get());

  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  const std::string address = absl::StrCat(options.host, ":", options.port);
  builder.AddListeningPort(address, *credentials, &server->port_);
  builder.RegisterService(server->service_.get());
  builder.SetMaxReceiveMessageSize(options.max_message_bytes);
  builder.SetMaxSendMessageSize(options.max_message_bytes);
  if (server->auth_ != nullptr) {
    // Reflection is gRPC's handler: only an interceptor can guard it (server/auth.h).
    std::vector<std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>> creators;
    creators.push_back(
        MakeReflectionAuthInterceptor(server->auth_.get(), server->metrics_registry_.get()));
    builder.experimental().SetInterceptorCreators(std::move(creators));
  }
  // Robots hold Control streams for hours: notice dead peers within a minute, and let
  // clients keep idle connections alive with pings every 10 s or more.
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, 30000);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, 20000);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS, 10000);
  if (options.max_connection_age != absl::InfiniteDuration()) {
    builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_AGE_MS,
                               ChannelArgMillis(options.max_connection_age));
    builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_AGE_GRACE_MS,
                               ChannelArgMillis(options.max_connection_age_grace));
  }
  server->server_ = builder.BuildAndStart();
  if (server->server_ == nullptr || server->port_ == 0) {
    server->registry_->Stop();
    return absl::UnavailableError(
        absl::StrCat("cannot listen on ", address, " (in use, or not an address of this host)"));
  }
  SetHealth(server->server_.get(), false);

  if (options.metrics_port >= 0) {
    absl::StatusOr<std::unique_ptr<MetricsHttpServer>> http = MetricsHttpServer::Start(
        server->metrics_registry_->registry(), options.host, options.metrics_port);
    if (!http.ok()) {
      server->Drain(absl::ZeroDuration());
      return http.status();
    }
    server->metrics_ = *std::move(http);
  }

  if (absl::Status s = server->registry_->Warmup(); !s.ok()) {
    server->Drain(absl::ZeroDuration());
    return s;
  }
  server->service_->SetReady();
  server->metrics_registry_->SetReady(true);
  SetHealth(server->server_.get(), true);
  return server;
}

absl::Status PolicyServer::ReloadAuthTokens() {
  if (auth_ == nullptr) {
    return absl::FailedPreconditionError("the server was started without --auth_tokens");
  }
  return auth_->Reload();
}

PolicyServer::~PolicyServer() {
  if (!drained_) Drain(absl::ZeroDuration());
}

void PolicyServer::Drain(absl::Duration grace) {
  if (drained_) return;
  drained_ = true;
  metrics_registry_->SetReady(false);
  if (server_ != nullptr) {
    SetHealth(server_.get(), false);
    service_->BeginDrain();
    // Stops accepting calls at once; waits for those in flight until the deadline, then
    // cancels them. The batchers keep running meanwhile, so queued work completes.
    if (grace == absl::InfiniteDuration()) {
      server_->Shutdown();  // Waits for every call, however long.
    } else {
      server_->Shutdown(absl::ToChronoTime(absl::Now() + grace));
    }
    server_->Wait();
  }
  if (registry_ != nullptr) registry_->Stop();
  if (metrics_ != nullptr) metrics_->Stop();
}

}  // namespace diffclone::server
