#include "server/server_metrics.h"

#include <vector>

#include "server/metrics_http.h"

namespace diffclone::server {
namespace {

using prometheus::Counter;
using prometheus::Family;
using prometheus::Gauge;
using prometheus::Histogram;
using prometheus::Registry;

// 100 us .. ~26 s in factors of 2: loopback overhead at the bottom, a DDPM-100 batch of 64 at
// the top.
Histogram::BucketBoundaries LatencyBuckets() {
  Histogram::BucketBoundaries bounds;
  for (double bound = 1e-4; bounds.size() < 19; bound *= 2) bounds.push_back(bound);
  return bounds;
}

const Histogram::BucketBoundaries& BatchBuckets() {
  static const Histogram::BucketBoundaries kBounds = {1, 2, 4, 8, 16, 32, 64, 128, 256};
  return kBounds;
}

// Denoising steps: DDIM's usual counts up to DDPM's 100 (a model's num_train_timesteps).
const Histogram::BucketBoundaries& StepBuckets() {
  static const Histogram::BucketBoundaries kBounds = {1, 2, 4, 6, 8, 10, 16, 25, 50, 100};
  return kBounds;
}

Family<Counter>& AddCounter(Registry& registry, const char* name, const char* help) {
  return prometheus::BuildCounter().Name(name).Help(help).Register(registry);
}
Family<Gauge>& AddGauge(Registry& registry, const char* name, const char* help) {
  return prometheus::BuildGauge().Name(name).Help(help).Register(registry);
}
Family<Histogram>& AddHistogram(Registry& registry, const char* name, const char* help) {
  return prometheus::BuildHistogram().Name(name).Help(help).Register(registry);
}

}  // namespace

ServerMetrics::ServerMetrics()
    : registry_(std::make_shared<Registry>()),
      requests_(AddCounter(*registry_, "diffclone_requests_total",
                           "Finished calls by method and gRPC status code.")),
      queue_seconds_(AddHistogram(*registry_, "diffclone_queue_seconds",
                                  "Time a request waited for its batch to start.")),
      decode_seconds_(AddHistogram(*registry_, "diffclone_decode_seconds",
                                   "Image decoding, resizing and cropping per request.")),
      encode_seconds_(
          AddHistogram(*registry_, "diffclone_encode_seconds", "The image encoder per batch.")),
      denoise_seconds_(AddHistogram(
          *registry_, "diffclone_denoise_seconds",
          "The denoising loop per batch (step batching: per request, its own steps).")),
      request_seconds_(AddHistogram(*registry_, "diffclone_request_seconds",
                                    "From a request's arrival to each of its action chunks.")),
      batch_size_(AddHistogram(*registry_, "diffclone_batch_size",
                               "Samples per executed batch (step batching: rows per U-Net pass).")),
      pass_seconds_(AddHistogram(*registry_, "diffclone_unet_pass_seconds",
                                 "Step batching: one U-Net pass over the running rows.")),
      inference_steps_(AddHistogram(*registry_, "diffclone_inference_steps",
                                    "Denoising steps each chunk was computed with.")),
      shortened_(AddCounter(*registry_, "diffclone_shortened_requests_total",
                            "Requests given a shorter schedule to meet their deadline.")),
      deadline_refusals_(
          AddCounter(*registry_, "diffclone_deadline_refusals_total",
                     "Requests refused before compute: late even at min_inference_steps.")),
      queue_depth_(AddGauge(*registry_, "diffclone_queue_depth", "Requests waiting for a batch.")),
      samples_(AddCounter(*registry_, "diffclone_samples_total", "Action chunks computed.")),
      nonfinite_chunks_(AddCounter(*registry_, "diffclone_nonfinite_chunks_total",
                                   "Chunks with a NaN or infinity, failed instead of sent.")),
      model_info_(AddGauge(*registry_, "diffclone_model_info", "Loaded models (always 1).")),
      ready_(AddGauge(*registry_, "diffclone_ready", "1 once every model is loaded and warmed up.")
                 .Add({})),
      active_streams_(
          AddGauge(*registry_, "diffclone_control_streams", "Open Control streams.").Add({})) {}

ServerMetrics::ModelMetrics ServerMetrics::ForModel(const std::string& model) {
  const prometheus::Labels labels = {{"model", model}};
  return ModelMetrics{
      .queue_seconds = &queue_seconds_.Add(labels, LatencyBuckets()),
      .decode_seconds = &decode_seconds_.Add(labels, LatencyBuckets()),
      .encode_seconds = &encode_seconds_.Add(labels, LatencyBuckets()),
      .denoise_seconds = &denoise_seconds_.Add(labels, LatencyBuckets()),
      .request_seconds = &request_seconds_.Add(labels, LatencyBuckets()),
      .batch_size = &batch_size_.Add(labels, BatchBuckets()),
      .pass_seconds = &pass_seconds_.Add(labels, LatencyBuckets()),
      .inference_steps = &inference_steps_.Add(labels, StepBuckets()),
      .shortened = &shortened_.Add(labels),
      .deadline_refusals = &deadline_refusals_.Add(labels),
      .queue_depth = &queue_depth_.Add(labels),
      .samples = &samples_.Add(labels),
      .nonfinite_chunks = &nonfinite_chunks_.Add(labels),
  };
}

void ServerMetrics::CountRequest(const std::string& method, const std::string& code) {
  requests_.Add({{"method", method}, {"code", code}}).Increment();
}

void ServerMetrics::AddModel(const std::string& model, const std::string& version,
                             const std::string& task, const std::string& dtype) {
  model_info_.Add({{"model", model}, {"version", version}, {"task", task}, {"dtype", dtype}})
      .Set(1);
}

std::string ServerMetrics::Render() const { return ExpositionText(*registry_); }

}  // namespace diffclone::server
