#include "client/connection_flags.h"

#include <string>

#include "absl/flags/flag.h"

ABSL_FLAG(bool, tls, false,
          "TLS to the server, verified with the system's roots (any --tls_* flag also turns "
          "TLS on).");
ABSL_FLAG(std::string, tls_ca, "",
          "TLS: CA certificate(s), PEM, to verify the server with. Any --tls_* flag turns TLS "
          "on; without --tls_ca the system's roots verify the server.");
ABSL_FLAG(std::string, tls_cert, "",
          "Mutual TLS: this client's certificate chain, PEM, for a server run with "
          "--tls_client_ca. Needs --tls_key.");
ABSL_FLAG(std::string, tls_key, "", "Mutual TLS: the private key of --tls_cert, PEM, unencrypted.");
ABSL_FLAG(std::string, tls_server_name, "",
          "TLS: the name the server's certificate must hold, when it is not the target's host "
          "(default: that host).");
ABSL_FLAG(std::string, token_file, "",
          "A file holding the bearer token for a server run with --auth_tokens: the token "
          "alone, or a NAME TOKEN line of the server's file. Every call then carries "
          "\"authorization: Bearer TOKEN\". Use TLS with it.");
ABSL_FLAG(std::string, load_balancing, "",
          "How calls spread over the addresses the target resolves to: empty (gRPC's default, "
          "pick_first: all on the first that answers), pick_first, or round_robin (each call "
          "or stream on the next; e.g. dns:///policy-headless:50051 to use every pod).");

namespace diffclone::client {

ClientTlsOptions TlsOptionsFromFlags() {
  return {.use_tls = absl::GetFlag(FLAGS_tls),
          .ca_file = absl::GetFlag(FLAGS_tls_ca),
          .cert_file = absl::GetFlag(FLAGS_tls_cert),
          .key_file = absl::GetFlag(FLAGS_tls_key),
          .server_name = absl::GetFlag(FLAGS_tls_server_name)};
}

std::string TokenFileFromFlags() { return absl::GetFlag(FLAGS_token_file); }

std::string LoadBalancingFromFlags() { return absl::GetFlag(FLAGS_load_balancing); }

void ApplyConnectionFlags(PolicyClientOptions* options) {
  options->tls = TlsOptionsFromFlags();
  options->token_file = TokenFileFromFlags();
  options->load_balancing = LoadBalancingFromFlags();
}

}  // namespace diffclone::client
