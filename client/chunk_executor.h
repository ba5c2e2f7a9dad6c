// ChunkExecutor: turns a stream of action chunks into one joint target per control tick, the
// receding-horizon way (docs/api.md "Executing chunks"). The simulation's closed loop and
// diffclone_robot share it.
//
// A chunk answers an observation taken at some tick t0; its row r is the target for tick
// t0 + r. The executor runs execute_steps rows of each chunk and then switches to the next
// one, entering it at the row for the current tick (rows for ticks already gone are skipped).
// To hide the server's latency it asks for the next chunk ask-ahead ticks before the current
// one's rows run out, so on time it arrives before it is needed. When it is late anyway:
//   - with a wait (the simulation, whose time stands still during the call) Tick blocks;
//   - without (a real robot) the executor keeps following the current chunk past
//     execute_steps, its own prediction for those ticks, and when the chunk's horizon is used
//     up it has no target: the caller holds the last one;
//   - with min_rate < 1, before that happens: when the measured latency is longer than a
//     chunk can hide, the executor plays the rows slower (interpolated, on a chunk clock that
//     advances by rate() per tick), so the next chunk comes before this one runs out.
// A new chunk is an independent sample and need not start where the old one is: how it takes
// over is the continuation (--continuation):
//   - kNone: it takes over at once;
//   - kBlend: its first blend_steps ticks are a linear blend from the old chunk's rows to the
//     new one's, which takes the step out of the switch but follows neither sample;
//   - kInpaint: the request carries the rows of the current chunk that the robot executes
//     while the new one is computed (PrefixFor, Observation::prefix_actions), and the server
//     samples a chunk whose first rows are those rows and whose later ones continue from them
//     (docs/api.md, "Continuing the motion"): no step at the switch, and no blend needed.
//
// Not thread-safe: one control loop drives it.
#ifndef DIFFCLONE_CLIENT_CHUNK_EXECUTOR_H_
#define DIFFCLONE_CLIENT_CHUNK_EXECUTOR_H_

#include <cstdint>
#include <deque>
#include <future>
#include <optional>
#include <span>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/time/time.h"
#include "client/policy_client.h"

namespace diffclone::client {

enum class Continuation { kNone, kBlend, kInpaint };
// "none", "blend", "inpaint"; INVALID_ARGUMENT naming `flag` otherwise.
absl::StatusOr<Continuation> ParseContinuation(absl::string_view name,
                                               absl::string_view flag = "continuation");
const char* ContinuationName(Continuation continuation);
// A --continuation flag against the served model: "auto" is inpaint where the model supports
// it (ModelInfo.supports_prefix_actions), else none; inpaint on a model that does not is an
// INVALID_ARGUMENT naming `flag`.
absl::StatusOr<Continuation> ResolveContinuation(absl::string_view name, bool model_supports_prefix,
                                                 absl::string_view flag = "continuation");

struct ChunkExecutorOptions {
  int execute_steps = 0;  // Rows run per chunk; 0: each chunk's own execute_steps.
  // Ticks before the current chunk's execute_steps run out at which the next call goes out.
  // -1: adapt to the measured latency (needs tick_period); 0: ask when they have run out.
  int ask_ahead_steps = 0;
  Continuation continuation = Continuation::kNone;
  int blend_steps = 4;  // kBlend: ticks over which a new chunk takes over from the old one.
  // kInpaint: rows of the current chunk past the ones executed during the call that the
  // request also carries, as a soft guide whose weight decays to zero (soft_overlap_steps);
  // -1: all the chunk's remaining rows.
  int soft_overlap_steps = -1;
  // The control period, for ask_ahead_steps = -1.
  absl::Duration tick_period = absl::ZeroDuration();
  // The slowest the executor may play a chunk, in rows per tick, when the latency is longer
  // than a chunk can hide (the adaptive ask-ahead wants more ticks than its cap, below). 1:
  // never slower; a late chunk then overruns and the arm holds. Below 1 (with ask_ahead_steps
  // -1) it slows down, rows interpolated, so that the next chunk arrives before this one's
  // rows run out, and speeds up again when the latency falls: the policy sees positions only,
  // so a slower arm is still on its plan, and fewer chunks per second ease a loaded server.
  double min_rate = 1.0;
};

// Where a tick's target came from.
enum class TargetSource {
  kChunk,    // A row of the current chunk within its execute_steps.
  kBlend,    // A blend of the old and the new chunk.
  kOverrun,  // A row past execute_steps: the next chunk was late.
  kNone,     // No row for this tick: hold.
};
const char* TargetSourceName(TargetSource source);

struct TickTarget {
  std::optional<std::vector<double>> target;  // Empty with kNone.
  TargetSource source = TargetSource::kNone;
  int64_t chunk = -1;  // Which chunk (counting from 0 since Reset), -1 with kNone.
  int row = -1;        // Its row for this tick.
  // A call that finished in this tick: its error (the executor drops the call and asks again
  // when next it wants a chunk), or OK.
  absl::Status call_status;
  std::optional<double> call_latency_ms;  // Set when a call finished in this tick.
};

class ChunkExecutor {
 public:
  // INVALID_ARGUMENT names the option that does not make sense.
  static absl::StatusOr<ChunkExecutor> Create(const ChunkExecutorOptions& options);

  // Forgets chunks and calls (a new episode). A call in flight is waited for and dropped.
  void Reset();

  // Whether the caller should send an observation taken at this tick: no call is in flight
  // and the current chunk has no more than ask-ahead rows of its execute_steps left (or there
  // is no chunk).
  bool WantsObservation(int64_t tick) const;
  // The call for the observation taken at `tick`.
  void Submit(int64_t tick, std::future<absl::StatusOr<ActionChunk>> call);

  // The target for `tick` (ticks increase; ticks may be skipped when the caller overran).
  // `wait` bounds how long to block for a call in flight when a chunk is due and none has
  // arrived; a call that fails is reported in call_status. With a wait, a failed call is an
  // error of Tick itself (there is nothing to wait for any more).
  absl::StatusOr<TickTarget> Tick(int64_t tick, absl::Duration wait = absl::ZeroDuration());

  // kInpaint: what an observation taken at `tick` carries for the server to continue (the
  // current chunk's rows from `tick` on: those still planned, which the robot executes before
  // the new chunk can take over, then soft_rows more). Empty without kInpaint or a current
  // chunk (the first call, after a hold).
  struct Prefix {
    std::vector<float> actions;  // rows x action_dim, row 0 for `tick`.
    int rows = 0;
    int soft_rows = 0;  // The last soft_rows of them are the soft guide.
  };
  Prefix PrefixFor(int64_t tick) const;
  // The queue priority for a call sent at `tick` (ActRequest.priority, docs/api.md "Deadlines
  // and priorities"): how close the robot is to running out of planned rows. 0 with all of a
  // chunk's execute_steps still ahead, rising to 8 as they run out, 9 when none are left (no
  // chunk yet, or holding): a server with more robots than it can serve at once answers the
  // robots about to stop first.
  int PriorityFor(int64_t tick) const;
  // The latency budget for a call sent at `tick` (ActRequest.latency_budget_ms), in ms: how
  // long the current chunk's planned rows last at the current play rate, and at least the
  // time one chunk's execute_steps take (a robot that is holding still wants a chunk soon, but
  // a refusal would only make it ask again). 0 without tick_period.
  int BudgetMsFor(int64_t tick) const;

  bool call_in_flight() const { return pending_.valid(); }
  int ask_ahead_steps() const;           // The one in use now, in rows (rounded up).
  double rate() const { return rate_; }  // Rows played per tick now (min_rate).
  int64_t chunks_received() const { return next_chunk_id_; }
  // The current chunk's rows as the server returned them (horizon x action_dim, row-major):
  // what a smoothness measure of the policy itself looks at. Empty before the first chunk.
  std::span<const float> current_actions() const {
    return current_.has_value() ? std::span<const float>(current_->actions)
                                : std::span<const float>();
  }
  const ChunkExecutorOptions& options() const { return options_; }

 private:
  // Chunks are played on the chunk clock: it advances by rate() per tick, so at rate 1 it is
  // the tick itself. A chunk's row r is for chunk time clock0 + r; between rows the target
  // is interpolated.
  struct Chunk {
    int64_t id = -1;
    double clock0 = 0;  // The chunk time of its observation.
    int horizon = 0, action_dim = 0;
    int execute = 0;         // Rows it runs for (the option, or its own execute_steps).
    double execute_end = 0;  // Positions below this are its planned ones: entry + execute,
                             // capped at the horizon.
    std::vector<float> actions;
    double Position(double clock) const { return clock - clock0; }
    bool has(double position) const { return position >= 0 && position < horizon; }
    std::vector<double> At(double position) const;  // Interpolated; clamped to the rows.
  };

  explicit ChunkExecutor(const ChunkExecutorOptions& options) : options_(options) {}
  // Takes a finished call's chunk as the next one; false (with `status`) when it failed.
  bool Receive(absl::StatusOr<ActionChunk> result, absl::Status* status);
  // The current chunk's execute_steps not used up at chunk time `clock`.
  bool PlannedRowsLeft(double clock) const;
  void SwitchToNext(double clock, int64_t tick);
  double ClockAt(int64_t tick) const { return clock_ + rate_ * double(tick - clock_tick_); }
  double AskAheadRows() const;  // In chunk rows; ask_ahead_steps() rounds it up.
  // The rate the measured latency calls for (min_rate); 1 when it can be hidden.
  double WantedRate() const;

  ChunkExecutorOptions options_;
  std::optional<Chunk> current_, next_, previous_;  // previous_: blending away from it.
  int64_t blend_start_ = 0;
  std::future<absl::StatusOr<ActionChunk>> pending_;
  double pending_clock_ = 0;     // The chunk time of the observation in flight.
  double clock_ = 0, rate_ = 1;  // The chunk time at tick clock_tick_, and the rate since.
  int64_t clock_tick_ = 0;
  int last_horizon_ = 0, last_execute_ = 0;  // Of the last chunk received (WantedRate).
  absl::Time pending_since_;
  int64_t next_chunk_id_ = 0;
  std::deque<double> latencies_ms_;  // The last calls', for the adaptive ask-ahead.
};

}  // namespace diffclone::client

#endif  // DIFFCLONE_CLIENT_CHUNK_EXECUTOR_H_
