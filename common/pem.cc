#include "common/pem.h"

#include <string_view>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "common/small_file.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

// Far beyond any certificate chain or CA bundle (the system's is ~200 KB): a bigger file is
// the wrong file.
constexpr size_t kMaxPemBytes = 16 << 20;

}  // namespace

std::vector<std::string> PemLabels(const std::string& text) {
  std::vector<std::string> labels;
  constexpr std::string_view kBegin = "-----BEGIN ";
  for (size_t at = text.find(kBegin); at != std::string::npos; at = text.find(kBegin, at + 1)) {
    const size_t start = at + kBegin.size();
    const size_t end = text.find("-----", start);
    if (end == std::string::npos) break;
    labels.push_back(text.substr(start, end - start));
  }
  return labels;
}

absl::StatusOr<std::string> ReadPemFile(absl::string_view what, const std::string& path,
                                        PemKind kind) {
  DC_ASSIGN_OR_RETURN(std::string text, ReadSmallFile(what, path, "PEM file", kMaxPemBytes));
  auto error = [&](absl::string_view why) { return SmallFileError(what, path, why); };

  if (text.empty()) return error("is empty");
  const std::vector<std::string> labels = PemLabels(text);
  if (labels.empty()) {
    return error(
        "is not PEM (no '-----BEGIN' line); give the base64 text form, e.g. "
        "'openssl x509 -inform der' converts a DER certificate");
  }
  bool certificate = false, key = false, encrypted_key = false;
  for (const std::string& label : labels) {
    if (label == "CERTIFICATE") certificate = true;
    if (label == "ENCRYPTED PRIVATE KEY") {
      encrypted_key = true;
    } else if (absl::EndsWith(label, "PRIVATE KEY")) {
      key = true;
    }
  }
  // Traditional (PKCS#1, SEC1) keys say they are encrypted in a header.
  if (key && absl::StrContains(text, "Proc-Type: 4,ENCRYPTED")) encrypted_key = true;
  if (kind == PemKind::kCertificates) {
    if (certificate) return text;
    if (key || encrypted_key) {
      return error("holds a private key, not a certificate (swapped with the key?)");
    }
    return error(absl::StrCat(
        "holds no certificate (no '-----BEGIN CERTIFICATE-----'; its first PEM block is '",
        labels[0], "')"));
  }
  if (encrypted_key) {
    return error(
        "the private key is encrypted; gRPC needs it unencrypted (e.g. 'openssl pkey -in KEY "
        "-out KEY.plain', and keep that file readable only by its owner)");
  }
  if (key) return text;
  if (certificate) return error("holds a certificate, not a private key (swapped with the cert?)");
  return error(absl::StrCat(
      "holds no private key (no '-----BEGIN ... PRIVATE KEY-----'; its first PEM block is '",
      labels[0], "')"));
}

}  // namespace diffclone
