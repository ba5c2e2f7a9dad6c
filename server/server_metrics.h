// The policy server's metrics (docs/api.md, "Metrics"): one registry, its families, and the
// per-model children the batcher updates on every batch.
#ifndef DIFFCLONE_SERVER_SERVER_METRICS_H_
#define DIFFCLONE_SERVER_SERVER_METRICS_H_

#include <string>

#include "server/metrics.h"

namespace diffclone::server {

class ServerMetrics {
 public:
  ServerMetrics();

  // Children of one model, looked up once.
  struct ModelMetrics {
    Histogram* queue_seconds;
    Histogram* decode_seconds;
    Histogram* encode_seconds;
    Histogram* denoise_seconds;
    Histogram* request_seconds;  // Arrival to each chunk.
    Histogram* batch_size;
    Gauge* queue_depth;
    Counter* samples;
  };
  ModelMetrics ForModel(const std::string& model);

  // A finished call: method (Act, Control, GetModelInfo, ListModels) and its status code name.
  void CountRequest(const std::string& method, const std::string& code);
  // A loaded model (diffclone_model_info{model,version,task,dtype} 1).
  void AddModel(const std::string& model, const std::string& version, const std::string& task,
                const std::string& dtype);
  void SetReady(bool ready) { ready_->Set(ready ? 1 : 0); }
  Gauge& active_streams() { return *active_streams_; }

  const MetricsRegistry& registry() const { return registry_; }

 private:
  MetricsRegistry registry_;
  Family<Counter>& requests_;
  Family<Histogram>& queue_seconds_;
  Family<Histogram>& decode_seconds_;
  Family<Histogram>& encode_seconds_;
  Family<Histogram>& denoise_seconds_;
  Family<Histogram>& request_seconds_;
  Family<Histogram>& batch_size_;
  Family<Gauge>& queue_depth_;
  Family<Counter>& samples_;
  Family<Gauge>& model_info_;
  Gauge* ready_;
  Gauge* active_streams_;
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_SERVER_METRICS_H_
