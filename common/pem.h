// PEM files for TLS, checked before gRPC sees them: gRPC itself reports a wrong file only as a
// failed handshake, long after start, and without the file's name. Shared by the server's
// credentials (server/tls_credentials.h) and the clients' (client/tls.h).
#ifndef DIFFCLONE_COMMON_PEM_H_
#define DIFFCLONE_COMMON_PEM_H_

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace diffclone {

enum class PemKind {
  kCertificates,  // One or more "CERTIFICATE" blocks: a chain or a CA bundle.
  kPrivateKey,    // An unencrypted private key (PKCS#8, PKCS#1 or SEC1).
};

// The labels of the PEM blocks in `text` ("CERTIFICATE", "PRIVATE KEY", ...), in order.
std::vector<std::string> PemLabels(const std::string& text);

// The file's text when it holds PEM of `kind`. Otherwise INVALID_ARGUMENT
// "WHAT 'PATH': WHY" (common/small_file.h), WHY saying what is wrong in words a person can act
// on: empty, not PEM (DER, say), a key where a certificate belongs or the reverse, an
// encrypted key. Whether the base64 inside parses is left to OpenSSL.
absl::StatusOr<std::string> ReadPemFile(absl::string_view what, const std::string& path,
                                        PemKind kind);

}  // namespace diffclone

#endif  // DIFFCLONE_COMMON_PEM_H_
