// ModelBatcher's step mode (server/batcher.h): iteration-level batching over denoising steps.
#include <algorithm>
#include <cmath>
#include <limits>
#include <utility>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"
#include "server/batcher.h"

namespace diffclone::server {
namespace {

// Milliseconds from now to `deadline` (infinite when there is none).
double BudgetMs(Clock::time_point deadline, Clock::time_point now) {
  if (deadline == Clock::time_point::max()) return std::numeric_limits<double>::infinity();
  return MsBetween(now, deadline);
}

int MinSteps(const InferenceRequest& r) {
  return r.min_inference_steps > 0 ? r.min_inference_steps : r.options.num_inference_steps;
}

// The fewest steps a running sample of `r` may still finish in: what its min_inference_steps
// leaves, at least one, at most what it has left (then it cannot be shortened).
int FewestStepsLeft(const InferenceRequest& r, const DenoisingSample& state) {
  return std::clamp(MinSteps(r) - state.steps_done(), 1, std::max(state.steps_left(), 1));
}

// A point `ms` milliseconds after (negative: before) `t`.
Clock::time_point After(Clock::time_point t, double ms) {
  return t + std::chrono::microseconds(static_cast<int64_t>(ms * 1e3));
}

}  // namespace

absl::Status ModelBatcher::RefuseIfLate(const InferenceRequest& request) const {
  if (batching_ != BatchingMode::kStep || request.deadline == Clock::time_point::max()) {
    return absl::OkStatus();
  }
  // Under mu_: the rows queued ahead of it (its priority or higher: they join first).
  int ahead = 0;
  for (const auto& queued : queue_) {
    if (queued->priority >= request.priority) ahead += queued->rows_left();
  }
  const int rows = std::min(options_.max_batch_size, planner_.running_rows() + ahead + 1);
  const StepPlanner::Plan plan = planner_.PlanSteps(
      request.options.num_inference_steps, MinSteps(request),
      BudgetMs(request.deadline, Clock::now()), rows, ahead, request.needs_image() ? 1 : 0);
  if (plan.on_time) return absl::OkStatus();
  model_metrics_.deadline_refusals->Increment();
  return absl::DeadlineExceededError(
      absl::StrCat("model '", model_name_, "' cannot answer within the request's deadline even at ",
                   MinSteps(request), " steps (min_inference_steps): with ", ahead,
                   " rows queued ahead of it, about ", static_cast<int>(plan.finish_ms),
                   " ms; refused before any compute"));
}

int ModelBatcher::ImagesAllowed(const std::vector<RunningRow>& running,
                                Clock::time_point finish_by) const {
  const double image_ms = StepPlanner::kMargin * planner_.EncodeMs(1);
  const double step_ms =
      StepPlanner::kMargin * planner_.PassMs(static_cast<int>(running.size()) + 1);
  if (image_ms <= 0) return std::numeric_limits<int>::max();
  const Clock::time_point now = Clock::now();
  double slack = std::numeric_limits<double>::infinity();
  for (const RunningRow& row : running) {
    const InferenceRequest& r = *row.request;
    const int fewest = FewestStepsLeft(r, row.state);
    // The queue's finish_by only binds rows that can be shortened for it.
    const bool shortenable = fewest < row.state.steps_left();
    const double budget_ms =
        BudgetMs(shortenable ? std::min(r.deadline, finish_by) : r.deadline, now);
    if (!std::isfinite(budget_ms)) continue;
    slack = std::min(slack, budget_ms - fewest * step_ms);
  }
  return std::max(0, StepPlanner::StepsThatFit(slack, image_ms));
}

Clock::time_point ModelBatcher::SetFinish(const std::vector<RunningRow>& running) const {
  int longest = 0;
  for (const RunningRow& row : running) longest = std::max(longest, row.state.steps_left());
  return After(Clock::now(),
               StepPlanner::kMargin * longest * planner_.PassMs(static_cast<int>(running.size())));
}

Clock::time_point ModelBatcher::FinishByForQueue() const {
  const Clock::time_point now = Clock::now();
  Clock::time_point finish_by = Clock::time_point::max();
  int rows = 0, images = 0;
  for (const auto& queued : queue_) {
    const InferenceRequest& r = *queued;
    if (r.cancelled.load()) continue;
    rows += r.rows_left();
    images += r.needs_image();
    if (rows > options_.max_batch_size) break;  // The set after next.
    if (r.deadline == Clock::time_point::max()) continue;
    const double own_ms =
        StepPlanner::kMargin * (planner_.EncodeMs(images) + MinSteps(r) * planner_.PassMs(rows));
    // Done within kQueueHeadroom of its budget; where that is past already, by its deadline;
    // where even that is, the set is not cut for it (it will be refused as it is planned).
    Clock::time_point by =
        After(r.arrival + std::chrono::duration_cast<Clock::duration>((r.deadline - r.arrival) *
                                                                      StepPlanner::kQueueHeadroom),
              -own_ms);
    if (by < now) by = After(r.deadline, -own_ms);
    if (by >= now) finish_by = std::min(finish_by, by);
  }
  return finish_by;
}

bool ModelBatcher::MayJoin(const InferenceRequest& request, const std::vector<RunningRow>& running,
                           int rows_ahead, int images_ahead) const {
  if (running.empty() || request.next_sample > 0) return true;
  int longest = 0, top_priority = 0;
  for (const RunningRow& row : running) {
    longest = std::max(longest, row.state.steps_left());
    top_priority = std::max(top_priority, row.request->priority);
  }
  // It ends before the set would anyway: it only widens passes that run regardless (a short
  // request overtakes a long loop).
  if (request.options.num_inference_steps <= longest) return true;
  // It outranks every running row.
  if (request.priority > top_priority) return true;
  // Waiting for the set to finish would make it late.
  if (request.deadline != Clock::time_point::max()) {
    const int rows = static_cast<int>(running.size());
    const double step_ms = StepPlanner::kMargin * planner_.PassMs(rows);
    const double wait_ms = longest * step_ms;
    // The next set starts with the rows queued ahead of it, their images encoded with its own.
    const double own_ms = StepPlanner::kMargin *
                          (planner_.EncodeMs(images_ahead + request.needs_image()) +
                           MinSteps(request) * planner_.PassMs(rows_ahead + request.rows_left()));
    if (BudgetMs(request.deadline, Clock::now()) < wait_ms + own_ms) return true;
  }
  return false;
}

void ModelBatcher::StepLoop() {
  std::vector<RunningRow> running;
  while (true) {
    std::vector<Failure> failures;
    std::vector<Row> rows;
    std::vector<Row> early;  // Queued, not joining: to encode now (prepared, not started).
    int queued_rows = 0;     // Left in the queue after this iteration's take.
    Clock::time_point finish_by;
    {
      std::unique_lock<std::mutex> lock(mu_);
      // An idle executor waits for work (and for company, up to max_queue_delay); a busy one
      // takes what has queued since its last pass, without waiting.
      const int space = options_.max_batch_size - static_cast<int>(running.size());
      const Clock::time_point finish_by_before = FinishByForQueue();
      const int images_allowed = ImagesAllowed(running, finish_by_before);
      int images = 0;                        // To encode before this pass.
      int rows_ahead = 0, images_ahead = 0;  // Of the requests passed over so far.
      rows = TakeRows(lock, &failures, space, /*wait=*/running.empty(),
                      [&](const InferenceRequest& r) {
                        const bool join = MayJoin(r, running, rows_ahead, images_ahead) &&
                                          (!r.needs_image() || images < images_allowed);
                        if (join) {
                          images += r.needs_image();
                        } else {
                          rows_ahead += r.rows_left();
                          images_ahead += r.needs_image();
                        }
                        return join;
                      });
      if (stopping_ && running.empty() && rows.empty() && failures.empty()) return;
      for (const auto& r : queue_) queued_rows += r->rows_left();
      // Not otherwise: encoding ahead stalls the running rows for no one's deadline (with 64
      // open-loop clients and only the calls' 20 s deadlines, p50 211-319 against 167-251 ms).
      if (!running.empty() && finish_by_before < SetFinish(running)) {
        early = EncodeAhead(images_allowed - images);
      }
      finish_by = FinishByForQueue();
    }
    Fail(failures);
    if (!rows.empty() || !early.empty()) {
      Admit(std::move(rows), std::move(early), queued_rows, &running);
    }
    if (!running.empty()) RunPass(finish_by, &running);
  }
}

std::vector<ModelBatcher::Row> ModelBatcher::EncodeAhead(int images) const {
  std::vector<Row> early;
  int next_set_rows = 0;
  for (const auto& queued : queue_) {
    next_set_rows += queued->rows_left();
    if (images <= 0 || next_set_rows > options_.max_batch_size) break;
    // Not one partly taken (its rows are being prepared now), nor one without a deadline.
    if (queued->deadline == Clock::time_point::max() || queued->next_sample > 0 ||
        !queued->needs_image() || queued->cancelled.load()) {
      continue;
    }
    early.push_back({queued, 0});
    --images;
  }
  return early;
}

void ModelBatcher::Admit(std::vector<Row> rows, std::vector<Row> early, int queued_rows,
                         std::vector<RunningRow>* running) {
  const Clock::time_point taken = Clock::now();
  std::vector<Failure> failures;
  std::vector<Row> to_prepare = rows;  // One encoder batch for both.
  to_prepare.insert(to_prepare.end(), early.begin(), early.end());
  Prepare(to_prepare, &failures);
  Fail(failures);
  const Clock::time_point now = Clock::now();
  // Each request's first schedule (Replan revises it before every pass): the longest that its
  // deadline allows, with the set as full as the queue will make it.
  const int set_size = std::min(options_.max_batch_size,
                                static_cast<int>(running->size() + rows.size()) + queued_rows);
  for (const Row& row : rows) {
    InferenceRequest& r = *row.request;
    if (r.planned || r.cancelled.load() || !r.prepared) continue;
    r.planned = true;
    r.run_options = r.options;
    const StepPlanner::Plan plan =
        planner_.PlanSteps(r.options.num_inference_steps, MinSteps(r), BudgetMs(r.deadline, now),
                           set_size, /*wait_rows=*/0, /*images=*/0);
    if (!plan.on_time) {
      model_metrics_.deadline_refusals->Increment();
      Fail({{row.request,
             absl::DeadlineExceededError(absl::StrCat(
                 "model '", model_name_, "' cannot finish the request within its deadline even at ",
                 MinSteps(r), " steps (min_inference_steps): about ",
                 static_cast<int>(plan.finish_ms), " ms; no denoising was spent on it"))}});
      continue;
    }
    if (plan.steps < r.options.num_inference_steps) {
      r.run_options = ShortenedOptions(r.options, plan.steps);
      r.shortened = true;
      model_metrics_.shortened->Increment();
    }
  }
  std::erase_if(
      rows, [](const Row& row) { return row.request->cancelled.load() || !row.request->prepared; });
  if (rows.empty()) return;
  const int obs_size = policy_->observation_size();
  const int chunk = policy_->chunk_size();
  std::vector<float> observations(rows.size() * obs_size);
  std::vector<DenoiseOptions> options(rows.size());
  std::vector<SampleInputs> inputs(rows.size());
  for (size_t i = 0; i < rows.size(); ++i) {
    const InferenceRequest& r = *rows[i].request;
    std::copy(r.observation.begin(), r.observation.end(), observations.begin() + i * obs_size);
    options[i] = r.run_options;
    inputs[i].seed = r.seed + uint64_t(rows[i].sample);
    inputs[i].prefix = {r.prefix_actions, r.prefix_soft_rows};
    if (!r.initial_noise.empty()) {
      inputs[i].initial_noise =
          std::span<const float>(r.initial_noise).subspan(size_t(rows[i].sample) * chunk, chunk);
    }
  }
  absl::StatusOr<std::vector<DenoisingSample>> started =
      policy_->StartSamples(observations.data(), options, inputs);
  if (!started.ok()) {
    // Requests were validated against the model, so this is the server's fault.
    const absl::Status internal = absl::InternalError(
        absl::StrCat("starting the denoising failed: ", started.status().message()));
    for (const Row& row : rows) Fail({{row.request, internal}});
    return;
  }
  for (size_t i = 0; i < rows.size(); ++i) {
    running->push_back(RunningRow{.request = rows[i].request,
                                  .sample = rows[i].sample,
                                  .state = std::move((*started)[i]),
                                  .queue_ms = MsBetween(rows[i].request->arrival, taken),
                                  .denoise_start = now,
                                  .max_rows = 0});
  }
}

void ModelBatcher::Replan(int set_rows, Clock::time_point now, Clock::time_point finish_by,
                          std::vector<RunningRow>* running) {
  const double step_ms = StepPlanner::kMargin * planner_.PassMs(set_rows);
  if (step_ms <= 0) return;
  for (RunningRow& row : *running) {
    InferenceRequest& r = *row.request;
    const int left = row.state.steps_left();
    const int fewest = FewestStepsLeft(r, row.state);
    if (fewest >= left) continue;  // Its min_inference_steps leave no step to cut.
    const double budget_ms = BudgetMs(std::min(r.deadline, finish_by), now);
    const int steps = std::clamp(StepPlanner::StepsThatFit(budget_ms, step_ms), fewest, left);
    if (steps == left) continue;
    if (!row.state.Shorten(steps).ok()) continue;  // Within [1, left]: cannot fail.
    if (!r.shortened) model_metrics_.shortened->Increment();
    r.shortened = true;
  }
}

void ModelBatcher::RunPass(Clock::time_point finish_by, std::vector<RunningRow>* running) {
  // Rows of requests that were cancelled or failed leave; so do rows whose deadline passed (the
  // call is over: its chunk would reach nobody).
  const Clock::time_point start = Clock::now();
  std::erase_if(*running, [&](const RunningRow& row) {
    InferenceRequest& r = *row.request;
    if (r.cancelled.load()) return true;
    if (r.deadline <= start) {
      Fail({{row.request, absl::DeadlineExceededError(
                              "the deadline passed while the request was being denoised")}});
      return true;
    }
    return false;
  });
  if (running->empty()) {
    planner_.ObserveRunning(0, 0);
    return;
  }
  const int rows = static_cast<int>(running->size());
  Replan(rows, start, finish_by, running);
  std::vector<DenoisingSample*> states(rows);
  int steps_left = 0;
  for (int i = 0; i < rows; ++i) {
    RunningRow& row = (*running)[i];
    states[i] = &row.state;
    row.max_rows = std::max(row.max_rows, rows);
    steps_left += row.state.steps_left();
  }
  planner_.ObserveRunning(rows, steps_left);
  const Clock::time_point pass_start = Clock::now();
  const absl::Status status = policy_->Step(states);
  const Clock::time_point done = Clock::now();
  planner_.ObservePass(rows, MsBetween(pass_start, done));
  model_metrics_.pass_seconds->Observe(MsBetween(pass_start, done) / 1e3);
  model_metrics_.batch_size->Observe(rows);
  if (!status.ok()) {
    const absl::Status internal =
        absl::InternalError(absl::StrCat("denoising failed: ", status.message()));
    for (const RunningRow& row : *running) Fail({{row.request, internal}});
    running->clear();
    planner_.ObserveRunning(0, 0);
    return;
  }
  // Finished rows are answered now, in the set's order (a request's samples in theirs).
  const int action_dim = policy_->config().layout.action_dim;
  std::vector<float> actions(policy_->chunk_size());
  std::erase_if(*running, [&](const RunningRow& row) {
    if (!row.state.done()) return false;
    InferenceRequest& r = *row.request;
    if (r.cancelled.load()) return true;
    if (absl::Status s = policy_->FinishSample(row.state, actions.data()); !s.ok()) {
      Fail({{row.request, absl::InternalError(absl::StrCat("denoising failed: ", s.message()))}});
      return true;
    }
    // No robot is ever sent a NaN or an infinity: such a chunk fails its whole request.
    if (absl::Status finite = CheckFinite(actions, action_dim, model_name_, row.state.seed());
        !finite.ok()) {
      model_metrics_.nonfinite_chunks->Increment();
      Fail({{row.request, finite}});
      return true;
    }
    model_metrics_.samples->Increment();
    model_metrics_.queue_seconds->Observe(row.queue_ms / 1e3);
    model_metrics_.inference_steps->Observe(row.state.options().num_inference_steps);
    SampleResult result;
    result.sample_index = row.sample;
    result.seed = row.state.seed();
    result.options = row.state.options();
    result.actions = actions;
    result.batch_size = row.max_rows;
    result.queue_ms = row.queue_ms;
    result.decode_ms = r.decode_ms;
    result.encode_ms = r.encode_ms;
    result.denoise_ms = MsBetween(row.denoise_start, done);
    result.total_ms = MsBetween(r.arrival, Clock::now());
    model_metrics_.denoise_seconds->Observe(result.denoise_ms / 1e3);
    model_metrics_.request_seconds->Observe(result.total_ms / 1e3);
    r.NotifySample(result);
    return true;
  });
  int left = 0;
  for (const RunningRow& row : *running) left += row.state.steps_left();
  planner_.ObserveRunning(static_cast<int>(running->size()), left);
}

}  // namespace diffclone::server
