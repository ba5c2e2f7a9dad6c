#include "server/step_planner.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace diffclone::server {
namespace {

// Weight of the newest observation in the averages: about the last ten passes count.
constexpr double kNewest = 0.1;
void Average(double* average, double value) {
  *average = *average == 0 ? value : (1 - kNewest) * *average + kNewest * value;
}

}  // namespace

int StepPlanner::StepsThatFit(double budget_ms, double step_ms) {
  if (!(step_ms > 0)) return std::numeric_limits<int>::max();
  return static_cast<int>(std::clamp(std::floor(budget_ms / step_ms), -1.0, 1e9));
}

StepPlanner::StepPlanner(int max_rows)
    : max_rows_(std::max(max_rows, 1)), pass_ms_(max_rows_ + 1) {}

void StepPlanner::ObservePass(int rows, double ms) {
  if (rows < 1 || rows > max_rows_ || !(ms >= 0)) return;
  std::lock_guard<std::mutex> lock(mu_);
  Average(&pass_ms_[rows], ms);
}

void StepPlanner::ObserveEncode(int images, double ms) {
  if (images < 1 || !(ms >= 0)) return;
  std::lock_guard<std::mutex> lock(mu_);
  Average(&encode_ms_per_image_, ms / images);
}

void StepPlanner::ObserveRunning(int rows, int steps_left) {
  std::lock_guard<std::mutex> lock(mu_);
  running_rows_ = rows;
  if (rows > 0) Average(&steps_per_row_, double(steps_left) / rows);
}

int StepPlanner::running_rows() const {
  std::lock_guard<std::mutex> lock(mu_);
  return running_rows_;
}

double StepPlanner::PassMs(int rows) const {
  std::lock_guard<std::mutex> lock(mu_);
  rows = std::clamp(rows, 1, max_rows_);
  if (pass_ms_[rows] > 0) return pass_ms_[rows];
  int smaller = rows - 1, larger = rows + 1;
  while (smaller >= 1 && pass_ms_[smaller] == 0) --smaller;
  while (larger <= max_rows_ && pass_ms_[larger] == 0) ++larger;
  const bool below = smaller >= 1, above = larger <= max_rows_;
  if (below && above) {  // A pass costs a fixed part and a part per row: the line between.
    return pass_ms_[smaller] +
           (pass_ms_[larger] - pass_ms_[smaller]) * (rows - smaller) / (larger - smaller);
  }
  if (below) return pass_ms_[smaller] * rows / smaller;
  if (above) return pass_ms_[larger];
  return 0;
}

double StepPlanner::EncodeMs(int images) const {
  std::lock_guard<std::mutex> lock(mu_);
  return encode_ms_per_image_ * std::max(images, 0);
}

double StepPlanner::WaitPasses(int wait_rows) const {
  std::lock_guard<std::mutex> lock(mu_);
  const int free_rows = max_rows_ - running_rows_;
  if (wait_rows < free_rows) return 0;
  // A row stays about twice its average steps left (the set holds rows at every step), and
  // the full set of max_rows rows frees that many rows per that many passes.
  const double passes_per_row = std::max(2 * steps_per_row_, 1.0) / max_rows_;
  return (wait_rows - free_rows + 1) * passes_per_row;
}

StepPlanner::Plan StepPlanner::PlanSteps(int steps, int min_steps, double budget_ms, int rows,
                                         int wait_rows, int images) const {
  Plan plan{.on_time = true, .steps = steps, .finish_ms = 0};
  const double pass = PassMs(rows);
  if (!std::isfinite(budget_ms) || pass <= 0) return plan;
  const double fixed = kMargin * (WaitPasses(wait_rows) * pass + EncodeMs(images));
  const double per_step = kMargin * pass;
  // The most steps that fit, within [min_steps, steps].
  const int fit = StepsThatFit(budget_ms - fixed, per_step);
  plan.steps = std::clamp(fit, std::max(min_steps, 1), steps);
  plan.on_time = fit >= std::max(min_steps, 1);
  plan.finish_ms = fixed + plan.steps * per_step;
  return plan;
}

}  // namespace diffclone::server
