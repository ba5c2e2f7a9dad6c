#include "server/tls_credentials.h"

#include <memory>

#include <grpcpp/security/server_credentials.h>
#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/evp.h>
#include <openssl/pem.h>
#include <openssl/x509.h>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"
#include "common/pem.h"
#include "common/small_file.h"

namespace diffclone::server {
namespace {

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

// Parses every CERTIFICATE block of `text` (ReadPemFile found at least one); returns the first.
absl::StatusOr<OpenSslPtr<X509>> ParseCertificates(absl::string_view what, const std::string& path,
                                                   const std::string& text) {
  int expected = 0;
  for (const std::string& label : PemLabels(text)) expected += label == "CERTIFICATE";
  OpenSslPtr<BIO> bio = MemoryBio(text);
  OpenSslPtr<X509> first;
  for (int i = 0; i < expected; ++i) {
    OpenSslPtr<X509> cert(PEM_read_bio_X509(bio.get(), nullptr, NoPassphrase, nullptr));
    if (cert == nullptr) {
      return SmallFileError(what, path,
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
  absl::StatusOr<std::string> cert = ReadPemFile(kCert, options.cert_file, PemKind::kCertificates);
  if (!cert.ok()) return cert.status();
  absl::StatusOr<std::string> key = ReadPemFile(kKey, options.key_file, PemKind::kPrivateKey);
  if (!key.ok()) return key.status();
  // What gRPC would otherwise find only when the server starts listening, and report as a
  // log line and a port it cannot open.
  absl::StatusOr<OpenSslPtr<X509>> leaf = ParseCertificates(kCert, options.cert_file, *cert);
  if (!leaf.ok()) return leaf.status();
  OpenSslPtr<BIO> key_bio = MemoryBio(*key);
  OpenSslPtr<EVP_PKEY> private_key(
      PEM_read_bio_PrivateKey(key_bio.get(), nullptr, NoPassphrase, nullptr));
  if (private_key == nullptr) {
    return SmallFileError(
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
        ReadPemFile(kClientCa, options.client_ca_file, PemKind::kCertificates);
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
