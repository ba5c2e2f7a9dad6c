#include "client/chunk_executor.h"

#include <algorithm>
#include <chrono>
#include <cmath>

#include "absl/strings/str_cat.h"

namespace diffclone::client {

namespace {

constexpr int kLatencyWindow = 8;    // Calls the adaptive ask-ahead looks back over.
constexpr int kInitialAskAhead = 2;  // Before any latency is known.
constexpr double kRateSlew = 0.05;   // Most the play rate changes per tick (min_rate).

bool Ready(const std::future<absl::StatusOr<ActionChunk>>& call, absl::Duration wait) {
  if (wait == absl::InfiniteDuration()) {
    call.wait();
    return true;
  }
  return call.wait_for(absl::ToChronoNanoseconds(std::max(wait, absl::ZeroDuration()))) ==
         std::future_status::ready;
}

}  // namespace

const char* TargetSourceName(TargetSource source) {
  switch (source) {
    case TargetSource::kChunk:
      return "chunk";
    case TargetSource::kBlend:
      return "blend";
    case TargetSource::kOverrun:
      return "overrun";
    case TargetSource::kNone:
      return "hold";
  }
  return "?";
}

absl::StatusOr<Continuation> ParseContinuation(absl::string_view name, absl::string_view flag) {
  if (name == "none") return Continuation::kNone;
  if (name == "blend") return Continuation::kBlend;
  if (name == "inpaint") return Continuation::kInpaint;
  return absl::InvalidArgumentError(
      absl::StrCat(flag, ": '", name, "' is not none, blend or inpaint"));
}

const char* ContinuationName(Continuation continuation) {
  switch (continuation) {
    case Continuation::kNone:
      return "none";
    case Continuation::kBlend:
      return "blend";
    case Continuation::kInpaint:
      return "inpaint";
  }
  return "?";
}

absl::StatusOr<Continuation> ResolveContinuation(absl::string_view name, bool model_supports_prefix,
                                                 absl::string_view flag) {
  if (name == "auto") return model_supports_prefix ? Continuation::kInpaint : Continuation::kNone;
  absl::StatusOr<Continuation> continuation = ParseContinuation(name, flag);
  if (continuation.ok() && *continuation == Continuation::kInpaint && !model_supports_prefix) {
    return absl::InvalidArgumentError(
        absl::StrCat(flag,
                     ": inpaint, but the model cannot continue a prefix (its ModelInfo has "
                     "no supports_prefix_actions); use blend or none"));
  }
  if (!continuation.ok()) {
    return absl::InvalidArgumentError(
        absl::StrCat(flag, ": '", name, "' is not auto, none, blend or inpaint"));
  }
  return continuation;
}

absl::StatusOr<ChunkExecutor> ChunkExecutor::Create(const ChunkExecutorOptions& options) {
  if (options.execute_steps < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("execute_steps: ", options.execute_steps, " is negative"));
  }
  if (options.ask_ahead_steps < -1) {
    return absl::InvalidArgumentError(absl::StrCat("ask_ahead_steps: ", options.ask_ahead_steps,
                                                   " is neither -1 (adaptive) nor >= 0"));
  }
  if (options.ask_ahead_steps == -1 && options.tick_period <= absl::ZeroDuration()) {
    return absl::InvalidArgumentError(
        "tick_period: the adaptive ask-ahead (ask_ahead_steps -1) needs the control period");
  }
  if (options.continuation == Continuation::kBlend && options.blend_steps < 1) {
    return absl::InvalidArgumentError(absl::StrCat(
        "blend_steps: ", options.blend_steps, " must be at least 1 to blend (continuation blend)"));
  }
  if (!(options.min_rate > 0) || options.min_rate > 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("min_rate: ", options.min_rate, " is not in (0, 1]"));
  }
  if (options.min_rate < 1 && options.ask_ahead_steps != -1) {
    return absl::InvalidArgumentError(
        absl::StrCat("min_rate: ", options.min_rate,
                     " slows the chunks for the measured latency, which needs ask_ahead_steps -1"));
  }
  if (options.soft_overlap_steps < -1) {
    return absl::InvalidArgumentError(absl::StrCat(
        "soft_overlap_steps: ", options.soft_overlap_steps, " is neither -1 (all rows) nor >= 0"));
  }
  return ChunkExecutor(options);
}

std::vector<double> ChunkExecutor::Chunk::At(double position) const {
  const double p = std::clamp(position, 0.0, double(horizon - 1));
  const int row = static_cast<int>(std::floor(p));
  const double f = p - row;
  std::vector<double> q(action_dim);
  for (int j = 0; j < action_dim; ++j) {
    q[j] = actions[row * action_dim + j];
    if (f > 0 && row + 1 < horizon) q[j] += f * (actions[(row + 1) * action_dim + j] - q[j]);
  }
  return q;
}

void ChunkExecutor::Reset() {
  if (pending_.valid()) (void)pending_.get();
  current_.reset();
  next_.reset();
  previous_.reset();
  next_chunk_id_ = 0;
  latencies_ms_.clear();
  clock_ = 0;
  rate_ = 1;
  clock_tick_ = 0;
  last_horizon_ = last_execute_ = 0;
}

double ChunkExecutor::WantedRate() const {
  // The last chunk received says how many rows the ask-ahead may have: with a latency longer
  // than the horizon no chunk becomes current at rate 1, and the rate must fall all the same.
  if (options_.min_rate >= 1 || options_.ask_ahead_steps != -1 || latencies_ms_.empty() ||
      last_horizon_ == 0) {
    return 1;
  }
  // The ticks the slowest recent call took, plus the tick that picks the answer up, against
  // the most the ask-ahead may be (AskAheadRows): at rate r the call covers r * ticks rows.
  const double worst = *std::max_element(latencies_ms_.begin(), latencies_ms_.end());
  const double ticks = std::ceil(worst / absl::ToDoubleMilliseconds(options_.tick_period)) + 1;
  const int cap = std::min(last_horizon_ - last_execute_, last_execute_ - 1);
  if (cap <= 0 || ticks <= cap) return 1;
  return std::max(options_.min_rate, cap / ticks);
}

double ChunkExecutor::AskAheadRows() const {
  double ahead = options_.ask_ahead_steps;
  if (ahead == -1) {
    ahead = kInitialAskAhead;
    if (!latencies_ms_.empty()) {
      // The slowest recent call, plus the tick in which the answer is picked up, in rows.
      const double worst = *std::max_element(latencies_ms_.begin(), latencies_ms_.end());
      ahead = rate_ * (std::ceil(worst / absl::ToDoubleMilliseconds(options_.tick_period)) + 1);
    }
  }
  if (current_.has_value()) {
    // The next chunk enters at about row `ahead` and needs its execute_steps after it, and
    // asking before the current chunk has started is pointless.
    ahead = std::min<double>(
        {ahead, double(current_->horizon - current_->execute), double(current_->execute - 1)});
  }
  return std::max(ahead, 0.0);
}

int ChunkExecutor::ask_ahead_steps() const {
  return static_cast<int>(std::ceil(AskAheadRows() - 1e-9));
}

bool ChunkExecutor::PlannedRowsLeft(double clock) const {
  return current_.has_value() && current_->Position(clock) < current_->execute_end;
}

int ChunkExecutor::PriorityFor(int64_t tick) const {
  if (!current_.has_value()) return 9;
  const double left = current_->execute_end - current_->Position(ClockAt(tick));
  if (left <= 0 || current_->execute <= 0) return 9;
  const double used = 1.0 - std::min(left / current_->execute, 1.0);
  return std::clamp(static_cast<int>(std::floor(8.0 * used + 0.5)), 0, 8);
}

int ChunkExecutor::BudgetMsFor(int64_t tick) const {
  const double period_ms = absl::ToDoubleMilliseconds(options_.tick_period);
  if (period_ms <= 0) return 0;
  const int execute = current_.has_value() ? current_->execute : options_.execute_steps;
  double ticks = std::max(execute, 1);
  if (current_.has_value()) {
    const double left = current_->execute_end - current_->Position(ClockAt(tick));
    ticks = std::max(ticks, left / std::max(rate_, 1e-3));
  }
  return static_cast<int>(std::ceil(ticks * period_ms));
}

ChunkExecutor::Prefix ChunkExecutor::PrefixFor(int64_t tick) const {
  Prefix prefix;
  if (options_.continuation != Continuation::kInpaint || !current_.has_value()) return prefix;
  const double from = current_->Position(ClockAt(tick));
  if (!current_->has(from)) return prefix;
  // The new chunk's row r is for chunk time now + r: the current chunk at from + r. Those
  // before its planned end are executed before the new chunk can take over.
  const int planned = std::max(static_cast<int>(std::ceil(current_->execute_end - from - 1e-9)), 0);
  const int left = static_cast<int>(std::ceil(current_->horizon - from - 1e-9));
  const int soft = options_.soft_overlap_steps == -1
                       ? left - planned
                       : std::min(options_.soft_overlap_steps, left - planned);
  prefix.rows = planned + std::max(soft, 0);
  prefix.soft_rows = std::max(soft, 0);
  prefix.actions.reserve(size_t(prefix.rows) * current_->action_dim);
  for (int r = 0; r < prefix.rows; ++r) {
    for (double q : current_->At(from + r)) prefix.actions.push_back(static_cast<float>(q));
  }
  return prefix;
}

bool ChunkExecutor::WantsObservation(int64_t tick) const {
  if (pending_.valid() || next_.has_value()) return false;
  if (!current_.has_value()) return true;
  return current_->execute_end - current_->Position(ClockAt(tick)) <= AskAheadRows() + 1e-9;
}

void ChunkExecutor::Submit(int64_t tick, std::future<absl::StatusOr<ActionChunk>> call) {
  pending_ = std::move(call);
  pending_clock_ = ClockAt(tick);
  pending_since_ = absl::Now();
}

bool ChunkExecutor::Receive(absl::StatusOr<ActionChunk> result, absl::Status* status) {
  if (!result.ok()) {
    *status = result.status();
    return false;
  }
  latencies_ms_.push_back(result->latency_ms);
  if (latencies_ms_.size() > kLatencyWindow) latencies_ms_.pop_front();
  Chunk chunk;
  chunk.id = next_chunk_id_++;
  chunk.clock0 = pending_clock_;
  chunk.horizon = result->horizon;
  chunk.action_dim = result->action_dim;
  chunk.execute = options_.execute_steps > 0 ? options_.execute_steps : result->execute_steps;
  chunk.actions = std::move(result->actions);
  last_horizon_ = chunk.horizon;
  last_execute_ = chunk.execute;
  next_ = std::move(chunk);
  *status = absl::OkStatus();
  return true;
}

void ChunkExecutor::SwitchToNext(double clock, int64_t tick) {
  Chunk chunk = *std::move(next_);
  next_.reset();
  const double entry = chunk.Position(clock);
  if (!chunk.has(entry)) return;  // So late that its whole horizon is in the past.
  // Its planned rows start at the row for this tick (the ones before were for ticks gone by).
  chunk.execute_end = std::min<double>(chunk.horizon, entry + chunk.execute);
  if (options_.continuation == Continuation::kBlend && current_.has_value()) {
    previous_ = std::move(current_);
    blend_start_ = tick;
  }
  current_ = std::move(chunk);
}

absl::StatusOr<TickTarget> ChunkExecutor::Tick(int64_t tick, absl::Duration wait) {
  clock_ = ClockAt(tick);
  clock_tick_ = tick;
  TickTarget out;
  auto collect = [&](absl::Duration how_long) {
    if (!pending_.valid() || !Ready(pending_, how_long)) return;
    const double waited_ms = absl::ToDoubleMilliseconds(absl::Now() - pending_since_);
    absl::StatusOr<ActionChunk> result = pending_.get();
    out.call_latency_ms = result.ok() ? result->latency_ms : waited_ms;
    Receive(std::move(result), &out.call_status);
  };
  collect(absl::ZeroDuration());
  if (!PlannedRowsLeft(clock_)) {
    if (!next_.has_value() && wait > absl::ZeroDuration()) {
      collect(wait);
      if (!out.call_status.ok()) return out.call_status;
    }
    if (next_.has_value()) SwitchToNext(clock_, tick);
  }
  // The ticks after this one play at the rate the latency calls for, changed gradually (by
  // kRateSlew per tick) so that the speed of the arm does not jump.
  const double wanted = WantedRate();
  rate_ += std::clamp(wanted - rate_, -kRateSlew, kRateSlew);
  if (!current_.has_value() || !current_->has(current_->Position(clock_))) return out;  // Hold.

  const double position = current_->Position(clock_);
  out.chunk = current_->id;
  out.row = static_cast<int>(std::floor(position));
  out.source = position < current_->execute_end ? TargetSource::kChunk : TargetSource::kOverrun;
  std::vector<double> q = current_->At(position);
  if (previous_.has_value()) {
    const int64_t into = tick - blend_start_;
    if (into >= 0 && into < options_.blend_steps) {
      // The old chunk's row for this tick (its last one if its horizon has run out).
      const std::vector<double> old = previous_->At(previous_->Position(clock_));
      const double w = static_cast<double>(into + 1) / (options_.blend_steps + 1);
      for (size_t j = 0; j < q.size() && j < old.size(); ++j) q[j] = (1 - w) * old[j] + w * q[j];
      out.source = TargetSource::kBlend;
    } else {
      previous_.reset();
    }
  }
  out.target = std::move(q);
  return out;
}

}  // namespace diffclone::client
