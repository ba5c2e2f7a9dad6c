// Bearer-token authentication (docs/api.md, "Authentication"): the tokens file that
// diffclone_server's --auth_tokens names, and the check of a call's
// "authorization: Bearer TOKEN" metadata.
//
// Where the check runs, and why there: gRPC 1.51 offers an AuthMetadataProcessor, but only on
// secure credentials (InsecureServerCredentials cannot take one), and its experimental server
// interceptors cannot end a call with a status of their own: the handler runs regardless.
// So every diffclone.v1.Policy handler calls Authenticate first (policy_service.cc), which
// works the same over plaintext and TLS and costs one SHA-256 per call on the calling thread.
// Server reflection is gRPC's own handler, so there an interceptor (MakeReflectionAuthInterceptor
// below) hides the answers from unauthenticated calls and turns their status into
// UNAUTHENTICATED. The grpc.health.v1 service is left open: Kubernetes probes carry no token.
#ifndef DIFFCLONE_SERVER_AUTH_H_
#define DIFFCLONE_SERVER_AUTH_H_

#include <array>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include <grpcpp/support/server_interceptor.h>
#include <grpcpp/support/string_ref.h>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace diffclone::server {

class ServerMetrics;

// Tokens shorter than this are refused when the file is read: a bearer token is a password
// that cannot be rate-limited per user, so it must be too long to guess.
inline constexpr size_t kMinTokenLength = 16;
inline constexpr size_t kMaxTokenLength = 1024;
inline constexpr size_t kMaxClientNameLength = 128;

// The tokens of one tokens file. Only their SHA-256 digests are kept, with the client names.
//
// The file: one token per line, either `TOKEN` or `NAME TOKEN` (separated by spaces or tabs).
// Blank lines and lines whose first non-blank character is '#' are ignored. A token is 16 to
// 1024 characters of RFC 6750's b64token alphabet (letters, digits, -._~+/, then any '='
// padding), which `openssl rand -hex 32` or `openssl rand -base64 32` output. A name is up to
// 128 letters, digits and ._-:@/+; a token without one is named "line N", N its line. Names
// may repeat (clients sharing a name share its per-client limits); tokens may not.
class TokenSet {
 public:
  // `text` is the file's contents, `file` how errors name it: "FILE:LINE: what is wrong".
  // Errors never contain a token.
  static absl::StatusOr<TokenSet> Parse(absl::string_view text, absl::string_view file);
  // Reads and parses `path`. Errors name the flag (--auth_tokens) and the file.
  static absl::StatusOr<TokenSet> ReadFile(const std::string& path);

  // The client name of `token`, or null. The time taken does not depend on which entry
  // matches, nor on how much of a wrong token is right: the token's digest is compared with
  // every entry's, in constant time, without stopping at a match.
  const std::string* Find(absl::string_view token) const;
  size_t size() const { return entries_.size(); }

 private:
  struct Entry {
    std::array<unsigned char, 32> digest;
    std::string name;
  };
  std::vector<Entry> entries_;
};

// Checks calls against a tokens file; thread-safe. Reload (SIGHUP) swaps in a new file's
// tokens for the calls that start afterwards.
class Authenticator {
 public:
  static absl::StatusOr<std::unique_ptr<Authenticator>> Create(const std::string& tokens_file);

  // Reads the file again. On an error the tokens in use stay, and the error is returned.
  absl::Status Reload();

  // The authenticated client's name, when `metadata` (a call's client metadata) holds exactly
  // one "authorization: Bearer TOKEN" whose token is in the file. Otherwise UNAUTHENTICATED,
  // saying what is missing or wrong; the message never contains what the client sent.
  absl::StatusOr<std::string> Authenticate(
      const std::multimap<grpc::string_ref, grpc::string_ref>& metadata) const;
  // The same check on the values of the call's "authorization" metadata.
  absl::StatusOr<std::string> AuthenticateValues(
      const std::vector<absl::string_view>& authorization) const;

  const std::string& tokens_file() const { return tokens_file_; }
  size_t size() const;

 private:
  explicit Authenticator(std::string tokens_file, TokenSet tokens);
  std::shared_ptr<const TokenSet> tokens() const;

  const std::string tokens_file_;
  mutable std::mutex mu_;
  std::shared_ptr<const TokenSet> tokens_;  // Under mu_; each call keeps the set it started with.
};

// A gRPC peer string ("ipv4:10.0.0.7:41234", "ipv6:[::1]:5000", with or without the brackets
// percent-encoded) without its port: "10.0.0.7", "::1". Other forms ("unix:/run/x.sock") are
// returned as they are.
std::string PeerHost(const std::string& peer);

// For the experimental server interceptors (grpc::ServerBuilder::experimental()
// .SetInterceptorCreators): authenticates server reflection's calls
// (/grpc.reflection.*). An unauthenticated one gets, for each request, an in-band
// ErrorResponse with UNAUTHENTICATED instead of the answer, and UNAUTHENTICATED as its status;
// it is counted in `metrics` (method ServerReflectionInfo). Other methods are not intercepted.
// `auth` and `metrics` must outlive the server.
std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>
MakeReflectionAuthInterceptor(const Authenticator* auth, ServerMetrics* metrics);

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_AUTH_H_
