// The command-line clients' connection flags, defined once for diffclone_client,
// diffclone_robot and diffclone_loadgen: TLS (--tls, --tls_ca, --tls_cert, --tls_key,
// --tls_server_name), the bearer token (--token_file) and load balancing (--load_balancing).
#ifndef DIFFCLONE_CLIENT_CONNECTION_FLAGS_H_
#define DIFFCLONE_CLIENT_CONNECTION_FLAGS_H_

#include <string>

#include "client/policy_client.h"
#include "client/tls.h"

namespace diffclone::client {

// The TLS flags' values, for PolicyClientOptions::tls or MakeChannel.
ClientTlsOptions TlsOptionsFromFlags();
// --token_file (empty: none), for PolicyClientOptions::token_file or ReadBearerTokenFile.
std::string TokenFileFromFlags();
// --load_balancing, for PolicyClientOptions::load_balancing or ApplyLoadBalancing.
std::string LoadBalancingFromFlags();

// Sets options->tls, token_file and load_balancing from the flags.
void ApplyConnectionFlags(PolicyClientOptions* options);

}  // namespace diffclone::client

#endif  // DIFFCLONE_CLIENT_CONNECTION_FLAGS_H_
