// The diffclone.v1.Policy gRPC service on the callback API. Handlers only validate and queue:
// the batchers' threads compute, and their results are written back from there, so no gRPC
// thread ever waits on the model.
#ifndef DIFFCLONE_SERVER_POLICY_SERVICE_H_
#define DIFFCLONE_SERVER_POLICY_SERVICE_H_

#include <atomic>
#include <map>
#include <memory>
#include <mutex>
#include <string>

#include "diffclone/v1/policy.grpc.pb.h"
#include "server/auth.h"
#include "server/model_registry.h"
#include "server/request_limits.h"
#include "server/server_metrics.h"

namespace diffclone::server {

class ControlCall;

// Every method takes its request as raw bytes and parses it itself (server/wire_messages.h), so
// that a request that does not parse is INVALID_ARGUMENT saying where it breaks.
using RawPolicyService = diffclone::v1::Policy::WithRawCallbackMethod_Act<
    diffclone::v1::Policy::WithRawCallbackMethod_Control<
        diffclone::v1::Policy::WithRawCallbackMethod_GetModelInfo<
            diffclone::v1::Policy::WithRawCallbackMethod_ListModels<
                diffclone::v1::Policy::Service>>>>;

class PolicyService final : public RawPolicyService {
 public:
  // `registry`, `metrics` and `auth` must outlive the service. `auth` null: no
  // authentication (and clients are told apart by their address).
  PolicyService(const ModelRegistry* registry, ServerMetrics* metrics, RequestLimits limits,
                const Authenticator* auth = nullptr);

  // Until then Act and Control answer UNAVAILABLE (the models are warming up).
  void SetReady() { ready_ = true; }
  // Draining: new Act and Control calls are refused with UNAVAILABLE, and each open Control
  // stream ends with UNAVAILABLE once its current request is answered (clients reconnect to
  // another replica). Calls already queued finish normally.
  void BeginDrain();

  // Act (ActRequest in, ActResponse out), Control (the same, streamed), GetModelInfo
  // (GetModelInfoRequest, ModelInfo) and ListModels (ListModelsRequest, ListModelsResponse).
  grpc::ServerWriteReactor<grpc::ByteBuffer>* Act(grpc::CallbackServerContext* context,
                                                  const grpc::ByteBuffer* request) override;
  grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* Control(
      grpc::CallbackServerContext* context) override;
  grpc::ServerUnaryReactor* GetModelInfo(grpc::CallbackServerContext* context,
                                         const grpc::ByteBuffer* request,
                                         grpc::ByteBuffer* response) override;
  grpc::ServerUnaryReactor* ListModels(grpc::CallbackServerContext* context,
                                       const grpc::ByteBuffer* request,
                                       grpc::ByteBuffer* response) override;

  // For the calls (policy_service.cc).
  const ModelRegistry& registry() const { return *registry_; }
  ServerMetrics& metrics() { return *metrics_; }
  const RequestLimits& limits() const { return limits_; }
  // OK, or UNAVAILABLE while warming up or draining.
  absl::Status Admission() const;
  // Who is calling, for the per-client limits and their messages: "client 'NAME'" (the
  // token's name) with authentication, else "client address HOST" (the peer without its
  // port). UNAUTHENTICATED, saying what is wrong, when authentication is on and the call's
  // bearer token is missing or wrong. Every call starts with it.
  absl::StatusOr<std::string> Identify(const grpc::CallbackServerContext* context) const;
  // Registers an open Control stream of `client` (Identify's) for BeginDrain and the
  // per-client limit: UNAVAILABLE once draining has begun, RESOURCE_EXHAUSTED when `client`
  // already has limits().max_streams_per_client streams. On OK the caller holds a slot of
  // `client`'s, which ReleaseStreamSlot gives back.
  absl::Status AddStream(const std::shared_ptr<ControlCall>& call, const std::string& client);
  void ReleaseStreamSlot(const std::string& client);
  void RemoveStream(const ControlCall* call);
  // Open Control streams of `client` (as Identify names it).
  int StreamsOf(const std::string& client) const;

 private:
  const ModelRegistry* registry_;
  ServerMetrics* metrics_;
  const RequestLimits limits_;
  const Authenticator* auth_;
  std::atomic<bool> ready_{false};
  std::atomic<bool> draining_{false};
  mutable std::mutex streams_mu_;
  std::map<const ControlCall*, std::weak_ptr<ControlCall>> streams_;
  std::map<std::string, int> streams_per_client_;  // Slots held, by Identify's name.
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_POLICY_SERVICE_H_
