// The metrics endpoint: GET /metrics serves a prometheus-cpp registry in the Prometheus text
// format over plain HTTP (cpp-httplib), on its own threads, so a scrape never touches the gRPC
// threads.
//
// Not prometheus-cpp's own Exposer (prometheus-pull): its civetweb runs each request on a
// thread of a fixed 100 KiB stack, from which glibc also carves every loaded library's static
// TLS. In the server that is OpenCV's OpenBLAS (60 KiB), and a scrape overflowed the rest and
// crashed the server. httplib's threads have the default 8 MiB stack.
#ifndef DIFFCLONE_SERVER_METRICS_HTTP_H_
#define DIFFCLONE_SERVER_METRICS_HTTP_H_

#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "prometheus/registry.h"

namespace diffclone::server {

// Every series of `registry` in the Prometheus text format, as a scrape gets it (label names
// sorted).
std::string ExpositionText(const prometheus::Registry& registry);

// GET (and HEAD) /metrics only. A request with a body, whatever its method, is answered 413 at
// once, before any of the body is read, and its connection closed: a POST announcing a 100 GB
// body must not hold a serving thread. Each connection serves one request.
class MetricsHttpServer {
 public:
  // Listens on host:port (port 0: a free port, see port()) and serves until Stop() or
  // destruction. Fails (naming the address) when the port cannot be bound. The endpoint keeps
  // `registry` alive.
  static absl::StatusOr<std::unique_ptr<MetricsHttpServer>> Start(
      std::shared_ptr<prometheus::Registry> registry, const std::string& host, int port);
  ~MetricsHttpServer();

  int port() const;
  void Stop();  // Idempotent; returns when the listening thread has exited.

 private:
  struct Impl;
  explicit MetricsHttpServer(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_METRICS_HTTP_H_
