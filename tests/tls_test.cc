// TLS and mutual TLS between a real policy server (the tiny parity model, tests/fixtures.md)
// and gRPC channels from client/tls.h, over loopback. The certificates are made at test time
// with the openssl command line: a CA, a server certificate for localhost / 127.0.0.1, a
// client certificate from the same CA, and an unrelated CA with a client certificate of its
// own. Keys are EC P-256, so making them takes milliseconds.
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <memory>
#include <string>

#include <gmock/gmock.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "client/policy_client.h"
#include "client/tls.h"
#include "diffclone/v1/policy.grpc.pb.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "server/policy_server.h"
#include "server/tls_credentials.h"
#include "tests/harness.h"

namespace diffclone {
namespace {

using client::ClientTlsOptions;
using client::MakeChannel;
using client::MakeChannelCredentials;
using server::MakeServerCredentials;
using server::ServerTlsOptions;
using ::testing::HasSubstr;
namespace health = grpc::health::v1;

// openssl's configuration for the certificates: a CA that may sign, a server certificate with
// the names a loopback client dials, a client certificate.
constexpr char kOpensslConfig[] = R"([req]
distinguished_name = dn
[dn]
[ca]
basicConstraints = critical, CA:TRUE
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
[server]
basicConstraints = CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth
subjectAltName = DNS:localhost, IP:127.0.0.1
authorityKeyIdentifier = keyid
[client]
basicConstraints = CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = clientAuth
authorityKeyIdentifier = keyid
)";

// The test's certificates, in a temporary directory removed at exit.
class Pki : public ::testing::Environment {
 public:
  static const Pki& Get() { return *instance_; }
  std::string Path(const std::string& name) const { return dir_ + "/" + name; }

  void SetUp() override {
    instance_ = this;
    char dir[] = "/tmp/diffclone_tls_test_XXXXXX";
    ASSERT_NE(::mkdtemp(dir), nullptr);
    dir_ = dir;
    testing::WriteFile(Path("openssl.cnf"), kOpensslConfig);
    const std::string newkey = "-newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes";
    Run(absl::StrCat("openssl req -x509 ", newkey, " -keyout ca.key -out ca.pem -days 2",
                     " -subj /CN=diffclone-test-ca -config openssl.cnf -extensions ca"));
    Run(absl::StrCat("openssl req -x509 ", newkey,
                     " -keyout other_ca.key -out other_ca.pem -days 2",
                     " -subj /CN=unrelated-ca -config openssl.cnf -extensions ca"));
    Issue("server", "localhost", "ca", "server", 2);
    Issue("client", "robot-1", "ca", "client", 3);
    Issue("other_client", "robot-1", "other_ca", "client", 4);
    // Wrong files of the kinds people pass by mistake.
    Run("openssl x509 -in server.pem -outform der -out server.der");
    Run("openssl pkey -in client.key -aes256 -passout pass:secret -out encrypted.key");
    testing::WriteFile(Path("empty.pem"), "");
    testing::WriteFile(Path("garbled.pem"),
                       "-----BEGIN CERTIFICATE-----\nnot base64\n-----END CERTIFICATE-----\n");
    testing::WriteFile(Path("garbled.key"),
                       "-----BEGIN PRIVATE KEY-----\nnot base64\n-----END PRIVATE KEY-----\n");
    ready_ = !::testing::Test::HasFatalFailure();
  }
  void TearDown() override {
    if (!dir_.empty()) std::filesystem::remove_all(dir_);
  }
  bool ready() const { return ready_; }

 private:
  // A command in the directory; its output is shown only when it fails.
  void Run(const std::string& command) {
    const std::string full = absl::StrCat("cd '", dir_, "' && ", command, " > openssl.log 2>&1");
    const int rc = std::system(full.c_str());
    ASSERT_EQ(rc, 0) << command << "\n"
                     << testing::ReadFile(Path("openssl.log"))
                     << "(is the openssl command installed? scripts/install_deps.sh installs it)";
  }
  // NAME.key and NAME.pem: a certificate for `cn` signed by `ca`, with the extensions of
  // section `extensions`.
  void Issue(const std::string& name, const std::string& cn, const std::string& ca,
             const std::string& extensions, int serial) {
    Run(absl::StrCat("openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes",
                     " -keyout ", name, ".key -out ", name, ".csr -subj /CN=", cn,
                     " -config openssl.cnf"));
    Run(absl::StrCat("openssl x509 -req -in ", name, ".csr -CA ", ca, ".pem -CAkey ", ca,
                     ".key -set_serial ", serial, " -days 2 -out ", name,
                     ".pem -extfile openssl.cnf -extensions ", extensions));
  }

  static Pki* instance_;
  std::string dir_;
  bool ready_ = false;
};
Pki* Pki::instance_ = nullptr;
[[maybe_unused]] ::testing::Environment* const kPki = ::testing::AddGlobalTestEnvironment(new Pki);

std::string P(const std::string& name) { return Pki::Get().Path(name); }

server::ServerOptions TinyServer(const ServerTlsOptions& tls) {
  server::ServerOptions options = testing::TestServerOptions();
  options.threads = 1;
  options.tls = tls;
  return options;
}

// One health check of diffclone.v1.Policy, failing fast (no wait for ready): a refused
// handshake is UNAVAILABLE at once. Sets *security to the channel's transport security type.
grpc::Status Check(const std::shared_ptr<grpc::Channel>& channel, std::string* security = nullptr) {
  auto stub = health::Health::NewStub(channel);
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
  health::HealthCheckRequest request;
  request.set_service("diffclone.v1.Policy");
  health::HealthCheckResponse response;
  grpc::Status status = stub->Check(&context, request, &response);
  if (status.ok() && response.status() != health::HealthCheckResponse::SERVING) {
    return grpc::Status(grpc::StatusCode::FAILED_PRECONDITION, "not SERVING");
  }
  if (security != nullptr && context.auth_context() != nullptr) {
    for (const grpc::string_ref& v :
         context.auth_context()->FindPropertyValues("transport_security_type")) {
      *security = std::string(v.data(), v.size());
    }
  }
  return status;
}

std::shared_ptr<grpc::Channel> Channel(const std::string& target, const ClientTlsOptions& tls) {
  absl::StatusOr<std::shared_ptr<grpc::Channel>> channel = MakeChannel(target, tls);
  EXPECT_TRUE(channel.ok()) << channel.status();
  return channel.ok() ? *channel : nullptr;
}

// A TLS server and a mutual-TLS server for the whole suite: starting one warms the model up.
class TlsServerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    ASSERT_TRUE(Pki::Get().ready());
    for (bool mutual : {false, true}) {
      ServerTlsOptions tls{.cert_file = P("server.pem"), .key_file = P("server.key")};
      if (mutual) tls.client_ca_file = P("ca.pem");
      (mutual ? mtls_ : tls_) = testing::StartTestServer(TinyServer(tls)).release();
    }
  }
  static void TearDownTestSuite() {
    delete tls_;
    delete mtls_;
    tls_ = mtls_ = nullptr;
  }
  void SetUp() override {
    ASSERT_NE(tls_, nullptr);
    ASSERT_NE(mtls_, nullptr);
  }
  static std::string Target(const server::PolicyServer* s) {
    return absl::StrCat("127.0.0.1:", s->port());
  }

  static server::PolicyServer* tls_;
  static server::PolicyServer* mtls_;
};
server::PolicyServer* TlsServerTest::tls_ = nullptr;
server::PolicyServer* TlsServerTest::mtls_ = nullptr;

// The target is always 127.0.0.1: the certificate's IP SAN as the target's host, and its DNS
// SAN through server_name. (Dialling "localhost" itself would resolve it through c-ares 1.18,
// whose ares_gethostbyname leaks the name, which fails the sanitizer run.)
TEST_F(TlsServerTest, RoundTripOverTls) {
  for (const std::string server_name : {"", "localhost"}) {
    std::shared_ptr<grpc::Channel> channel =
        Channel(Target(tls_), {.ca_file = P("ca.pem"), .server_name = server_name});
    ASSERT_NE(channel, nullptr);
    std::string security;
    grpc::Status s = Check(channel, &security);
    EXPECT_TRUE(s.ok()) << "'" << server_name << "': " << s.error_message();
    EXPECT_EQ(security, "ssl") << server_name;

    auto stub = v1::Policy::NewStub(channel);
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
    v1::ModelInfo info;
    s = stub->GetModelInfo(&context, v1::GetModelInfoRequest(), &info);
    ASSERT_TRUE(s.ok()) << "'" << server_name << "': " << s.error_message();
    EXPECT_GT(info.horizon(), 0u);
  }
}

TEST_F(TlsServerTest, PlaintextChannelIsRefused) {
  for (const server::PolicyServer* s : {tls_, mtls_}) {
    grpc::Status status = Check(grpc::CreateChannel(Target(s), grpc::InsecureChannelCredentials()));
    EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAVAILABLE) << status.error_message();
  }
}

TEST_F(TlsServerTest, UntrustedServerIsRefused) {
  // Another CA's roots; and the system's roots (server_name alone turns TLS on), which do not
  // hold the test's CA either.
  for (const ClientTlsOptions& tls : {ClientTlsOptions{.ca_file = P("other_ca.pem")},
                                      ClientTlsOptions{.server_name = "localhost"}}) {
    std::shared_ptr<grpc::Channel> channel = Channel(Target(tls_), tls);
    ASSERT_NE(channel, nullptr);
    grpc::Status s = Check(channel);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAVAILABLE) << tls.ca_file << tls.server_name;
  }
}

// --tls_server_name: the name checked against the certificate instead of the target's host.
TEST_F(TlsServerTest, ServerNameOverridesTheTargetsHost) {
  std::shared_ptr<grpc::Channel> channel =
      Channel(Target(tls_), {.ca_file = P("ca.pem"), .server_name = "localhost"});
  ASSERT_NE(channel, nullptr);
  grpc::Status s = Check(channel);
  EXPECT_TRUE(s.ok()) << s.error_message();
  // A name the certificate does not hold is refused, although the target's IP is in it: the
  // override is what is checked.
  channel = Channel(Target(tls_), {.ca_file = P("ca.pem"), .server_name = "policy.example"});
  ASSERT_NE(channel, nullptr);
  s = Check(channel);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAVAILABLE) << s.error_message();
}

TEST_F(TlsServerTest, MutualTlsNeedsAClientCertificateFromTheClientCa) {
  struct Case {
    const char* name;
    ClientTlsOptions tls;
    bool ok;
  };
  const Case cases[] = {
      {"no client certificate", {.ca_file = P("ca.pem")}, false},
      {"the client CA's certificate",
       {.ca_file = P("ca.pem"), .cert_file = P("client.pem"), .key_file = P("client.key")},
       true},
      {"another CA's certificate",
       {.ca_file = P("ca.pem"),
        .cert_file = P("other_client.pem"),
        .key_file = P("other_client.key")},
       false},
  };
  for (const Case& c : cases) {
    std::shared_ptr<grpc::Channel> channel = Channel(Target(mtls_), c.tls);
    ASSERT_NE(channel, nullptr) << c.name;
    std::string security;
    grpc::Status s = Check(channel, &security);
    if (c.ok) {
      EXPECT_TRUE(s.ok()) << c.name << ": " << s.error_message();
      EXPECT_EQ(security, "ssl") << c.name;
    } else {
      EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAVAILABLE) << c.name;
    }
  }
  // A client certificate is harmless where none is asked for.
  std::shared_ptr<grpc::Channel> channel = Channel(Target(tls_), cases[1].tls);
  ASSERT_NE(channel, nullptr);
  EXPECT_TRUE(Check(channel).ok());
}

// What robots use: PolicyClient over mutual TLS, Act and a Control stream; a bad file is
// refused when the client is made.
TEST_F(TlsServerTest, PolicyClientActsOverMutualTls) {
  auto client = client::PolicyClient::Create(
      {.target = Target(mtls_),
       .scheduler = "ddim",
       .num_inference_steps = 2,
       .tls = {.ca_file = P("ca.pem"), .cert_file = P("client.pem"), .key_file = P("client.key")}});
  ASSERT_TRUE(client.ok()) << client.status();
  ASSERT_TRUE((*client)->WaitForServing(absl::Seconds(20)).ok());
  absl::StatusOr<v1::ModelInfo> info = (*client)->GetModelInfo();
  ASSERT_TRUE(info.ok()) << info.status();
  std::vector<double> joints(info->joint_dim(), 0.1);
  std::vector<float> embedding(info->embedding_dim(), 0.5f);
  const client::Observation obs{.joint_positions = joints, .embedding = embedding};
  absl::StatusOr<client::ActionChunk> chunk = (*client)->Act(obs);
  ASSERT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(chunk->horizon, static_cast<int>(info->horizon()));
  std::unique_ptr<client::ControlStream> stream = (*client)->OpenControl();
  EXPECT_TRUE(stream->Send(obs).get().ok());

  auto bad = client::PolicyClient::Create(
      {.target = Target(mtls_), .tls = {.ca_file = P("ca.pem"), .cert_file = P("client.pem")}});
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(bad.status().message(), ::testing::HasSubstr("--tls_key"));
}

// diffclone_loadgen takes the clients' --tls* flags: a load run over mutual TLS, refused
// without the client certificate, and a usage error for a file that is not a certificate.
TEST_F(TlsServerTest, LoadGeneratorRunsOverMutualTls) {
  const std::string loadgen = testing::BinaryPath("client/loadgen/diffclone_loadgen");
  const auto run = [&](const std::string& flags, std::string* output) {
    std::filesystem::remove(P("report.json"));
    testing::ProgramResult result = testing::RunProgram(absl::StrCat(
        loadgen, " --target ", Target(mtls_), " -n 20 -c 2 --steps 2 --scheduler ddim",
        " --connect_timeout 3s --format json --output ", P("report.json"), " ", flags));
    *output = std::move(result.output);  // Its messages; the report is apart.
    return result.exit_code;
  };
  std::string out;
  ASSERT_EQ(run(absl::StrCat("--tls_ca ", P("ca.pem"), " --tls_cert ", P("client.pem"),
                             " --tls_key ", P("client.key")),
                &out),
            0)
      << out;
  const nlohmann::json report =
      nlohmann::json::parse(testing::ReadFile(P("report.json")), nullptr, false);
  ASSERT_FALSE(report.is_discarded()) << out;
  EXPECT_EQ(report["count"], 20) << out;
  EXPECT_EQ(report["statusCodeDistribution"]["OK"], 20) << out;
  EXPECT_EQ(report["options"]["insecure"], false) << out;
  EXPECT_EQ(report["options"]["cacert"], P("ca.pem")) << out;

  EXPECT_EQ(run(absl::StrCat("--tls_ca ", P("ca.pem")), &out), 1) << out;  // No client cert.
  EXPECT_THAT(out, HasSubstr("cannot connect"));
  EXPECT_EQ(run("", &out), 1) << out;  // Plaintext to a TLS port.
  EXPECT_EQ(run(absl::StrCat("--tls_ca ", P("server.der")), &out), 2) << out;
  EXPECT_THAT(out, HasSubstr("--tls_ca"));
  EXPECT_THAT(out, HasSubstr("server.der"));
}

// Bearer tokens on a TLS port: checked as over plaintext (auth_test.cc), through the client
// library; health checks need none.
TEST_F(TlsServerTest, BearerTokensOverTls) {
  const std::string token = "0123456789abcdef0123456789abcdef";
  testing::WriteFile(P("tokens.txt"), "# robots\nrobot-1 " + token + "\n");
  server::ServerOptions options =
      TinyServer({.cert_file = P("server.pem"), .key_file = P("server.key")});
  options.auth_tokens_file = P("tokens.txt");
  std::unique_ptr<server::PolicyServer> server = testing::StartTestServer(options);
  ASSERT_NE(server, nullptr);
  std::shared_ptr<grpc::Channel> channel = Channel(Target(server.get()), {.ca_file = P("ca.pem")});
  ASSERT_NE(channel, nullptr);
  std::string security;
  EXPECT_TRUE(Check(channel, &security).ok());
  EXPECT_EQ(security, "ssl");

  std::vector<double> joints(7, 0.1);
  std::vector<float> embedding(512, 0.5f);
  const client::Observation obs{.joint_positions = joints, .embedding = embedding};
  for (const std::string& sent :
       {std::string(), std::string("0123456789abcdef0123456789abcdee"), token}) {
    auto client = client::PolicyClient::Create({.target = Target(server.get()),
                                                .scheduler = "ddim",
                                                .num_inference_steps = 2,
                                                .tls = {.ca_file = P("ca.pem")},
                                                .bearer_token = sent});
    ASSERT_TRUE(client.ok()) << client.status();
    EXPECT_TRUE((*client)->WaitForServing(absl::Seconds(20)).ok());
    absl::StatusOr<v1::ModelInfo> info = (*client)->GetModelInfo();
    absl::StatusOr<client::ActionChunk> act = (*client)->Act(obs);
    std::unique_ptr<client::ControlStream> stream = (*client)->OpenControl();
    absl::StatusOr<client::ActionChunk> control = stream->Send(obs).get();
    for (const absl::Status& s : {info.status(), act.status(), control.status()}) {
      if (sent == token) {
        EXPECT_TRUE(s.ok()) << s;
      } else {
        EXPECT_EQ(s.code(), absl::StatusCode::kUnauthenticated) << "'" << sent << "': " << s;
        EXPECT_THAT(std::string(s.message()),
                    HasSubstr(sent.empty() ? "authorization metadata: missing" : "not valid"));
      }
    }
  }
}

class TlsFilesTest : public ::testing::Test {
 protected:
  void SetUp() override { ASSERT_TRUE(Pki::Get().ready()); }
};

TEST_F(TlsFilesTest, GoodServerOptionsMakeCredentials) {
  EXPECT_FALSE(ServerTlsOptions().enabled());
  absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> creds =
      MakeServerCredentials(ServerTlsOptions());
  ASSERT_TRUE(creds.ok()) << creds.status();
  EXPECT_NE(*creds, nullptr);
  creds = MakeServerCredentials({.cert_file = P("server.pem"), .key_file = P("server.key")});
  ASSERT_TRUE(creds.ok()) << creds.status();
  EXPECT_NE(*creds, nullptr);
  creds = MakeServerCredentials(
      {.cert_file = P("server.pem"), .key_file = P("server.key"), .client_ca_file = P("ca.pem")});
  ASSERT_TRUE(creds.ok()) << creds.status();
  EXPECT_NE(*creds, nullptr);
}

TEST_F(TlsFilesTest, BadServerOptionsNameTheFlagAndFile) {
  const std::string cert = P("server.pem"), key = P("server.key");
  struct Case {
    ServerTlsOptions tls;
    std::string message;
  };
  const Case cases[] = {
      {{.cert_file = cert}, "key_file (--tls_key) is not set but cert_file (--tls_cert) is"},
      {{.key_file = key}, "cert_file (--tls_cert) is not set but key_file (--tls_key) is"},
      {{.client_ca_file = P("ca.pem")}, "client_ca_file (--tls_client_ca) is set but"},
      {{.cert_file = cert, .key_file = P("missing.key")},
       "key_file (--tls_key) '" + P("missing.key") + "': no such file"},
      {{.cert_file = P("server.der"), .key_file = key},
       "cert_file (--tls_cert) '" + P("server.der") + "': is not PEM (no '-----BEGIN' line)"},
      {{.cert_file = P("empty.pem"), .key_file = key}, "'" + P("empty.pem") + "': is empty"},
      {{.cert_file = P(""), .key_file = key}, "is a directory"},
      {{.cert_file = "/dev/zero", .key_file = key}, "'/dev/zero': too large for a PEM file"},
      {{.cert_file = key, .key_file = cert},
       "cert_file (--tls_cert) '" + key + "': holds a private key, not a certificate"},
      {{.cert_file = cert, .key_file = P("ca.pem")},
       "key_file (--tls_key) '" + P("ca.pem") + "': holds a certificate, not a private key"},
      {{.cert_file = cert, .key_file = P("encrypted.key")}, "the private key is encrypted"},
      // What only OpenSSL can tell.
      {{.cert_file = cert, .key_file = P("client.key")},
       "key_file (--tls_key) '" + P("client.key") + "' is not the key of cert_file (--tls_cert) '" +
           cert + "'"},
      {{.cert_file = P("garbled.pem"), .key_file = key},
       "cert_file (--tls_cert) '" + P("garbled.pem") + "': certificate 1 of 1 does not parse"},
      {{.cert_file = cert, .key_file = P("garbled.key")},
       "key_file (--tls_key) '" + P("garbled.key") + "': the private key does not parse"},
      {{.cert_file = cert, .key_file = key, .client_ca_file = P("garbled.pem")},
       "client_ca_file (--tls_client_ca) '" + P("garbled.pem") + "': certificate 1 of 1"},
      {{.cert_file = cert, .key_file = key, .client_ca_file = P("server.der")},
       "client_ca_file (--tls_client_ca) '" + P("server.der") + "': is not PEM"},
      {{.cert_file = cert, .key_file = key, .client_ca_file = P("missing.pem")},
       "client_ca_file (--tls_client_ca) '" + P("missing.pem") + "': no such file"},
  };
  for (const Case& c : cases) {
    absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> creds = MakeServerCredentials(c.tls);
    EXPECT_EQ(creds.status().code(), absl::StatusCode::kInvalidArgument) << c.message;
    EXPECT_THAT(creds.status().message(), HasSubstr(c.message));
  }
}

TEST_F(TlsFilesTest, UnreadableFileIsNamed) {
  if (::geteuid() == 0) GTEST_SKIP() << "root reads any file";
  const std::string path = P("unreadable.key");
  testing::WriteFile(path, testing::ReadFile(P("server.key")));
  ASSERT_EQ(::chmod(path.c_str(), 0), 0);
  absl::StatusOr<std::shared_ptr<grpc::ServerCredentials>> creds =
      MakeServerCredentials({.cert_file = P("server.pem"), .key_file = path});
  EXPECT_THAT(creds.status().message(),
              HasSubstr("key_file (--tls_key) '" + path + "': permission denied"));
}

// The files are checked before the models load: a bad one fails at once, naming itself.
TEST_F(TlsFilesTest, PolicyServerStartFailsOnABadFileFirst) {
  server::ServerOptions options =
      TinyServer({.cert_file = P("server.pem"), .key_file = P("missing.key")});
  options.weights = {P("no-such-model.bin")};
  absl::StatusOr<std::unique_ptr<server::PolicyServer>> server =
      server::PolicyServer::Start(options);
  ASSERT_FALSE(server.ok());
  EXPECT_THAT(server.status().message(), HasSubstr("--tls_key"));
  EXPECT_THAT(server.status().message(), HasSubstr("missing.key"));
}

TEST_F(TlsFilesTest, GoodClientOptionsMakeCredentials) {
  EXPECT_FALSE(ClientTlsOptions().enabled());
  EXPECT_TRUE(ClientTlsOptions{.server_name = "policy.internal"}.enabled());
  for (const ClientTlsOptions& tls :
       {ClientTlsOptions(), ClientTlsOptions{.ca_file = P("ca.pem")},
        ClientTlsOptions{.server_name = "localhost"},
        ClientTlsOptions{
            .ca_file = P("ca.pem"), .cert_file = P("client.pem"), .key_file = P("client.key")}}) {
    absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> creds = MakeChannelCredentials(tls);
    ASSERT_TRUE(creds.ok()) << creds.status();
    EXPECT_NE(*creds, nullptr);
  }
}

TEST_F(TlsFilesTest, BadClientOptionsNameTheFlagAndFile) {
  struct Case {
    ClientTlsOptions tls;
    std::string message;
  };
  const Case cases[] = {
      {{.ca_file = P("ca.pem"), .cert_file = P("client.pem")},
       "key_file (--tls_key) is not set but cert_file (--tls_cert) is"},
      {{.key_file = P("client.key")},
       "cert_file (--tls_cert) is not set but key_file (--tls_key) is"},
      {{.ca_file = P("missing.pem")},
       "ca_file (--tls_ca) '" + P("missing.pem") + "': no such file"},
      {{.ca_file = P("server.der")}, "ca_file (--tls_ca) '" + P("server.der") + "': is not PEM"},
      {{.ca_file = P("ca.pem"), .cert_file = P("client.pem"), .key_file = P("missing.key")},
       "key_file (--tls_key) '" + P("missing.key") + "': no such file"},
      {{.ca_file = P("ca.pem"), .cert_file = P("client.key"), .key_file = P("client.pem")},
       "cert_file (--tls_cert) '" + P("client.key") + "': holds a private key"},
      {{.cert_file = P("client.pem"), .key_file = P("encrypted.key")},
       "the private key is encrypted"},
  };
  for (const Case& c : cases) {
    absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> creds = MakeChannelCredentials(c.tls);
    EXPECT_EQ(creds.status().code(), absl::StatusCode::kInvalidArgument) << c.message;
    EXPECT_THAT(creds.status().message(), HasSubstr(c.message));
    absl::StatusOr<std::shared_ptr<grpc::Channel>> channel = MakeChannel("localhost:1", c.tls);
    EXPECT_EQ(channel.status(), creds.status());
  }
}

// The override is GRPC_SSL_TARGET_NAME_OVERRIDE_ARG, set only when there is a name.
TEST_F(TlsFilesTest, ServerNameBecomesTheTargetNameOverride) {
  auto override_of = [](const grpc::ChannelArguments& args) -> std::string {
    const grpc_channel_args c = args.c_channel_args();
    for (size_t i = 0; i < c.num_args; ++i) {
      if (std::string(c.args[i].key) == GRPC_SSL_TARGET_NAME_OVERRIDE_ARG) {
        return c.args[i].value.string;
      }
    }
    return "(unset)";
  };
  grpc::ChannelArguments args;
  client::ApplyTlsChannelArguments({.ca_file = P("ca.pem")}, &args);
  EXPECT_EQ(override_of(args), "(unset)");
  client::ApplyTlsChannelArguments({.ca_file = P("ca.pem"), .server_name = "policy.internal"},
                                   &args);
  EXPECT_EQ(override_of(args), "policy.internal");
}

}  // namespace
}  // namespace diffclone
