// Deadline-aware denoising for step-level batching (docs/architecture.md, "Deadlines"): what
// a U-Net pass over B rows and an encoder pass cost on this machine, measured while the server
// runs, and the schedule a request gets from them. Thread-safe: the executor observes, the
// gRPC threads plan (a request that cannot be on time is refused as it arrives).
#ifndef DIFFCLONE_SERVER_STEP_PLANNER_H_
#define DIFFCLONE_SERVER_STEP_PLANNER_H_

#include <mutex>
#include <vector>

namespace diffclone::server {

class StepPlanner {
 public:
  // Estimates are multiplied by this before they are held against a deadline: passes vary,
  // and a chunk that is late is no use to the robot while one with a step fewer is. The
  // batcher plans every row again before each pass, so an estimate that was short costs steps
  // later, not the deadline (docs/benchmarks.md: with 64 open-loop clients, 1.2 and 1.5 gave
  // the same 97.3-97.5% on time, measured before the queue could shorten the running set).
  static constexpr double kMargin = 1.2;
  // A request queued behind the running set is planned to be done within this share of its
  // budget (the set is shortened for it when it would not be): arrivals are bursty, and the
  // requests that arrive behind it need the rest. Measured with 64 open-loop clients at 250
  // ms (docs/benchmarks.md): on time 97% at 1 (planning each to its deadline), 99% at 0.7,
  // 99.5-100% at 0.6 (kept: fewer steps cut than 0.5, which was as good).
  static constexpr double kQueueHeadroom = 0.6;

  // floor(budget_ms / step_ms), the steps of step_ms each that fit in budget_ms, computed in
  // double and clamped before it becomes an int (a deadline weeks away fits more steps than an
  // int holds; any count above every schedule's length means the same). -1 when none fit.
  static int StepsThatFit(double budget_ms, double step_ms);

  // Estimates are made for passes of 1..max_rows rows.
  explicit StepPlanner(int max_rows);

  // A U-Net pass over `rows` rows took `ms`; an encoder pass over `images` images took `ms`
  // (the rows that join stall the set while they are encoded: a request's plan counts its own
  // encoding, and the batcher plans again before every pass for the others'); the running set
  // now holds `rows` rows with `steps_left` steps to go in all.
  void ObservePass(int rows, double ms);
  void ObserveEncode(int images, double ms);
  void ObserveRunning(int rows, int steps_left);

  int running_rows() const;

  // Estimated ms of one pass over `rows` rows: the average of the passes seen at that size,
  // else interpolated between the nearest sizes seen on either side (a pass costs a fixed part,
  // its weights' reading, and a part per row), else scaled from the nearest smaller one
  // (proportionally: an overestimate), else the nearest larger; 0 before any pass.
  double PassMs(int rows) const;
  // Estimated ms of encoding `images` more images (0 for none, or before any encoder pass).
  double EncodeMs(int images) const;

  struct Plan {
    bool on_time = true;   // False: late even at min_steps (refuse it).
    int steps = 0;         // What it gets: `steps`, or fewer, never below min_steps.
    double finish_ms = 0;  // When it is expected to be done, from now, at `steps`.
  };
  // A request asking for `steps` and accepting `min_steps` (<= steps), with `budget_ms` left,
  // joining a running set of `rows` rows (itself counted) after `wait_rows` rows ahead of it
  // have found room, with `images` images to encode first. Without a finite budget or before
  // any measurement: `steps`, on time.
  Plan PlanSteps(int steps, int min_steps, double budget_ms, int rows, int wait_rows,
                 int images) const;

 private:
  // The passes a request waits before it joins, with `wait_rows` rows ahead of it and a full
  // running set whose rows leave at its rate (max_rows / steps per row, per pass).
  double WaitPasses(int wait_rows) const;

  const int max_rows_;
  mutable std::mutex mu_;
  std::vector<double> pass_ms_;  // [rows]: exponentially weighted averages; 0: none seen.
  double encode_ms_per_image_ = 0;
  int running_rows_ = 0;
  double steps_per_row_ = 0;  // Average steps left per running row.
};

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_STEP_PLANNER_H_
