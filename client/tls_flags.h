// The command-line clients' TLS flags (--tls, --tls_ca, --tls_cert, --tls_key,
// --tls_server_name), defined once for diffclone_client and diffclone_robot.
#ifndef DIFFCLONE_CLIENT_TLS_FLAGS_H_
#define DIFFCLONE_CLIENT_TLS_FLAGS_H_

#include "client/tls.h"

namespace diffclone::client {

// The flags' values, for PolicyClientOptions::tls or MakeChannel.
ClientTlsOptions TlsOptionsFromFlags();

}  // namespace diffclone::client

#endif  // DIFFCLONE_CLIENT_TLS_FLAGS_H_
