// The whole server as one object: models, batchers, the gRPC server with health and
// reflection, and the metrics endpoint. diffclone_server's main() and the tests both run it.
#ifndef DIFFCLONE_SERVER_POLICY_SERVER_H_
#define DIFFCLONE_SERVER_POLICY_SERVER_H_

#include <memory>
#include <string>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "server/auth.h"
#include "server/batcher.h"
#include "server/metrics_http.h"
#include "server/model_registry.h"
#include "server/policy_service.h"
#include "server/request_limits.h"
#include "server/server_metrics.h"
#include "server/tls_credentials.h"

namespace diffclone::server {

struct ServerOptions {
  std::vector<std::string> weights;  // The first is the default model.
  std::string host = "0.0.0.0";
  int port = 50051;         // 0: any free port (see PolicyServer::port()).
  int metrics_port = 9090;  // 0: any free port; -1: no metrics endpoint.
  int threads = 0;          // Compute threads per model; 0: one per CPU.
  EncoderPrecision encoder_precision = EncoderPrecision::kAuto;
  int max_message_bytes = 16 << 20;
  BatcherOptions batcher;
  RequestLimits limits;
  ServerTlsOptions tls;  // Plaintext unless set (docs/api.md, "TLS").
  // Bearer tokens (--auth_tokens; server/auth.h has the file's format): when set, every
  // diffclone.v1.Policy call and server reflection need one of its tokens; health stays open.
  std::string auth_tokens_file;
  // Connections older than this (gRPC adds +-10% jitter) are sent a GOAWAY, so clients
  // reconnect and resolve the target again: behind a headless Service, that is how they find
  // replicas added since they connected (docs/deploy.md). Infinite: never.
  absl::Duration max_connection_age = absl::InfiniteDuration();
  // After that GOAWAY, how long the connection's calls in flight, Control streams included,
  // may go on before it is closed under them. Infinite: until they end, so a robot's session
  // is never cut; its next stream goes on the new connection.
  absl::Duration max_connection_age_grace = absl::InfiniteDuration();
};

class PolicyServer {
 public:
  // Loads the models, starts gRPC (health NOT_SERVING), warms every model up, then reports
  // SERVING. Errors name the file or address at fault.
  static absl::StatusOr<std::unique_ptr<PolicyServer>> Start(const ServerOptions& options);
  ~PolicyServer();  // Drain(0) if not drained.

  int port() const { return port_; }
  int metrics_port() const { return metrics_ != nullptr ? metrics_->port() : -1; }
  const ModelRegistry& registry() const { return *registry_; }
  ServerMetrics& metrics() { return *metrics_registry_; }
  const PolicyService& service() const { return *service_; }
  // Null when calls are not authenticated.
  const Authenticator* authenticator() const { return auth_.get(); }

  // Reads the tokens file again (SIGHUP): later calls are checked against its tokens. On an
  // error the tokens in use stay. FAILED_PRECONDITION when the server has no tokens file.
  absl::Status ReloadAuthTokens();

  // Graceful stop: health NOT_SERVING, new calls refused, Control streams asked to end after
  // their current request; calls in flight get up to `grace` to finish, then are cancelled.
  // Returns when the server has stopped.
  void Drain(absl::Duration grace);

 private:
  PolicyServer() = default;

  std::unique_ptr<ServerMetrics> metrics_registry_;
  std::unique_ptr<Authenticator> auth_;
  std::unique_ptr<ModelRegistry> registry_;
  std::unique_ptr<PolicyService> service_;
  std::unique_ptr<grpc::Server> server_;
  std::unique_ptr<MetricsHttpServer> metrics_;
  int port_ = 0;
  bool drained_ = false;
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_POLICY_SERVER_H_
