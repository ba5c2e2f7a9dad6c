#include "server/metrics_http.h"

#include <httplib.h>
#include <sys/socket.h>

#include <atomic>
#include <chrono>
#include <mutex>
#include <thread>
#include <utility>

#include "absl/status/status.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "prometheus/text_serializer.h"

namespace diffclone::server {
namespace {

constexpr char kContentType[] = "text/plain; version=0.0.4; charset=utf-8";

// Scrapes are rare and small, and each connection serves one request (below), so a few
// threads serve several scrapers. httplib's default is at least 8.
constexpr size_t kServingThreads = 4;

std::string Address(const std::string& host, int port) {
  return absl::StrContains(host, ':') ? absl::StrCat("[", host, "]:", port)
                                      : absl::StrCat(host, ":", port);
}

}  // namespace

std::string ExpositionText(const prometheus::Registry& registry) {
  return prometheus::TextSerializer().Serialize(registry.Collect());
}

struct MetricsHttpServer::Impl {
  httplib::Server server;
  std::thread thread;
  std::atomic<bool> listen_returned{false};
  int port = 0;
  std::mutex stop_mu;
};

absl::StatusOr<std::unique_ptr<MetricsHttpServer>> MetricsHttpServer::Start(
    std::shared_ptr<prometheus::Registry> registry, const std::string& host, int port) {
  if (port < 0 || port > 65535) {
    return absl::InvalidArgumentError(absl::StrCat("metrics endpoint: bad port ", port));
  }
  auto impl = std::make_unique<Impl>();
  httplib::Server& server = impl->server;
  // httplib's default socket options set SO_REUSEPORT, with which a second server binds the
  // same port without error and the kernel splits scrapes between the two. SO_REUSEADDR alone
  // still allows a restart while old connections sit in TIME_WAIT.
  server.set_socket_options([](socket_t sock) {
    int yes = 1;
    setsockopt(sock, SOL_SOCKET, SO_REUSEADDR, &yes, sizeof(yes));
  });
  server.new_task_queue = [] { return new httplib::ThreadPool(kServingThreads); };
  // Scrapes are seconds apart: a connection per scrape costs nothing, and no thread waits on an
  // idle keep-alive connection.
  server.set_keep_alive_max_count(1);
  // Runs before httplib reads a body, which it otherwise does for every POST or PUT, whatever
  // the path, up to CPPHTTPLIB_PAYLOAD_MAX_LENGTH.
  server.set_pre_routing_handler([](const httplib::Request& request, httplib::Response& response) {
    const bool has_body = request.has_header("Transfer-Encoding") ||
                          request.get_header_value<uint64_t>("Content-Length") > 0;
    if (has_body) {
      response.status = 413;
      response.set_header("Connection", "close");
      response.set_content("the metrics endpoint takes no request body\n", "text/plain");
      return httplib::Server::HandlerResponse::Handled;
    }
    if (request.method != "GET" && request.method != "HEAD") {
      response.status = 405;
      response.set_header("Allow", "GET, HEAD");
      response.set_content("the metrics endpoint answers GET /metrics\n", "text/plain");
      return httplib::Server::HandlerResponse::Handled;
    }
    return httplib::Server::HandlerResponse::Unhandled;
  });
  server.Get("/metrics", [registry = std::move(registry)](const httplib::Request&,
                                                          httplib::Response& response) {
    response.set_content(ExpositionText(*registry), kContentType);
  });

  impl->port =
      port == 0 ? server.bind_to_any_port(host) : (server.bind_to_port(host, port) ? port : -1);
  if (impl->port < 0) {
    return absl::UnavailableError(
        absl::StrCat("metrics endpoint: cannot listen on ", Address(host, port)));
  }
  impl->thread = std::thread([impl = impl.get()] {
    impl->server.listen_after_bind();
    impl->listen_returned = true;
  });
  // The socket accepts connections from the bind on, but httplib's stop() does nothing until
  // listen_after_bind() has marked the server running: a Stop() before that would hang in join.
  while (!server.is_running() && !impl->listen_returned) {
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  if (impl->listen_returned) {
    impl->thread.join();
    return absl::UnavailableError(
        absl::StrCat("metrics endpoint: listening on ", Address(host, impl->port), " failed"));
  }
  return std::unique_ptr<MetricsHttpServer>(new MetricsHttpServer(std::move(impl)));
}

MetricsHttpServer::MetricsHttpServer(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

MetricsHttpServer::~MetricsHttpServer() { Stop(); }

int MetricsHttpServer::port() const { return impl_->port; }

void MetricsHttpServer::Stop() {
  std::lock_guard<std::mutex> lock(impl_->stop_mu);
  if (!impl_->thread.joinable()) return;
  impl_->server.stop();
  impl_->thread.join();
}

}  // namespace diffclone::server
