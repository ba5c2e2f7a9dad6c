// What a client's calls and channel need beyond TLS (client/tls.h): the bearer token every
// call carries for a server run with --auth_tokens (docs/api.md, "Authentication"), and the
// channel's load-balancing policy. PolicyClient uses them through PolicyClientOptions; the
// command-line clients' --token_file and --load_balancing set them.
//
//   absl::StatusOr<std::string> token = ReadBearerTokenFile("robot.token");
//   grpc::ClientContext context;
//   context.AddMetadata(kAuthorizationMetadata, BearerAuthorization(*token));
#ifndef DIFFCLONE_CLIENT_CONNECTION_H_
#define DIFFCLONE_CLIENT_CONNECTION_H_

#include <string>

#include <grpcpp/support/channel_arguments.h>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace diffclone::client {

// The metadata key of the token ("authorization", lower case as gRPC requires).
inline constexpr char kAuthorizationMetadata[] = "authorization";

// "Bearer TOKEN": the value of the authorization metadata.
std::string BearerAuthorization(absl::string_view token);

// OK when `token` can go in the metadata: 1 to 1024 characters of RFC 6750's b64token
// (letters, digits, -._~+/, then any '=' padding), no whitespace. INVALID_ARGUMENT naming `what`
// (an option or a file) and the position otherwise; the token itself is never in the message.
absl::Status CheckBearerToken(absl::string_view token, absl::string_view what);

// The token in a token file (--token_file): its one non-blank line that is not a comment
// ('#' first), either the token alone or the server's tokens-file form "NAME TOKEN" (so a
// line of the server's file can be handed to a client as it is). Errors name --token_file,
// the path and the line: missing or unreadable, no token, more than one, a bad character.
absl::StatusOr<std::string> ReadBearerTokenFile(const std::string& path);

// Sets the channel's load-balancing policy: "" leaves gRPC's default (pick_first: one
// connection, to the first address the target resolves to that answers), "pick_first" says
// so, "round_robin" connects to every address and spreads calls over them (a
// "dns:///policy-headless:50051" target then reaches every pod behind a Kubernetes headless
// Service). Anything else is INVALID_ARGUMENT naming the option (and --load_balancing).
absl::Status ApplyLoadBalancing(const std::string& policy, grpc::ChannelArguments* args);

// Sets the channel's default service config to retry diffclone.v1.Policy calls that fail with
// UNAVAILABLE before any answer arrived: at most 3 attempts, about 10 then 20 ms apart (gRPC
// adds jitter), all within the call's own deadline. gRPC retries only calls it has not yet had
// an answer for (response headers), so nothing is ever answered twice. This covers the
// server's own UNAVAILABLE too (warming up, draining): with round_robin a retry goes to the
// next address, with pick_first to the same server. A service config the name resolver
// supplies (a DNS TXT record) would replace this default one.
// Why: a server that ages its connections out (--max_connection_age) or drains can fail a call
// that was just starting on the connection it closes. gRPC 1.51 retries most such calls by
// itself but not all (about one in a few thousand, measured at one GOAWAY per 0.1 s). A retry
// with round_robin goes to another address. Every Policy call may be repeated: an answer
// depends only on its request. Health checks are not retried: a probe wants the plain answer.
void ApplyRetryPolicy(grpc::ChannelArguments* args);

}  // namespace diffclone::client

#endif  // DIFFCLONE_CLIENT_CONNECTION_H_
