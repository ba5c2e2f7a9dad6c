// Dynamic batching for one model, after Triton's dynamic batcher and TF Serving's batch
// scheduler, in one of two modes (docs/architecture.md, "Batching"):
//  - step (the default): iteration-level batching, after Orca and vLLM. The executor keeps a
//    running set of rows (samples), each at its own denoising step of its own schedule. Before
//    every U-Net pass, rows that finished leave and are answered at once, and queued requests
//    join (after their encoder pass, itself batched), so a request never waits for another's
//    whole loop, and DDPM and DDIM rows of any step count share passes.
//  - request: the executor takes the oldest request, gathers queued requests with the same
//    denoising settings until max_batch_size samples or until the oldest has waited
//    max_queue_delay, then runs the decoder, the encoder and every denoising step on the whole
//    batch at once. The deterministic baselines (no steps) always batch so.
// In both, the queue is ordered by priority (strict between levels, first come first served
// within one), and a request's samples may be split over consecutive batches.
#ifndef DIFFCLONE_SERVER_BATCHER_H_
#define DIFFCLONE_SERVER_BATCHER_H_

#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <thread>
#include <vector>

#include "absl/functional/function_ref.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "common/image_limits.h"
#include "model/policy.h"
#include "server/inference_request.h"
#include "server/server_metrics.h"
#include "server/step_planner.h"

namespace diffclone::server {

enum class BatchingMode { kStep, kRequest };
// "step" | "request"; INVALID_ARGUMENT otherwise.
absl::StatusOr<BatchingMode> ParseBatchingMode(absl::string_view name);
const char* BatchingModeName(BatchingMode mode);

struct BatcherOptions {
  BatchingMode batching = BatchingMode::kStep;
  int max_batch_size = 16;  // Samples (rows) per batch; step mode: rows per U-Net pass.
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
  // Rows being denoised now: step mode's running set, request mode's running batch.
  int running_rows() const { return planner_.running_rows(); }
  const std::string& model_name() const { return model_name_; }
  const BatcherOptions& options() const { return options_; }
  // The mode it runs: options().batching, except kRequest for a model without steps.
  BatchingMode batching() const { return batching_; }

 private:
  struct Row {
    std::shared_ptr<InferenceRequest> request;
    int sample;
  };
  struct Failure {
    std::shared_ptr<InferenceRequest> request;
    absl::Status status;
  };
  // Step mode: a row of the running set.
  struct RunningRow {
    std::shared_ptr<InferenceRequest> request;
    int sample = 0;
    DenoisingSample state;
    double queue_ms = 0;              // Arrival to leaving the queue.
    Clock::time_point denoise_start;  // After its encoder pass.
    int max_rows = 0;                 // The most rows of any of its passes.
  };

  // Request mode.
  void RequestLoop();
  void RunBatch(std::vector<Row> rows);
  // Step mode (server/step_batching.cc).
  void StepLoop();
  // Whether a queued request joins the running set now rather than when it has finished.
  // Joining is processor sharing: every row's passes get wider, so for requests alike
  // (DDIM-10 after DDIM-10) first come first served in gangs has the lower latency (measured:
  // p50 146 against 202 ms at 18 rps, docs/benchmarks.md). A request joins when the set is
  // empty, when it would finish no later than the set's longest row (a short request overtakes
  // a long loop), when it outranks every running row, or when waiting for the set to finish
  // would make it miss its deadline at its min_inference_steps (after the set, in a next set
  // that starts with the `rows_ahead` rows queued ahead of it and not taken now, and their
  // `images_ahead` images to encode).
  bool MayJoin(const InferenceRequest& request, const std::vector<RunningRow>& running,
               int rows_ahead, int images_ahead) const;
  // How many images may be encoded before the next pass, after vLLM's chunked prefill:
  // encoding the rows that join stalls every running row, so no more than the running rows'
  // deadlines, and `finish_by` (FinishByForQueue), leave room for at their
  // min_inference_steps (unbounded for a set without either, or an empty one). Requests with
  // their embedding join regardless.
  int ImagesAllowed(const std::vector<RunningRow>& running, Clock::time_point finish_by) const;
  // Prepares `rows` (just taken off the queue, with `queued_rows` rows left behind them) and
  // `early` (still queued: encoded ahead of their set), plans each taken request's schedule
  // against its deadline, and starts their samples in `running`.
  void Admit(std::vector<Row> rows, std::vector<Row> early, int queued_rows,
             std::vector<RunningRow>* running);
  // Under mu_: the latest the running set may finish for the requests queued behind it (that
  // the next set will hold) to be done within kQueueHeadroom of their budgets at their
  // min_inference_steps, after the encoding of their images (by its deadline for one past
  // that already; none for one past even that); max() when none has a deadline. Priorities are
  // not weighed: a queued request may shorten rows of a higher one, within their minimums.
  Clock::time_point FinishByForQueue() const;
  // When the running set is expected to finish, its rows run as planned (their steps left).
  Clock::time_point SetFinish(const std::vector<RunningRow>& running) const;
  // Under mu_: up to `images` queued requests with deadlines, in queue order and within the
  // next set, whose images to encode now, ahead of their set (not ones partly taken: their
  // rows are being prepared already). The caller does so only while the queue presses the
  // running set (FinishByForQueue before SetFinish).
  std::vector<Row> EncodeAhead(int images) const;
  // Deadlines, planned again before every pass: the set's pace changes as rows join and leave
  // after a request's schedule was set, and requests queue behind it. A row whose steps left
  // would not fit before its deadline, or before `finish_by`, at the estimated pace of a pass
  // over `set_rows` rows finishes in as many as fit (DenoisingSample::Shorten), never in fewer
  // than its request's min_inference_steps allow (a request without one is never shortened).
  void Replan(int set_rows, Clock::time_point now, Clock::time_point finish_by,
              std::vector<RunningRow>* running);
  // Drops the rows of abandoned and late requests, plans the rest again (Replan, for
  // `finish_by`), runs one U-Net pass over them, and answers the rows that finished.
  void RunPass(Clock::time_point finish_by, std::vector<RunningRow>* running);

  // Step mode, under mu_, as `request` arrives: DEADLINE_EXCEEDED when the planner expects it
  // to be late even at its min_inference_steps; OK otherwise (and in request mode).
  absl::Status RefuseIfLate(const InferenceRequest& request) const;

  // Under mu_: takes up to `space` rows off the queue, in its order, after failing expired
  // requests into `failures` (cancelled ones just leave). With `wait`, first waits for a
  // request, then for the head's max_queue_delay or `space` rows to gather (in request mode,
  // of the head's settings, and only those are taken). Only requests `may_join` accepts are
  // taken. Empty when stopping.
  std::vector<Row> TakeRows(
      std::unique_lock<std::mutex>& lock, std::vector<Failure>* failures, int space, bool wait,
      absl::FunctionRef<bool(const InferenceRequest&)> may_join = [](const InferenceRequest&) {
        return true;
      });
  // Decodes and encodes the requests of `rows` not prepared yet (each once, wherever its rows
  // are), and tells the planner what the encoding took; failed ones go to `failures`.
  void Prepare(const std::vector<Row>& rows, std::vector<Failure>* failures);
  // Marks each request abandoned and tells its sink.
  static void Fail(const std::vector<Failure>& failures);
  // OK, or INTERNAL naming the first value of the chunk (row by row, action_dim per row) that
  // is not finite. A model whose weights are all finite (checked at load) can still overflow.
  static absl::Status CheckFinite(std::span<const float> chunk, int action_dim,
                                  const std::string& model, uint64_t seed);
  void UpdateQueueGauge();

  const Policy* policy_;
  const std::string model_name_;
  const BatcherOptions options_;
  const BatchingMode batching_;
  ServerMetrics* metrics_;
  ServerMetrics::ModelMetrics model_metrics_;
  StepPlanner planner_;  // Step mode's estimates (deadlines).

  mutable std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::shared_ptr<InferenceRequest>> queue_;
  bool stopping_ = false;
  std::thread executor_;

  ResNetEncoder::Workspace encoder_workspace_;  // Executor thread only.
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_BATCHER_H_
