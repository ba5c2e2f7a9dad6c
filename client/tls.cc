#include "client/tls.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <string_view>
#include <system_error>
#include <utility>
#include <vector>

#include <grpcpp/create_channel.h>

#include "absl/status/status.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"

namespace diffclone::client {
namespace {

// The PEM checks are server/tls_credentials.cc's: the server and its clients share no code
// beyond proto/.
// Far beyond any certificate chain or CA bundle (the system's is ~200 KB): a bigger file is
// the wrong file.
constexpr off_t kMaxPemBytes = 16 << 20;

enum class PemKind { kCertificates, kPrivateKey };

// `what` names the option and its flag, e.g. "cert_file (--tls_cert)".
absl::Status FileError(absl::string_view what, const std::string& path, absl::string_view why) {
  return absl::InvalidArgumentError(absl::StrCat(what, " '", path, "': ", why));
}

// The labels of the file's PEM blocks ("CERTIFICATE", "PRIVATE KEY", ...), in order.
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

// The whole file, checked to hold PEM of the right kind.
absl::StatusOr<std::string> ReadPem(absl::string_view what, const std::string& path, PemKind kind) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) {
    const int error = errno;
    if (error == ENOENT) return FileError(what, path, "no such file");
    if (error == EACCES) return FileError(what, path, "permission denied (cannot read it)");
    return FileError(what, path,
                     absl::StrCat("cannot open: ", std::generic_category().message(error)));
  }
  std::string text;
  absl::Status status;
  struct stat info;
  if (::fstat(fd, &info) != 0) {
    status = FileError(what, path, std::generic_category().message(errno));
  } else if (S_ISDIR(info.st_mode)) {
    status = FileError(what, path, "is a directory, not a PEM file");
  } else if (info.st_size > kMaxPemBytes) {
    status = FileError(what, path, absl::StrCat("is ", info.st_size, " bytes: not a PEM file"));
  } else {
    char buffer[1 << 14];
    while (true) {
      const ssize_t n = ::read(fd, buffer, sizeof(buffer));
      if (n < 0 && errno == EINTR) continue;
      if (n < 0) {
        status = FileError(what, path,
                           absl::StrCat("cannot read: ", std::generic_category().message(errno)));
        break;
      }
      if (n == 0) break;
      text.append(buffer, size_t(n));
      if (text.size() > size_t{kMaxPemBytes}) {
        status = FileError(what, path, "too large for a PEM file");
        break;
      }
    }
  }
  ::close(fd);
  if (!status.ok()) return status;

  if (text.empty()) return FileError(what, path, "is empty");
  const std::vector<std::string> labels = PemLabels(text);
  if (labels.empty()) {
    return FileError(what, path,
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
      return FileError(what, path,
                       "holds a private key, not a certificate (swapped with the key?)");
    }
    return FileError(what, path,
                     absl::StrCat("holds no certificate (no '-----BEGIN CERTIFICATE-----'; its "
                                  "first PEM block is '",
                                  labels[0], "')"));
  }
  if (encrypted_key) {
    return FileError(what, path,
                     "the private key is encrypted; gRPC needs it unencrypted (e.g. 'openssl "
                     "pkey -in KEY -out KEY.plain', and keep that file readable only by the "
                     "server)");
  }
  if (key) return text;
  if (certificate) {
    return FileError(what, path, "holds a certificate, not a private key (swapped with the cert?)");
  }
  return FileError(what, path,
                   absl::StrCat("holds no private key (no '-----BEGIN ... PRIVATE KEY-----'; its "
                                "first PEM block is '",
                                labels[0], "')"));
}

constexpr char kCa[] = "ca_file (--tls_ca)";
constexpr char kCert[] = "cert_file (--tls_cert)";
constexpr char kKey[] = "key_file (--tls_key)";

}  // namespace

absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> MakeChannelCredentials(
    const ClientTlsOptions& options) {
  if (!options.enabled()) return grpc::InsecureChannelCredentials();
  if (options.cert_file.empty() != options.key_file.empty()) {
    const bool has_cert = !options.cert_file.empty();
    return absl::InvalidArgumentError(
        absl::StrCat(has_cert ? kKey : kCert, " is not set but ", has_cert ? kCert : kKey,
                     " is: a client certificate needs its key (give both for mutual TLS, or "
                     "neither)"));
  }
  grpc::SslCredentialsOptions ssl;
  if (!options.ca_file.empty()) {
    absl::StatusOr<std::string> ca = ReadPem(kCa, options.ca_file, PemKind::kCertificates);
    if (!ca.ok()) return ca.status();
    ssl.pem_root_certs = *std::move(ca);
  }
  if (!options.cert_file.empty()) {
    absl::StatusOr<std::string> cert = ReadPem(kCert, options.cert_file, PemKind::kCertificates);
    if (!cert.ok()) return cert.status();
    absl::StatusOr<std::string> key = ReadPem(kKey, options.key_file, PemKind::kPrivateKey);
    if (!key.ok()) return key.status();
    ssl.pem_cert_chain = *std::move(cert);
    ssl.pem_private_key = *std::move(key);
  }
  std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::SslCredentials(ssl);
  if (credentials == nullptr) return absl::InternalError("gRPC refused the TLS settings");
  return credentials;
}

void ApplyTlsChannelArguments(const ClientTlsOptions& options, grpc::ChannelArguments* args) {
  if (!options.server_name.empty()) {
    args->SetSslTargetNameOverride(options.server_name);
  }
}

absl::StatusOr<std::shared_ptr<grpc::Channel>> MakeChannel(const std::string& target,
                                                           const ClientTlsOptions& options,
                                                           grpc::ChannelArguments args) {
  absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> credentials =
      MakeChannelCredentials(options);
  if (!credentials.ok()) return credentials.status();
  ApplyTlsChannelArguments(options, &args);
  return grpc::CreateCustomChannel(target, *credentials, args);
}

}  // namespace diffclone::client
