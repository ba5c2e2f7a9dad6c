#include "server/auth.h"

#include <map>
#include <optional>
#include <utility>

#include <grpcpp/support/byte_buffer.h>
#include <grpcpp/support/slice.h>
#include <grpcpp/support/status.h>
#include <openssl/crypto.h>
#include <openssl/sha.h>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "common/small_file.h"
#include "server/server_metrics.h"

namespace diffclone::server {
namespace {

// A tokens file is a few lines per client; anything this big is the wrong file.
constexpr size_t kMaxTokensFileBytes = 4 << 20;

constexpr char kFlag[] = "auth tokens file (--auth_tokens)";
constexpr char kHowTo[] =
    "; this server takes only calls with \"authorization: Bearer TOKEN\" metadata "
    "(docs/api.md, \"Authentication\")";

std::array<unsigned char, 32> Sha256(absl::string_view text) {
  std::array<unsigned char, 32> digest;
  SHA256(reinterpret_cast<const unsigned char*>(text.data()), text.size(), digest.data());
  return digest;
}

bool IsTokenChar(char c) {
  return absl::ascii_isalnum(static_cast<unsigned char>(c)) || c == '-' || c == '.' || c == '_' ||
         c == '~' || c == '+' || c == '/';
}

bool IsNameChar(char c) {
  return absl::ascii_isalnum(static_cast<unsigned char>(c)) || c == '.' || c == '_' || c == '-' ||
         c == ':' || c == '@' || c == '/' || c == '+';
}

// RFC 6750's b64token: 1*( ALPHA / DIGIT / "-" / "." / "_" / "~" / "+" / "/" ) *"=". The
// 1-based position of the first character that breaks it, or 0 when it is one.
size_t BadTokenChar(absl::string_view token) {
  size_t i = 0;
  while (i < token.size() && IsTokenChar(token[i])) ++i;
  if (i == 0) return 1;
  while (i < token.size() && token[i] == '=') ++i;
  return i == token.size() ? 0 : i + 1;
}

absl::Status Unauthenticated(absl::string_view what) {
  return absl::UnauthenticatedError(absl::StrCat("authorization metadata: ", what, kHowTo));
}

}  // namespace

absl::StatusOr<TokenSet> TokenSet::Parse(absl::string_view text, absl::string_view file) {
  TokenSet set;
  std::map<std::array<unsigned char, 32>, int> lines;  // Each digest's line, for duplicates.
  int line_number = 0;
  for (absl::string_view line : absl::StrSplit(text, '\n')) {
    ++line_number;
    auto fail = [&](absl::string_view what) {
      return absl::InvalidArgumentError(absl::StrCat(file, ":", line_number, ": ", what));
    };
    line = absl::StripAsciiWhitespace(line);  // Also a Windows line end's '\r'.
    if (line.empty() || line[0] == '#') continue;
    const std::vector<absl::string_view> fields =
        absl::StrSplit(line, absl::ByAnyChar(" \t"), absl::SkipEmpty());
    if (fields.size() > 2) {
      return fail(absl::StrCat("expected TOKEN or NAME TOKEN, got ", fields.size(),
                               " words (a comment must be a line of its own, starting with '#')"));
    }
    const absl::string_view token = fields.back();
    std::string name =
        fields.size() == 2 ? std::string(fields[0]) : absl::StrCat("line ", line_number);
    if (fields.size() == 2) {
      if (name.size() > kMaxClientNameLength) {
        return fail(absl::StrCat("the client name is ", name.size(), " characters; at most ",
                                 kMaxClientNameLength));
      }
      for (size_t i = 0; i < name.size(); ++i) {
        if (!IsNameChar(name[i])) {
          return fail(
              absl::StrCat("the client name has a character other than letters, digits "
                           "and ._-:@/+ at position ",
                           i + 1));
        }
      }
    }
    // The token itself is never shown: the message says only where and what.
    if (const size_t at = BadTokenChar(token); at != 0) {
      return fail(absl::StrCat("the token has a character a bearer token cannot hold at position ",
                               at,
                               " (allowed: letters, digits, -._~+/ and trailing '='; `openssl rand "
                               "-hex 32` makes one)"));
    }
    if (token.size() < kMinTokenLength || token.size() > kMaxTokenLength) {
      return fail(absl::StrCat("the token is ", token.size(), " characters; use ", kMinTokenLength,
                               " to ", kMaxTokenLength, " (`openssl rand -hex 32` makes 64)"));
    }
    Entry entry{Sha256(token), std::move(name)};
    if (auto [it, added] = lines.emplace(entry.digest, line_number); !added) {
      return fail(absl::StrCat("the same token as line ", it->second));
    }
    set.entries_.push_back(std::move(entry));
  }
  if (set.entries_.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(file,
                     ": holds no tokens (one per line: TOKEN or NAME TOKEN; '#' starts a "
                     "comment line)"));
  }
  return set;
}

absl::StatusOr<TokenSet> TokenSet::ReadFile(const std::string& path) {
  absl::StatusOr<std::string> text = ReadSmallFile(kFlag, path, "tokens file", kMaxTokensFileBytes);
  if (!text.ok()) return text.status();
  return Parse(*text, absl::StrCat(kFlag, " ", path));
}

const std::string* TokenSet::Find(absl::string_view token) const {
  const std::array<unsigned char, 32> digest = Sha256(token);
  const std::string* found = nullptr;
  // Every entry is compared, each in constant time; the digest of a wrong token says nothing
  // about how close it was.
  for (const Entry& e : entries_) {
    if (CRYPTO_memcmp(e.digest.data(), digest.data(), digest.size()) == 0) found = &e.name;
  }
  return found;
}

Authenticator::Authenticator(std::string tokens_file, TokenSet tokens)
    : tokens_file_(std::move(tokens_file)),
      tokens_(std::make_shared<const TokenSet>(std::move(tokens))) {}

absl::StatusOr<std::unique_ptr<Authenticator>> Authenticator::Create(
    const std::string& tokens_file) {
  absl::StatusOr<TokenSet> tokens = TokenSet::ReadFile(tokens_file);
  if (!tokens.ok()) return tokens.status();
  return std::unique_ptr<Authenticator>(new Authenticator(tokens_file, *std::move(tokens)));
}

absl::Status Authenticator::Reload() {
  absl::StatusOr<TokenSet> tokens = TokenSet::ReadFile(tokens_file_);
  if (!tokens.ok()) return tokens.status();
  auto next = std::make_shared<const TokenSet>(*std::move(tokens));
  std::lock_guard<std::mutex> lock(mu_);
  tokens_ = std::move(next);
  return absl::OkStatus();
}

std::shared_ptr<const TokenSet> Authenticator::tokens() const {
  std::lock_guard<std::mutex> lock(mu_);
  return tokens_;
}

size_t Authenticator::size() const { return tokens()->size(); }

absl::StatusOr<std::string> Authenticator::Authenticate(
    const std::multimap<grpc::string_ref, grpc::string_ref>& metadata) const {
  std::vector<absl::string_view> values;
  const auto [begin, end] = metadata.equal_range("authorization");
  for (auto it = begin; it != end; ++it) {
    values.emplace_back(it->second.data(), it->second.size());
  }
  return AuthenticateValues(values);
}

absl::StatusOr<std::string> Authenticator::AuthenticateValues(
    const std::vector<absl::string_view>& authorization) const {
  if (authorization.empty()) return Unauthenticated("missing");
  if (authorization.size() > 1) {
    return Unauthenticated(absl::StrCat("sent ", authorization.size(), " times; send it once"));
  }
  absl::string_view value = absl::StripAsciiWhitespace(authorization[0]);
  // The scheme is case-insensitive (RFC 7235); what follows it is not shown in any message.
  constexpr absl::string_view kScheme = "bearer";
  if (value.size() <= kScheme.size() || !absl::StartsWithIgnoreCase(value, kScheme) ||
      (value[kScheme.size()] != ' ' && value[kScheme.size()] != '\t')) {
    return Unauthenticated(
        value.empty() || absl::EqualsIgnoreCase(value, kScheme)
            ? "holds no token"
            : "is not of the form \"Bearer TOKEN\" (another scheme, or a token without "
              "\"Bearer \" before it)");
  }
  const absl::string_view token = absl::StripLeadingAsciiWhitespace(value.substr(kScheme.size()));
  if (token.empty()) return Unauthenticated("holds no token");
  if (const std::string* name = tokens()->Find(token)) return *name;
  return Unauthenticated("the bearer token is not valid on this server");
}

std::string PeerHost(const std::string& peer) {
  absl::string_view rest = peer;
  if (!absl::ConsumePrefix(&rest, "ipv4:") && !absl::ConsumePrefix(&rest, "ipv6:")) return peer;
  std::string host(rest);
  // gRPC percent-encodes the brackets of an IPv6 address in some versions.
  for (auto [from, to] : {std::pair{"%5B", "["}, std::pair{"%5D", "]"}, std::pair{"%25", "%"}}) {
    for (size_t at = host.find(from); at != std::string::npos; at = host.find(from, at)) {
      host.replace(at, 3, to);
      at += 1;
    }
  }
  if (!host.empty() && host[0] == '[') {
    const size_t close = host.find(']');
    if (close != std::string::npos) return host.substr(1, close - 1);
    return host;
  }
  const size_t colon = host.rfind(':');
  return colon == std::string::npos ? host : host.substr(0, colon);
}

namespace {

using grpc::experimental::InterceptionHookPoints;

// ServerReflectionResponse{error_response: ErrorResponse{error_code, error_message}}, encoded
// by hand (field 7; its fields 1 and 2): gRPC does not install the reflection protos.
grpc::ByteBuffer ReflectionErrorResponse(int code, absl::string_view message) {
  auto varint = [](uint64_t v, std::string* out) {
    while (v >= 0x80) {
      out->push_back(static_cast<char>((v & 0x7f) | 0x80));
      v >>= 7;
    }
    out->push_back(static_cast<char>(v));
  };
  std::string inner;
  inner.push_back(0x08);  // error_code, varint.
  varint(static_cast<uint64_t>(code), &inner);
  inner.push_back(0x12);  // error_message, length-delimited.
  varint(message.size(), &inner);
  inner.append(message.data(), message.size());
  std::string outer;
  outer.push_back(0x3a);  // error_response, length-delimited.
  varint(inner.size(), &outer);
  outer += inner;
  grpc::Slice slice(outer);
  return grpc::ByteBuffer(&slice, 1);
}

class ReflectionAuthInterceptor final : public grpc::experimental::Interceptor {
 public:
  ReflectionAuthInterceptor(const Authenticator* auth, ServerMetrics* metrics)
      : auth_(auth), metrics_(metrics) {}

  void Intercept(grpc::experimental::InterceptorBatchMethods* methods) override {
    if (methods->QueryInterceptionHookPoint(InterceptionHookPoints::POST_RECV_INITIAL_METADATA)) {
      absl::StatusOr<std::string> client = auth_->Authenticate(*methods->GetRecvInitialMetadata());
      if (!client.ok()) refusal_ = std::string(client.status().message());
    }
    if (refusal_.has_value()) {
      // The handler still runs (an interceptor cannot stop it), but nothing it answers leaves.
      if (methods->QueryInterceptionHookPoint(InterceptionHookPoints::PRE_SEND_MESSAGE)) {
        *methods->GetSerializedSendMessage() =
            ReflectionErrorResponse(grpc::StatusCode::UNAUTHENTICATED, *refusal_);
      }
      if (methods->QueryInterceptionHookPoint(InterceptionHookPoints::PRE_SEND_STATUS)) {
        methods->ModifySendStatus(grpc::Status(grpc::StatusCode::UNAUTHENTICATED, *refusal_));
        metrics_->CountRequest("ServerReflectionInfo", "UNAUTHENTICATED");
      }
    }
    methods->Proceed();
  }

 private:
  const Authenticator* auth_;
  ServerMetrics* metrics_;
  std::optional<std::string> refusal_;  // The call is not authenticated: why.
};

class ReflectionAuthFactory final : public grpc::experimental::ServerInterceptorFactoryInterface {
 public:
  ReflectionAuthFactory(const Authenticator* auth, ServerMetrics* metrics)
      : auth_(auth), metrics_(metrics) {}
  grpc::experimental::Interceptor* CreateServerInterceptor(
      grpc::experimental::ServerRpcInfo* info) override {
    if (info->method() == nullptr || !absl::StartsWith(info->method(), "/grpc.reflection.")) {
      return nullptr;  // Policy checks in its handlers; health stays open.
    }
    return new ReflectionAuthInterceptor(auth_, metrics_);
  }

 private:
  const Authenticator* auth_;
  ServerMetrics* metrics_;
};

}  // namespace

std::unique_ptr<grpc::experimental::ServerInterceptorFactoryInterface>
MakeReflectionAuthInterceptor(const Authenticator* auth, ServerMetrics* metrics) {
  return std::make_unique<ReflectionAuthFactory>(auth, metrics);
}

}  // namespace diffclone::server
