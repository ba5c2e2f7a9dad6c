// The policy server's transport security: plaintext, TLS, or mutual TLS (docs/api.md, "TLS").
// diffclone_server's --tls_cert, --tls_key and --tls_client_ca set ServerTlsOptions.
#ifndef DIFFCLONE_SERVER_TLS_CREDENTIALS_H_
#define DIFFCLONE_SERVER_TLS_CREDENTIALS_H_

#include <memory>
#include <string>

#include <grpcpp/security/server_credentials.h>

#include "absl/status/statusor.h"

namespace diffclone::server {

// PEM file paths. All empty: plaintext.
struct ServerTlsOptions {
  // The server's certificate chain (--tls_cert): its certificate first, then any
  // intermediates. Clients check its names (SANs) against the address they dial.
  std::string cert_file{};
  // The certificate's private key (--tls_key), unencrypted. Give both cert_file and key_file,
  // or neither.
  std::string key_file{};
  // Mutual TLS (--tls_client_ca): the CA certificate(s) that client certificates must chain
  // to. When set, a client without a certificate signed by one of them is refused during the
  // handshake. Needs cert_file and key_file.
  std::string client_ca_file{};

  // True when any file is set (MakeServerCredentials then requires a valid combination).
  bool enabled() const {
    return !cert_file.empty() || !key_file.empty() || !client_ca_file.empty();
  }
};

// The credentials for grpc::ServerBuilder::AddListeningPort: insecure when !enabled(), else
// TLS with the cert and key, requiring and verifying a client certificate
// (GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY) when client_ca_file is set.
// Every file is read and checked here, so a wrong one fails at startup with a clear message:
// INVALID_ARGUMENT naming the option, its flag, the path and what is wrong (missing,
// unreadable, empty, not PEM, not a certificate or key, an encrypted key, PEM that OpenSSL
// cannot parse, a key that is not the certificate's, a cert without its key or the reverse).
absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> MakeServerCredentials(
    const ServerTlsOptions& options);

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_TLS_CREDENTIALS_H_
