#include "server/batcher.h"

#include <algorithm>
#include <bit>
#include <cmath>
#include <utility>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"
#include "model/preprocess.h"

namespace diffclone::server {
namespace {

// Encoder batches are cut into power-of-two pieces up to this size: oneDNN builds (and
// caches) kernels per batch shape at ~1 s each, so the warm-up can build every shape the
// batcher will ever use, and the encoder runs no faster per image beyond ~16.
constexpr int kMaxEncodeBatch = 16;

bool SameSettings(const DenoiseOptions& a, const DenoiseOptions& b) {
  return a.kind == b.kind && a.num_inference_steps == b.num_inference_steps &&
         (a.kind == SchedulerKind::kDdpm || a.eta == b.eta);
}

}  // namespace

absl::StatusOr<BatchingMode> ParseBatchingMode(absl::string_view name) {
  if (name == "step") return BatchingMode::kStep;
  if (name == "request") return BatchingMode::kRequest;
  return absl::InvalidArgumentError(
      absl::StrCat("batching: '", name, "' is not one of step, request"));
}

const char* BatchingModeName(BatchingMode mode) {
  return mode == BatchingMode::kStep ? "step" : "request";
}

ModelBatcher::ModelBatcher(const Policy* policy, std::string model_name,
                           const BatcherOptions& options, ServerMetrics* metrics)
    : policy_(policy),
      model_name_(std::move(model_name)),
      options_(options),
      batching_(policy->is_deterministic() ? BatchingMode::kRequest : options.batching),
      metrics_(metrics),
      model_metrics_(metrics->ForModel(model_name_)),
      planner_(options.max_batch_size) {
  executor_ = std::thread([this] {
    if (batching_ == BatchingMode::kStep) {
      StepLoop();
    } else {
      RequestLoop();
    }
  });
}

ModelBatcher::~ModelBatcher() { Stop(); }

absl::Status ModelBatcher::Submit(std::shared_ptr<InferenceRequest> request) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_) {
      return absl::UnavailableError(
          absl::StrCat("model '", model_name_, "' is shutting down; retry on another server"));
    }
    if (static_cast<int>(queue_.size()) >= options_.max_queue) {
      return absl::ResourceExhaustedError(
          absl::StrCat("model '", model_name_, "': the queue is full (", options_.max_queue,
                       " requests waiting, --max_queue); retry later"));
    }
    DC_RETURN_IF_ERROR(RefuseIfLate(*request));
    // Behind every request of its priority or a higher one: strict order between levels,
    // first come first served within one.
    auto at = std::find_if(queue_.begin(), queue_.end(), [&](const auto& queued) {
      return queued->priority < request->priority;
    });
    queue_.insert(at, std::move(request));
    UpdateQueueGauge();
  }
  cv_.notify_one();
  return absl::OkStatus();
}

void ModelBatcher::Cancel(const InferenceRequest* request, const absl::Status& status) {
  std::shared_ptr<InferenceRequest> removed;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = std::find_if(queue_.begin(), queue_.end(),
                           [&](const auto& queued) { return queued.get() == request; });
    if (it == queue_.end()) return;  // Running, or done: the batch discards it.
    removed = std::move(*it);
    queue_.erase(it);
    UpdateQueueGauge();
  }
  cv_.notify_one();  // The head may have changed.
  removed->NotifyFailure(status);
}

void ModelBatcher::Stop() {
  std::deque<std::shared_ptr<InferenceRequest>> left;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_ && !executor_.joinable()) return;
    stopping_ = true;
    left.swap(queue_);
    UpdateQueueGauge();
  }
  cv_.notify_all();
  for (const auto& request : left) {
    request->cancelled = true;  // Its samples in a running batch are dropped too.
    request->NotifyFailure(absl::UnavailableError(
        absl::StrCat("model '", model_name_, "' is shutting down; retry on another server")));
  }
  if (executor_.joinable()) executor_.join();
}

int ModelBatcher::queue_depth() const {
  std::lock_guard<std::mutex> lock(mu_);
  return static_cast<int>(queue_.size());
}

void ModelBatcher::UpdateQueueGauge() {
  model_metrics_.queue_depth->Set(static_cast<double>(queue_.size()));
}

absl::Status ModelBatcher::Warmup() {
  const LayoutConfig& layout = policy_->config().layout;
  if (policy_->has_encoder()) {
    // Any image size is fine: every one is resized and cropped to the same encoder input.
    RgbImage image{.width = 320, .height = 240, .data = std::vector<uint8_t>(320 * 240 * 3, 128)};
    const int largest = std::min(options_.max_batch_size, kMaxEncodeBatch);
    for (int b = 1; b <= largest; b *= 2) {
      std::vector<RgbImageView> views(b, RgbImageView(image));
      std::vector<float> embeddings(size_t(b) * layout.embedding_dim);
      DC_RETURN_IF_ERROR(policy_->Encode(views, embeddings.data(), &encoder_workspace_));
    }
    // Once more, its kernel built, for the planner's first estimate of an image's encoding.
    const RgbImageView one(image);
    std::vector<float> embedding(layout.embedding_dim);
    const Clock::time_point t0 = Clock::now();
    DC_RETURN_IF_ERROR(policy_->Encode({&one, 1}, embedding.data(), &encoder_workspace_));
    planner_.ObserveEncode(1, MsBetween(t0, Clock::now()));
  }
  // One whole default loop at batch 1, and one step at the largest batch for its buffers.
  // (Two steps at the largest batch, so that step mode's planner sees one pass past the
  // first touch of its buffers.)
  for (const auto& [batch, steps] : {std::pair{1, policy_->default_options().num_inference_steps},
                                     std::pair{options_.max_batch_size, 2}}) {
    DenoiseOptions options = policy_->default_options();
    options.num_inference_steps = steps;
    // Rows that differ, or a baseline would compute one of them only.
    const int obs_size = policy_->observation_size();
    std::vector<float> observations(size_t(batch) * obs_size);
    for (size_t i = 0; i < observations.size(); ++i) observations[i] = 1e-3f * float(i / obs_size);
    std::vector<float> actions(size_t(batch) * policy_->chunk_size());
    std::vector<SampleInputs> noise(batch);
    const Clock::time_point t0 = Clock::now();
    if (absl::Status s =
            policy_->Denoise(observations.data(), batch, options, noise, actions.data());
        !s.ok()) {
      return s;
    }
    if (steps > 0) planner_.ObservePass(batch, MsBetween(t0, Clock::now()) / steps);
  }
  return absl::OkStatus();
}

absl::Status ModelBatcher::CheckFinite(std::span<const float> chunk, int action_dim,
                                       const std::string& model, uint64_t seed) {
  for (size_t k = 0; k < chunk.size(); ++k) {
    if (!std::isfinite(chunk[k])) {
      return absl::InternalError(absl::StrCat(
          "model '", model, "' computed a non-finite action (", chunk[k], " at step ",
          k / action_dim, ", joint ", k % action_dim, ", seed ", seed,
          "): the chunk was not sent; the model's weights or this observation make it overflow"));
    }
  }
  return absl::OkStatus();
}

void ModelBatcher::Fail(const std::vector<Failure>& failures) {
  for (const Failure& f : failures) {
    f.request->cancelled = true;  // Its samples still queued or batched are dropped.
    f.request->NotifyFailure(f.status);
  }
}

void ModelBatcher::RequestLoop() {
  while (true) {
    std::vector<Failure> failures;
    std::vector<Row> rows;
    {
      std::unique_lock<std::mutex> lock(mu_);
      rows = TakeRows(lock, &failures, options_.max_batch_size, /*wait=*/true);
      if (rows.empty() && failures.empty() && stopping_) return;
    }
    Fail(failures);
    if (!rows.empty()) RunBatch(std::move(rows));
  }
}

std::vector<ModelBatcher::Row> ModelBatcher::TakeRows(
    std::unique_lock<std::mutex>& lock, std::vector<Failure>* failures, int space, bool wait,
    absl::FunctionRef<bool(const InferenceRequest&)> may_join) {
  // Request mode batches by settings; step mode's rows share passes whatever theirs are.
  const bool by_settings = batching_ == BatchingMode::kRequest;
  auto fits = [&](const InferenceRequest& r, const DenoiseOptions& settings) {
    return !by_settings || SameSettings(r.options, settings);
  };
  while (true) {
    if (wait) cv_.wait(lock, [&] { return stopping_ || !queue_.empty(); });
    if (stopping_) return {};
    // Expired requests leave before any compute is spent on them.
    const Clock::time_point now = Clock::now();
    Clock::time_point earliest_deadline = Clock::time_point::max();
    for (auto it = queue_.begin(); it != queue_.end();) {
      InferenceRequest& r = **it;
      earliest_deadline = std::min({earliest_deadline, r.deadline, r.start_by});
      if (r.cancelled.load()) {  // The rest of a request that failed in a batch.
        it = queue_.erase(it);
      } else if (r.deadline <= now || (r.start_by <= now && r.next_sample == 0)) {
        r.cancelled = true;
        failures->push_back(
            {std::move(*it),
             absl::DeadlineExceededError(
                 r.deadline <= now
                     ? "the deadline passed while the request was queued; no compute was "
                       "spent on it"
                     : "queue_timeout_ms passed while the request was queued; no compute was "
                       "spent on it")});
        it = queue_.erase(it);
      } else {
        ++it;
      }
    }
    UpdateQueueGauge();
    if (queue_.empty()) {
      if (!wait || !failures->empty()) return {};
      continue;
    }
    if (!wait) break;
    // The head (the oldest of the highest priority) sets the settings; it waits at most
    // max_queue_delay for company.
    const InferenceRequest& head = *queue_.front();
    int available = 0;
    for (const auto& r : queue_) {
      if (fits(*r, head.options)) available += r->num_samples - r->next_sample;
    }
    const Clock::time_point close = head.arrival + options_.max_queue_delay;
    if (available >= space || now >= close) break;
    // Wake for the batch to close, or for a queued request's deadline (to fail it on time).
    cv_.wait_until(lock, std::min(close, earliest_deadline));
  }
  std::vector<Row> rows;
  if (space <= 0) return rows;
  const DenoiseOptions settings = queue_.front()->options;
  for (auto it = queue_.begin(); it != queue_.end() && space > 0;) {
    InferenceRequest& r = **it;
    if (!fits(r, settings) || !may_join(r)) {
      ++it;
      continue;
    }
    const int take = std::min(space, r.num_samples - r.next_sample);
    for (int i = 0; i < take; ++i) rows.push_back({*it, r.next_sample + i});
    r.next_sample += take;
    space -= take;
    it = r.next_sample == r.num_samples ? queue_.erase(it) : std::next(it);
  }
  UpdateQueueGauge();
  return rows;
}

void ModelBatcher::Prepare(const std::vector<Row>& rows, std::vector<Failure>* failures) {
  const LayoutConfig& layout = policy_->config().layout;
  // The batch's requests that still need their observation, each once.
  std::vector<InferenceRequest*> pending;
  std::vector<std::shared_ptr<InferenceRequest>> owners;
  for (const Row& row : rows) {
    InferenceRequest* r = row.request.get();
    // Each once, wherever its rows are (a request can be both taken and encoded ahead).
    if (r->prepared || std::find(pending.begin(), pending.end(), r) != pending.end()) continue;
    pending.push_back(r);
    owners.push_back(row.request);
  }
  for (InferenceRequest* r : pending) {
    r->observation = r->joints;
    if (!r->embedding.empty()) {
      r->observation.insert(r->observation.end(), r->embedding.begin(), r->embedding.end());
      r->prepared = true;
    }
  }
  // The images to encode, each with its slot in the encoder's input.
  std::vector<size_t> to_encode;  // Indexes into pending.
  for (size_t i = 0; i < pending.size(); ++i) {
    if (!pending[i]->prepared) to_encode.push_back(i);
  }
  if (to_encode.empty()) return;
  // Decoding, resizing and cropping are per image and independent: one pass over the model's
  // threads, each image from its bytes to its encoder input (the decoded frame is dropped as
  // soon as it is resized).
  const int64_t per_image = policy_->encoder_input_size();
  std::vector<float> inputs(to_encode.size() * per_image);
  std::vector<absl::Status> errors(to_encode.size());
  (*policy_->parallel())(static_cast<int>(to_encode.size()), [&](int slot) {
    InferenceRequest* r = pending[to_encode[slot]];
    const Clock::time_point t0 = Clock::now();
    float* input = inputs.data() + slot * per_image;
    if (r->raw_width > 0) {
      errors[slot] =
          policy_->PreprocessImage(RgbImageView(reinterpret_cast<const uint8_t*>(r->image.data()),
                                                r->raw_width, r->raw_height),
                                   input);
    } else if (absl::StatusOr<RgbImage> image = DecodeImage(r->image, options_.max_image_pixels);
               image.ok()) {
      errors[slot] = policy_->PreprocessImage(RgbImageView(*image), input);
    } else {
      errors[slot] = image.status();
    }
    r->decode_ms = MsBetween(t0, Clock::now());
  });
  const Clock::time_point t0 = Clock::now();
  std::vector<float> embeddings(to_encode.size() * size_t(layout.embedding_dim));
  // Power-of-two pieces: the shapes the warm-up built. The slots of failed images hold zeros
  // and are encoded with the rest (cheaper than closing the gaps); their embeddings are unused.
  for (size_t first = 0; first < to_encode.size();) {
    const size_t piece =
        std::bit_floor(std::min<size_t>(to_encode.size() - first, kMaxEncodeBatch));
    if (absl::Status s = policy_->EncodeInputs(
            inputs.data() + first * per_image, static_cast<int>(piece),
            embeddings.data() + first * layout.embedding_dim, &encoder_workspace_);
        !s.ok()) {
      // Not the images' fault (they are preprocessed): the model's.
      for (size_t slot = first; slot < first + piece; ++slot) {
        if (errors[slot].ok()) {
          errors[slot] = absl::InternalError(absl::StrCat("the encoder failed: ", s.message()));
        }
      }
    }
    first += piece;
  }
  const double encode_ms = MsBetween(t0, Clock::now());
  model_metrics_.encode_seconds->Observe(encode_ms / 1e3);
  planner_.ObserveEncode(static_cast<int>(to_encode.size()), encode_ms);
  for (size_t slot = 0; slot < to_encode.size(); ++slot) {
    InferenceRequest* r = pending[to_encode[slot]];
    if (!errors[slot].ok()) {
      const absl::Status& e = errors[slot];
      failures->push_back(
          {owners[to_encode[slot]],
           e.code() == absl::StatusCode::kInternal
               ? e
               : absl::InvalidArgumentError(absl::StrCat("observation.image: ", e.message()))});
      continue;
    }
    model_metrics_.decode_seconds->Observe(r->decode_ms / 1e3);
    const float* e = embeddings.data() + slot * layout.embedding_dim;
    r->observation.insert(r->observation.end(), e, e + layout.embedding_dim);
    r->encode_ms = encode_ms;
    r->prepared = true;
    r->image.clear();  // Later batches of its samples need only the embedding.
    r->image.shrink_to_fit();
  }
}

void ModelBatcher::RunBatch(std::vector<Row> rows) {
  const Clock::time_point start = Clock::now();
  std::vector<Failure> failures;
  Prepare(rows, &failures);
  Fail(failures);
  // Requests that failed to prepare, were cancelled or ran out of time leave the batch.
  const Clock::time_point now = Clock::now();
  std::erase_if(rows, [&](const Row& row) {
    InferenceRequest& r = *row.request;
    if (r.cancelled.load() || !r.prepared) return true;
    if (r.deadline <= now) {
      Fail({{row.request,
             absl::DeadlineExceededError("the deadline passed before denoising started")}});
      return true;
    }
    return false;
  });
  if (rows.empty()) return;

  const int batch = static_cast<int>(rows.size());
  const int obs_size = policy_->observation_size();
  const int chunk = policy_->chunk_size();
  std::vector<float> observations(size_t(batch) * obs_size);
  std::vector<SampleInputs> noise(batch);
  for (int i = 0; i < batch; ++i) {
    const InferenceRequest& r = *rows[i].request;
    std::copy(r.observation.begin(), r.observation.end(), observations.begin() + i * obs_size);
    noise[i].seed = r.seed + uint64_t(rows[i].sample);
    noise[i].prefix = {r.prefix_actions, r.prefix_soft_rows};
    if (!r.initial_noise.empty()) {
      noise[i].initial_noise =
          std::span<const float>(r.initial_noise).subspan(size_t(rows[i].sample) * chunk, chunk);
    }
  }
  std::vector<float> actions(size_t(batch) * chunk);
  planner_.ObserveRunning(batch, batch * rows.front().request->options.num_inference_steps);
  const Clock::time_point t0 = Clock::now();
  // bc_mlp and vinn compute a request's samples (equal consecutive rows) once.
  const absl::Status status = policy_->Denoise(
      observations.data(), batch, rows.front().request->options, noise, actions.data());
  const Clock::time_point done = Clock::now();
  planner_.ObserveRunning(0, 0);
  const double denoise_ms = MsBetween(t0, done);
  model_metrics_.denoise_seconds->Observe(denoise_ms / 1e3);
  model_metrics_.batch_size->Observe(batch);
  if (!status.ok()) {
    // Requests were validated against the model, so this is the server's fault.
    const absl::Status internal =
        absl::InternalError(absl::StrCat("denoising failed: ", status.message()));
    for (int i = 0; i < batch; ++i) {
      if (i == 0 || rows[i].request != rows[i - 1].request) {
        Fail({{rows[i].request, internal}});
      }
    }
    return;
  }
  model_metrics_.samples->Increment(batch);
  for (int i = 0; i < batch; ++i) {
    InferenceRequest& r = *rows[i].request;
    if (i == 0 || rows[i].request != rows[i - 1].request) {
      model_metrics_.queue_seconds->Observe(MsBetween(r.arrival, start) / 1e3);
    }
    if (r.cancelled.load()) continue;
    const std::span<const float> chunk_actions =
        std::span<const float>(actions).subspan(size_t(i) * chunk, chunk);
    // No robot is ever sent a NaN or an infinity: such a chunk fails its whole request.
    if (absl::Status finite = CheckFinite(chunk_actions, policy_->config().layout.action_dim,
                                          model_name_, noise[i].seed);
        !finite.ok()) {
      model_metrics_.nonfinite_chunks->Increment();
      Fail({{rows[i].request, finite}});
      continue;
    }
    SampleResult result;
    result.sample_index = rows[i].sample;
    result.seed = noise[i].seed;
    result.options = r.options;
    result.actions = chunk_actions;
    result.batch_size = batch;
    result.queue_ms = MsBetween(r.arrival, start);
    result.decode_ms = r.decode_ms;
    result.encode_ms = r.encode_ms;
    result.denoise_ms = denoise_ms;
    result.total_ms = MsBetween(r.arrival, Clock::now());
    model_metrics_.request_seconds->Observe(result.total_ms / 1e3);
    model_metrics_.inference_steps->Observe(r.options.num_inference_steps);
    r.NotifySample(result);
  }
}

}  // namespace diffclone::server
