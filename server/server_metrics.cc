#include "server/server_metrics.h"

namespace diffclone::server {
namespace {

// 100 us .. ~26 s: loopback overhead at the bottom, a DDPM-100 batch of 64 at the top.
std::vector<double> LatencyBuckets() { return ExponentialBuckets(1e-4, 2.0, 19); }

std::vector<double> BatchBuckets() { return {1, 2, 4, 8, 16, 32, 64, 128, 256}; }

}  // namespace

ServerMetrics::ServerMetrics()
    : requests_(registry_.AddCounter("diffclone_requests_total",
                                     "Finished calls by method and gRPC status code.",
                                     {"method", "code"})),
      queue_seconds_(registry_.AddHistogram("diffclone_queue_seconds",
                                            "Time a request waited for its batch to start.",
                                            {"model"}, LatencyBuckets())),
      decode_seconds_(registry_.AddHistogram(
          "diffclone_decode_seconds", "Image decoding per request.", {"model"}, LatencyBuckets())),
      encode_seconds_(registry_.AddHistogram(
          "diffclone_encode_seconds", "The image encoder per batch.", {"model"}, LatencyBuckets())),
      denoise_seconds_(registry_.AddHistogram("diffclone_denoise_seconds",
                                              "The denoising loop per batch.", {"model"},
                                              LatencyBuckets())),
      request_seconds_(registry_.AddHistogram(
          "diffclone_request_seconds", "From a request's arrival to each of its action chunks.",
          {"model"}, LatencyBuckets())),
      batch_size_(registry_.AddHistogram("diffclone_batch_size", "Samples per executed batch.",
                                         {"model"}, BatchBuckets())),
      queue_depth_(
          registry_.AddGauge("diffclone_queue_depth", "Requests waiting for a batch.", {"model"})),
      samples_(
          registry_.AddCounter("diffclone_samples_total", "Action chunks computed.", {"model"})),
      model_info_(registry_.AddGauge("diffclone_model_info", "Loaded models (always 1).",
                                     {"model", "version", "task", "dtype"})),
      ready_(&registry_.AddGauge("diffclone_ready", "1 once every model is loaded and warmed up.")
                  .Get()),
      active_streams_(
          &registry_.AddGauge("diffclone_control_streams", "Open Control streams.").Get()) {}

ServerMetrics::ModelMetrics ServerMetrics::ForModel(const std::string& model) {
  return ModelMetrics{
      .queue_seconds = &queue_seconds_.WithLabels({model}),
      .decode_seconds = &decode_seconds_.WithLabels({model}),
      .encode_seconds = &encode_seconds_.WithLabels({model}),
      .denoise_seconds = &denoise_seconds_.WithLabels({model}),
      .request_seconds = &request_seconds_.WithLabels({model}),
      .batch_size = &batch_size_.WithLabels({model}),
      .queue_depth = &queue_depth_.WithLabels({model}),
      .samples = &samples_.WithLabels({model}),
  };
}

void ServerMetrics::CountRequest(const std::string& method, const std::string& code) {
  requests_.WithLabels({method, code}).Increment();
}

void ServerMetrics::AddModel(const std::string& model, const std::string& version,
                             const std::string& task, const std::string& dtype) {
  model_info_.WithLabels({model, version, task, dtype}).Set(1);
}

}  // namespace diffclone::server
