// Channel credentials for clients of a diffclone_server: plaintext, TLS, or mutual TLS
// (docs/api.md, "TLS"). The command-line clients' --tls_ca, --tls_cert, --tls_key and
// --tls_server_name set ClientTlsOptions.
//
//   ClientTlsOptions tls{.ca_file = "ca.pem", .cert_file = "robot.pem", .key_file = "robot.key"};
//   absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> creds = MakeChannelCredentials(tls);
//   if (!creds.ok()) ...
//   grpc::ChannelArguments args;
//   ApplyTlsChannelArguments(tls, &args);
//   auto channel = grpc::CreateCustomChannel("policy:50051", *creds, args);
//
// or MakeChannel(target, tls) for both steps.
#ifndef DIFFCLONE_CLIENT_TLS_H_
#define DIFFCLONE_CLIENT_TLS_H_

#include <memory>
#include <string>

#include <grpcpp/channel.h>
#include <grpcpp/security/credentials.h>
#include <grpcpp/support/channel_arguments.h>

#include "absl/status/statusor.h"

namespace diffclone::client {

// PEM file paths and the name to check. All empty (and use_tls false): plaintext. Any one
// set: TLS.
struct ClientTlsOptions {
  // TLS even with nothing else set (--tls): a server whose certificate the system's roots
  // trust, and no client certificate.
  bool use_tls = false;
  // The CA certificate(s) to verify the server's certificate with (--tls_ca). Empty with TLS
  // on: gRPC's default roots (the file GRPC_DEFAULT_SSL_ROOTS_FILE_PATH names, else the OS
  // trust store in /etc/ssl/certs), for servers with a publicly trusted certificate.
  std::string ca_file{};
  // Mutual TLS: this client's certificate chain (--tls_cert) and its unencrypted private key
  // (--tls_key). Give both or neither.
  std::string cert_file{};
  std::string key_file{};
  // The name the server's certificate must carry (--tls_server_name), when it differs from
  // the host in the target (say, dialling 10.0.0.7:50051 for a certificate of
  // policy.internal). Empty: the target's host. Takes effect through
  // ApplyTlsChannelArguments.
  std::string server_name{};

  bool enabled() const {
    return use_tls || !ca_file.empty() || !cert_file.empty() || !key_file.empty() ||
           !server_name.empty();
  }
};

// Insecure credentials when !enabled(), else TLS verifying the server against ca_file (or the
// system's roots), presenting cert_file and key_file when set. Every file is read and checked
// here: INVALID_ARGUMENT names the option, its flag, the path and what is wrong (missing,
// unreadable, empty, not PEM, not a certificate or key, an encrypted key, a cert without its
// key or the reverse). Whether the server trusts the client is known only on connecting: a
// refused handshake is UNAVAILABLE on the first call.
absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> MakeChannelCredentials(
    const ClientTlsOptions& options);

// Sets GRPC_SSL_TARGET_NAME_OVERRIDE_ARG to server_name when it is set (which turns TLS on);
// otherwise leaves `args` as they are.
void ApplyTlsChannelArguments(const ClientTlsOptions& options, grpc::ChannelArguments* args);

// grpc::CreateCustomChannel(target, MakeChannelCredentials(options), args with
// ApplyTlsChannelArguments): both steps at once. Like any gRPC channel it connects lazily.
absl::StatusOr<std::shared_ptr<grpc::Channel>> MakeChannel(
    const std::string& target, const ClientTlsOptions& options,
    grpc::ChannelArguments args = grpc::ChannelArguments());

}  // namespace diffclone::client

#endif  // DIFFCLONE_CLIENT_TLS_H_
