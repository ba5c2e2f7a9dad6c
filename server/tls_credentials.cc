#include "server/tls_credentials.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <memory>
#include <string_view>
#include <system_error>
#include <vector>

#include <grpcpp/security/server_credentials.h>
#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/evp.h>
#include <openssl/pem.h>
#include <openssl/x509.h>

#include "absl/status/status.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"

namespace diffclone::server {
namespace {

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

// The first error on OpenSSL's queue, and an empty queue.
std::string OpenSslError() {
  const unsigned long code = ERR_peek_error();
  char text[256] = "no detail";
  if (code != 0) ERR_error_string_n(code, text, sizeof(text));
  ERR_clear_error();
  return text;
}

struct OpenSslFree {
  void operator()(BIO* p) const { BIO_free(p); }
  void operator()(X509* p) const { X509_free(p); }
  void operator()(EVP_PKEY* p) const { EVP_PKEY_free(p); }
};
template <typename T>
using OpenSslPtr = std::unique_ptr<T, OpenSslFree>;

OpenSslPtr<BIO> MemoryBio(const std::string& text) {
  return OpenSslPtr<BIO>(BIO_new_mem_buf(text.data(), static_cast<int>(text.size())));
}

// Never asks for a passphrase (OpenSSL's default callback would prompt on the terminal).
int NoPassphrase(char*, int, int, void*) { return 0; }

// Parses every CERTIFICATE block of `text` (ReadPem found at least one); returns the first.
absl::StatusOr<OpenSslPtr<X509>> ParseCertificates(absl::string_view what, const std::string& path,
                                                   const std::string& text) {
  int expected = 0;
  for (const std::string& label : PemLabels(text)) expected += label == "CERTIFICATE";
  OpenSslPtr<BIO> bio = MemoryBio(text);
  OpenSslPtr<X509> first;
  for (int i = 0; i < expected; ++i) {
    OpenSslPtr<X509> cert(PEM_read_bio_X509(bio.get(), nullptr, NoPassphrase, nullptr));
    if (cert == nullptr) {
      return FileError(what, path,
                       absl::StrCat("certificate ", i + 1, " of ", expected,
                                    " does not parse (OpenSSL: ", OpenSslError(), ")"));
    }
    if (i == 0) first = std::move(cert);
  }
  ERR_clear_error();
  return first;
}

constexpr char kCert[] = "cert_file (--tls_cert)";
constexpr char kKey[] = "key_file (--tls_key)";
constexpr char kClientCa[] = "client_ca_file (--tls_client_ca)";

}  // namespace

absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> MakeServerCredentials(
    const ServerTlsOptions& options) {
  if (!options.enabled()) return grpc::InsecureServerCredentials();
  if (options.cert_file.empty() || options.key_file.empty()) {
    if (options.cert_file.empty() && options.key_file.empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat(kClientCa, " is set but ", kCert, " and ", kKey,
                       " are not: mutual TLS needs the server's own certificate and key too"));
    }
    const bool has_cert = !options.cert_file.empty();
    return absl::InvalidArgumentError(absl::StrCat(has_cert ? kKey : kCert, " is not set but ",
                                                   has_cert ? kCert : kKey,
                                                   " is: give both (TLS) or neither (plaintext)"));
  }
  grpc::SslServerCredentialsOptions ssl(
      options.client_ca_file.empty() ? GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE
                                     : GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
  grpc::SslServerCredentialsOptions::PemKeyCertPair pair;
  absl::StatusOr<std::string> cert = ReadPem(kCert, options.cert_file, PemKind::kCertificates);
  if (!cert.ok()) return cert.status();
  absl::StatusOr<std::string> key = ReadPem(kKey, options.key_file, PemKind::kPrivateKey);
  if (!key.ok()) return key.status();
  // What gRPC would otherwise find only when the server starts listening, and report as a
  // log line and a port it cannot open.
  absl::StatusOr<OpenSslPtr<X509>> leaf = ParseCertificates(kCert, options.cert_file, *cert);
  if (!leaf.ok()) return leaf.status();
  OpenSslPtr<BIO> key_bio = MemoryBio(*key);
  OpenSslPtr<EVP_PKEY> private_key(
      PEM_read_bio_PrivateKey(key_bio.get(), nullptr, NoPassphrase, nullptr));
  if (private_key == nullptr) {
    return FileError(
        kKey, options.key_file,
        absl::StrCat("the private key does not parse (OpenSSL: ", OpenSslError(), ")"));
  }
  if (X509_check_private_key(leaf->get(), private_key.get()) != 1) {
    ERR_clear_error();
    return absl::InvalidArgumentError(absl::StrCat(
        kKey, " '", options.key_file, "' is not the key of ", kCert, " '", options.cert_file,
        "' (the first certificate's public key does not match it)"));
  }
  pair.cert_chain = *std::move(cert);
  pair.private_key = *std::move(key);
  ssl.pem_key_cert_pairs.push_back(std::move(pair));
  if (!options.client_ca_file.empty()) {
    absl::StatusOr<std::string> ca =
        ReadPem(kClientCa, options.client_ca_file, PemKind::kCertificates);
    if (!ca.ok()) return ca.status();
    if (absl::StatusOr<OpenSslPtr<X509>> parsed =
            ParseCertificates(kClientCa, options.client_ca_file, *ca);
        !parsed.ok()) {
      return parsed.status();
    }
    ssl.pem_root_certs = *std::move(ca);
  }
  std::shared_ptr<grpc::ServerCredentials> credentials = grpc::SslServerCredentials(ssl);
  if (credentials == nullptr) {
    return absl::InternalError(absl::StrCat("gRPC refused the TLS settings (", kCert, " '",
                                            options.cert_file, "', ", kKey, " '", options.key_file,
                                            "')"));
  }
  return credentials;
}

}  // namespace diffclone::server
