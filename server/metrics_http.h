// The metrics endpoint: GET /metrics serves a MetricsRegistry in Prometheus text format over
// plain HTTP (cpp-httplib), on its own threads, so a scrape never touches the gRPC threads.
#ifndef DIFFCLONE_SERVER_METRICS_HTTP_H_
#define DIFFCLONE_SERVER_METRICS_HTTP_H_

#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "server/metrics.h"

namespace diffclone::server {

class MetricsHttpServer {
 public:
  // Listens on host:port (port 0: a free port, see port()) and serves until Stop() or
  // destruction. Fails (naming the address) when the port cannot be bound. `registry` must
  // outlive the server.
  static absl::StatusOr<std::unique_ptr<MetricsHttpServer>> Start(const MetricsRegistry* registry,
                                                                  const std::string& host,
                                                                  int port);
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
