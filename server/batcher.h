// Dynamic batching for one model, after Triton's dynamic batcher and TF Serving's batch
// scheduler: requests queue; one executor thread takes the oldest, gathers queued requests
// with the same denoising settings until max_batch_size samples or until the oldest has waited
// max_queue_delay, then runs the decoder, the encoder and every denoising step on the whole
// batch at once. A request's samples may be split over consecutive batches.
#ifndef DIFFCLONE_SERVER_BATCHER_H_
#define DIFFCLONE_SERVER_BATCHER_H_

#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/status.h"
#include "common/image_limits.h"
#include "model/policy.h"
#include "server/inference_request.h"
#include "server/server_metrics.h"

namespace diffclone::server {

struct BatcherOptions {
  int max_batch_size = 16;  // Samples (rows) per batch.
  std::chrono::microseconds max_queue_delay{2000};
  int max_queue = 256;                                // Requests waiting; more are refused at once.
  int64_t max_image_pixels = kDefaultMaxImagePixels;  // RequestLimits' (the server copies it).
};

class ModelBatcher {
 public:
  // `policy` and `metrics` must outlive the batcher. Starts the executor thread.
  ModelBatcher(const Policy* policy, std::string model_name, const BatcherOptions& options,
               ServerMetrics* metrics);
  ~ModelBatcher();  // Stop().
  ModelBatcher(const ModelBatcher&) = delete;
  ModelBatcher& operator=(const ModelBatcher&) = delete;

  // Queues the request. RESOURCE_EXHAUSTED when max_queue requests wait already; UNAVAILABLE
  // after Stop(). On OK, the request's sink gets its results or one failure.
  absl::Status Submit(std::shared_ptr<InferenceRequest> request);
  // The call is ending with `status` (its client cancelled, or its deadline passed): a queued
  // request leaves the queue, and its sink gets `status`.
  void Cancel(const InferenceRequest* request, const absl::Status& status);

  // Runs every encoder batch shape and a denoising loop once, so the first requests do not
  // pay for oneDNN's kernel generation (seconds). Call before serving.
  absl::Status Warmup();

  // Fails what is still queued with UNAVAILABLE, finishes the running batch, joins.
  void Stop();

  int queue_depth() const;
  const std::string& model_name() const { return model_name_; }
  const BatcherOptions& options() const { return options_; }

 private:
  struct Row {
    std::shared_ptr<InferenceRequest> request;
    int sample;
  };
  struct Failure {
    std::shared_ptr<InferenceRequest> request;
    absl::Status status;
  };

  void ExecutorLoop();
  // Under mu_: takes the next batch's rows off the queue (expired and cancelled requests go to
  // `failures`). Empty when stopping.
  std::vector<Row> TakeBatch(std::unique_lock<std::mutex>& lock, std::vector<Failure>* failures);
  void RunBatch(std::vector<Row> rows);
  // Decodes and encodes the requests of `rows` not prepared yet; failed ones go to `failures`.
  void Prepare(const std::vector<Row>& rows, std::vector<Failure>* failures, double* encode_ms);
  // Marks each request abandoned and tells its sink.
  static void Fail(const std::vector<Failure>& failures);
  void UpdateQueueGauge();

  const Policy* policy_;
  const std::string model_name_;
  const BatcherOptions options_;
  ServerMetrics* metrics_;
  ServerMetrics::ModelMetrics model_metrics_;

  mutable std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::shared_ptr<InferenceRequest>> queue_;
  bool stopping_ = false;
  std::thread executor_;

  ResNetEncoder::Workspace encoder_workspace_;  // Executor thread only.
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_BATCHER_H_
