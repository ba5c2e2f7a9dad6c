// What PolicyClient and its ControlStream share: the channel with its stubs, and the checks
// every response passes before a robot acts on it. Internal to client/.
#ifndef DIFFCLONE_CLIENT_POLICY_CHANNEL_H_
#define DIFFCLONE_CLIENT_POLICY_CHANNEL_H_

#include <memory>
#include <string>

#include <grpcpp/grpcpp.h>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/time/time.h"
#include "client/policy_client.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "grpc/health/v1/health.grpc.pb.h"

namespace diffclone::client::internal {

struct PolicyChannel {
  std::string target;
  absl::Duration timeout;
  std::string authorization;  // "Bearer TOKEN", or empty: no authorization metadata.
  std::shared_ptr<grpc::Channel> channel;
  std::unique_ptr<v1::Policy::Stub> policy;
  std::unique_ptr<grpc::health::v1::Health::Stub> health;
};

// "CALL on TARGET: <the server's message>", with gRPC's code (absl's codes are gRPC's).
absl::Status CallError(absl::string_view call, const std::string& target,
                       const grpc::Status& status);
// INTERNAL: "CALL on TARGET: malformed response: WHAT".
absl::Status Malformed(absl::string_view call, const std::string& target, absl::string_view what);
void SetDeadline(grpc::ClientContext* context, absl::Duration timeout);
// What every call's context gets: the deadline `timeout` from now, and the authorization
// metadata when there is a token.
void PrepareContext(grpc::ClientContext* context, const PolicyChannel& channel,
                    absl::Duration timeout);
// Checks what a robot would act on: a chunk of the size it claims, with finite targets and a
// sensible execute_steps. latency_ms is left 0.
absl::StatusOr<ActionChunk> ToChunk(absl::string_view call, const std::string& target,
                                    const v1::ActResponse& response);

}  // namespace diffclone::client::internal

#endif  // DIFFCLONE_CLIENT_POLICY_CHANNEL_H_
