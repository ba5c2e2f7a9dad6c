#include "client/tls.h"

#include <utility>

#include <grpcpp/create_channel.h>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"
#include "common/pem.h"
#include "common/status_macros.h"

namespace diffclone::client {
namespace {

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
    DC_ASSIGN_OR_RETURN(ssl.pem_root_certs,
                        ReadPemFile(kCa, options.ca_file, PemKind::kCertificates));
  }
  if (!options.cert_file.empty()) {
    DC_ASSIGN_OR_RETURN(std::string cert,
                        ReadPemFile(kCert, options.cert_file, PemKind::kCertificates));
    DC_ASSIGN_OR_RETURN(std::string key, ReadPemFile(kKey, options.key_file, PemKind::kPrivateKey));
    ssl.pem_cert_chain = std::move(cert);
    ssl.pem_private_key = std::move(key);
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
  DC_ASSIGN_OR_RETURN(std::shared_ptr<grpc::ChannelCredentials> credentials,
                      MakeChannelCredentials(options));
  ApplyTlsChannelArguments(options, &args);
  return grpc::CreateCustomChannel(target, credentials, args);
}

}  // namespace diffclone::client
