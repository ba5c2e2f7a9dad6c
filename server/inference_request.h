// One validated request on its way through a model's batcher, and the sink its results go to.
// The gRPC handlers build these (proto_conversions.h); the batcher (batcher.h) computes them. No
// protobuf types here, so the batcher is testable and reusable without the service.
#ifndef DIFFCLONE_SERVER_INFERENCE_REQUEST_H_
#define DIFFCLONE_SERVER_INFERENCE_REQUEST_H_

#include <atomic>
#include <chrono>
#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "model/policy.h"

namespace diffclone::server {

using Clock = std::chrono::steady_clock;

inline double MsBetween(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double, std::milli>(b - a).count();
}

// One sample's chunk and how it was computed.
struct SampleResult {
  int sample_index = 0;
  uint64_t seed = 0;
  DenoiseOptions options;          // What it was computed with (a deadline may shorten it).
  std::span<const float> actions;  // horizon * action_dim; valid during the call only.
  int batch_size = 0;  // Rows in the batch that computed it (step mode: its largest pass).
  double queue_ms = 0, decode_ms = 0, encode_ms = 0, denoise_ms = 0, total_ms = 0;
};

// Where a request's results go. Called on the batcher's thread; implementations hand the data
// to gRPC without blocking. Samples arrive in increasing sample_index. A request gets all its
// samples or a failure, but a cancellation can race with a running batch, so a sink ignores
// whatever arrives after it has finished the call.
class ResultSink {
 public:
  virtual ~ResultSink() = default;
  virtual void OnSample(const SampleResult& result) = 0;
  virtual void OnFailure(const absl::Status& status) = 0;
};

struct InferenceRequest {
  // What to compute (validated against the model by the parser).
  DenoiseOptions options;
  std::vector<float> joints;     // joint_dim values.
  std::vector<float> embedding;  // embedding_dim values, or empty: encode `image`.
  std::string image;             // JPEG/PNG bytes, or raw RGB8 when raw_width > 0.
  int raw_width = 0, raw_height = 0;
  int num_samples = 1;
  uint64_t seed = 0;                 // Sample i uses seed + i.
  std::vector<float> initial_noise;  // Empty, or num_samples * chunk_size values.
  // Rows every sample begins with (ActionPrefix), checked against the model; empty: none.
  std::vector<float> prefix_actions;
  int prefix_soft_rows = 0;

  // Deadlines and priorities (ActRequest's fields of these names; docs/api.md).
  int min_inference_steps = 0;  // 0: options.num_inference_steps, never shortened.
  int priority = 0;             // Higher first.

  Clock::time_point arrival = Clock::now();
  // The earlier of the call's deadline and arrival + latency_budget_ms.
  Clock::time_point deadline = Clock::time_point::max();
  // arrival + queue_timeout_ms: the latest it may leave the queue.
  Clock::time_point start_by = Clock::time_point::max();
  // Weak: the call owns its request, and a call that gRPC has finished is gone; results
  // for it are dropped.
  std::weak_ptr<ResultSink> sink;
  void NotifyFailure(const absl::Status& status) const {
    if (std::shared_ptr<ResultSink> s = sink.lock()) s->OnFailure(status);
  }
  void NotifySample(const SampleResult& result) const {
    if (std::shared_ptr<ResultSink> s = sink.lock()) s->OnSample(result);
  }
  // The request is abandoned: the client cancelled (the call sets it, and ModelBatcher::Cancel
  // frees its queue slot), or the batcher failed it. Its samples still queued or in a running
  // batch are dropped. Sinks may still see one late OnSample or OnFailure racing with it.
  std::atomic<bool> cancelled{false};

  // The batcher's own state (its thread only, or under its mutex while queued). Step mode's
  // executor also prepares requests that are still queued (encoding ahead of their set):
  // prepared, observation, image and the timings are the executor's alone, whatever the
  // queue holds.
  int next_sample = 0;  // Samples handed to batches so far.
  // Step mode: what its samples run (options, or a shorter schedule that meets the deadline),
  // chosen when its first sample joins the running set.
  bool planned = false;
  DenoiseOptions run_options;
  bool shortened = false;          // Given fewer steps than asked, as planned or later.
  bool prepared = false;           // observation is built (the image decoded and encoded).
  std::vector<float> observation;  // joints, then the embedding: the model's input.
  double decode_ms = 0, encode_ms = 0;

  int rows_left() const { return num_samples - next_sample; }  // Samples not handed out yet.
  bool needs_image() const { return !prepared && embedding.empty(); }  // An encoder pass.
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_INFERENCE_REQUEST_H_
