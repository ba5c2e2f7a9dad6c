// The policy server's metrics (docs/api.md, "Metrics"): one prometheus-cpp registry, its
// families, and the per-model children the batcher updates on every batch.
//
// Updating a child is lock-free in prometheus-cpp; looking one up (Family::Add) takes the
// family's mutex, so the batcher looks its model's children up once (ForModel) and keeps them.
// Children live as long as the registry.
#ifndef DIFFCLONE_SERVER_SERVER_METRICS_H_
#define DIFFCLONE_SERVER_SERVER_METRICS_H_

#include <memory>
#include <string>

#include "prometheus/counter.h"
#include "prometheus/family.h"
#include "prometheus/gauge.h"
#include "prometheus/histogram.h"
#include "prometheus/registry.h"

namespace diffclone::server {

class ServerMetrics {
 public:
  ServerMetrics();

  // Children of one model, looked up once.
  struct ModelMetrics {
    prometheus::Histogram* queue_seconds;
    prometheus::Histogram* decode_seconds;
    prometheus::Histogram* encode_seconds;
    prometheus::Histogram* denoise_seconds;
    prometheus::Histogram* request_seconds;  // Arrival to each chunk.
    prometheus::Histogram* batch_size;       // Request mode: per batch; step mode: per U-Net pass.
    // Step mode: one U-Net pass (and its scheduler steps) over the running set.
    prometheus::Histogram* pass_seconds;
    // The denoising steps each chunk was computed with (a deadline may shorten them).
    prometheus::Histogram* inference_steps;
    // Requests given fewer steps than they asked for to meet their deadline, and requests
    // refused at once because not even their min_inference_steps would.
    prometheus::Counter* shortened;
    prometheus::Counter* deadline_refusals;
    prometheus::Gauge* queue_depth;
    prometheus::Counter* samples;
    // Chunks the model computed with a NaN or an infinity, which no client was sent: each
    // failed its request with INTERNAL.
    prometheus::Counter* nonfinite_chunks;
  };
  ModelMetrics ForModel(const std::string& model);

  // A finished call: method (Act, Control, GetModelInfo, ListModels) and its status code name.
  void CountRequest(const std::string& method, const std::string& code);
  // A loaded model (diffclone_model_info{model,version,task,dtype} 1).
  void AddModel(const std::string& model, const std::string& version, const std::string& task,
                const std::string& dtype);
  void SetReady(bool ready) { ready_.Set(ready ? 1 : 0); }
  prometheus::Gauge& active_streams() { return active_streams_; }

  // What the metrics endpoint serves (it holds the registry weakly).
  std::shared_ptr<prometheus::Registry> registry() const { return registry_; }
  // Every series in the text exposition format, as a scrape gets it: label names sorted.
  std::string Render() const;

 private:
  const std::shared_ptr<prometheus::Registry> registry_;
  prometheus::Family<prometheus::Counter>& requests_;
  prometheus::Family<prometheus::Histogram>& queue_seconds_;
  prometheus::Family<prometheus::Histogram>& decode_seconds_;
  prometheus::Family<prometheus::Histogram>& encode_seconds_;
  prometheus::Family<prometheus::Histogram>& denoise_seconds_;
  prometheus::Family<prometheus::Histogram>& request_seconds_;
  prometheus::Family<prometheus::Histogram>& batch_size_;
  prometheus::Family<prometheus::Histogram>& pass_seconds_;
  prometheus::Family<prometheus::Histogram>& inference_steps_;
  prometheus::Family<prometheus::Counter>& shortened_;
  prometheus::Family<prometheus::Counter>& deadline_refusals_;
  prometheus::Family<prometheus::Gauge>& queue_depth_;
  prometheus::Family<prometheus::Counter>& samples_;
  prometheus::Family<prometheus::Counter>& nonfinite_chunks_;
  prometheus::Family<prometheus::Gauge>& model_info_;
  prometheus::Gauge& ready_;
  prometheus::Gauge& active_streams_;
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_SERVER_METRICS_H_
