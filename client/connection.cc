#include "client/connection.h"

#include <vector>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "common/small_file.h"
#include "common/status_macros.h"

namespace diffclone::client {
namespace {

constexpr char kTokenFile[] = "token_file (--token_file)";

bool IsTokenChar(char c) {
  return absl::ascii_isalnum(static_cast<unsigned char>(c)) || c == '-' || c == '.' || c == '_' ||
         c == '~' || c == '+' || c == '/';
}

}  // namespace

std::string BearerAuthorization(absl::string_view token) { return absl::StrCat("Bearer ", token); }

absl::Status CheckBearerToken(absl::string_view token, absl::string_view what) {
  if (token.empty()) return absl::InvalidArgumentError(absl::StrCat(what, ": the token is empty"));
  // diffclone_server takes tokens of up to 1024 characters (server/auth.h).
  if (token.size() > 1024) {
    return absl::InvalidArgumentError(
        absl::StrCat(what, ": the token is ", token.size(), " characters; at most 1024"));
  }
  size_t i = 0;
  while (i < token.size() && IsTokenChar(token[i])) ++i;
  const size_t body = i;
  while (i < token.size() && token[i] == '=') ++i;
  if (body == 0 || i != token.size()) {
    return absl::InvalidArgumentError(absl::StrCat(
        what, ": the token has a character a bearer token cannot hold at position ",
        body == 0 ? 1 : i + 1, " (allowed: letters, digits, -._~+/ and trailing '=')"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::string> ReadBearerTokenFile(const std::string& path) {
  auto fail = [&](absl::string_view why) {
    return absl::InvalidArgumentError(absl::StrCat(kTokenFile, " '", path, "': ", why));
  };
  constexpr size_t kMaxBytes = 64 << 10;  // A token is at most a few hundred bytes.
  DC_ASSIGN_OR_RETURN(const std::string text,
                      ReadSmallFile(kTokenFile, path, "token file", kMaxBytes));
  std::string token;
  int token_line = 0, line_number = 0;
  for (absl::string_view line : absl::StrSplit(text, '\n')) {
    ++line_number;
    line = absl::StripAsciiWhitespace(line);
    if (line.empty() || line[0] == '#') continue;
    if (token_line != 0) {
      return fail(absl::StrCat("holds more than one token (lines ", token_line, " and ",
                               line_number, "); a client sends one"));
    }
    const std::vector<absl::string_view> fields =
        absl::StrSplit(line, absl::ByAnyChar(" \t"), absl::SkipEmpty());
    if (fields.size() > 2) {
      return fail(absl::StrCat("line ", line_number, ": expected TOKEN or NAME TOKEN, got ",
                               fields.size(), " words"));
    }
    token = std::string(fields.back());
    token_line = line_number;
  }
  if (token_line == 0) return fail("holds no token");
  DC_RETURN_IF_ERROR(
      CheckBearerToken(token, absl::StrCat(kTokenFile, " '", path, "', line ", token_line)));
  return token;
}

absl::Status ApplyLoadBalancing(const std::string& policy, grpc::ChannelArguments* args) {
  if (policy.empty()) return absl::OkStatus();
  if (policy != "pick_first" && policy != "round_robin") {
    return absl::InvalidArgumentError(
        absl::StrCat("load_balancing (--load_balancing): '", policy,
                     "' is not \"\" (gRPC's default), \"pick_first\" or \"round_robin\""));
  }
  args->SetLoadBalancingPolicyName(policy);
  return absl::OkStatus();
}

void ApplyRetryPolicy(grpc::ChannelArguments* args) {
  // gRPC's service-config JSON (doc/service_config.md, gRFC A6 for retryPolicy).
  args->SetServiceConfigJSON(R"({
    "methodConfig": [{
      "name": [{"service": "diffclone.v1.Policy"}],
      "retryPolicy": {
        "maxAttempts": 3,
        "initialBackoff": "0.01s",
        "maxBackoff": "0.1s",
        "backoffMultiplier": 2,
        "retryableStatusCodes": ["UNAVAILABLE"]
      }
    }]
  })");
}

}  // namespace diffclone::client
