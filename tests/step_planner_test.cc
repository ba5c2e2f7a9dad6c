// Deadline-aware denoising's estimates (server/step_planner.h), on made-up measurements.
#include "server/step_planner.h"

#include <cmath>
#include <limits>

#include <gtest/gtest.h>

namespace diffclone::server {
namespace {

constexpr double kNoBudget = std::numeric_limits<double>::infinity();

TEST(StepPlanner, PassEstimatesComeFromTheNearestSizesMeasured) {
  StepPlanner planner(16);
  EXPECT_EQ(planner.PassMs(4), 0);  // Nothing measured yet.
  planner.ObservePass(4, 10);
  EXPECT_DOUBLE_EQ(planner.PassMs(4), 10);
  EXPECT_DOUBLE_EQ(planner.PassMs(8), 20);  // Scaled from 4 rows: an overestimate.
  EXPECT_DOUBLE_EQ(planner.PassMs(2), 10);  // Only a larger size seen: its time.
  EXPECT_DOUBLE_EQ(planner.PassMs(100), planner.PassMs(16));  // Clamped to max_rows.
  // Sizes on both sides seen: on the line between (a fixed part and a part per row).
  planner.ObservePass(16, 34);
  EXPECT_DOUBLE_EQ(planner.PassMs(8), 18);
  EXPECT_DOUBLE_EQ(planner.PassMs(15), 32);
  EXPECT_DOUBLE_EQ(planner.PassMs(2), 10);
  // Averages that follow the machine: a slower pass moves the estimate a tenth of the way.
  planner.ObservePass(4, 20);
  EXPECT_NEAR(planner.PassMs(4), 11, 1e-9);
  planner.ObserveEncode(2, 30);
  EXPECT_DOUBLE_EQ(planner.EncodeMs(1), 15);
  EXPECT_DOUBLE_EQ(planner.EncodeMs(0), 0);
}

TEST(StepPlanner, ARequestGetsTheMostStepsItsBudgetAllows) {
  StepPlanner planner(16);
  planner.ObservePass(8, 10);
  const double step = StepPlanner::kMargin * 10;  // A step, margin included.
  // Without a budget, or before any measurement, nothing changes.
  EXPECT_EQ(planner.PlanSteps(10, 4, kNoBudget, 8, 0, 0).steps, 10);
  EXPECT_EQ(StepPlanner(16).PlanSteps(10, 4, 1, 8, 0, 0).steps, 10);
  // Room for all ten.
  StepPlanner::Plan plan = planner.PlanSteps(10, 4, 10.5 * step, 8, 0, 0);
  EXPECT_TRUE(plan.on_time);
  EXPECT_EQ(plan.steps, 10);
  EXPECT_NEAR(plan.finish_ms, 10 * step, 1e-9);
  // Room for six.
  plan = planner.PlanSteps(10, 4, 6.5 * step, 8, 0, 0);
  EXPECT_TRUE(plan.on_time);
  EXPECT_EQ(plan.steps, 6);
  // Not even four: refused.
  plan = planner.PlanSteps(10, 4, 3.5 * step, 8, 0, 0);
  EXPECT_FALSE(plan.on_time);
  EXPECT_EQ(plan.steps, 4);
  // An image to encode first costs its share of the budget: two steps' worth here.
  planner.ObserveEncode(1, 20);
  EXPECT_EQ(planner.PlanSteps(10, 4, 6.5 * step, 8, 0, 1).steps, 4);
}

TEST(StepPlanner, RowsQueuedAheadCostTheirPasses) {
  StepPlanner planner(8);
  planner.ObservePass(8, 10);
  planner.ObserveRunning(8, 8 * 5);  // A full set, 5 steps left per row on average.
  // No room now: each row ahead must wait for one to leave. The set frees 8 rows per 10
  // passes (twice the steps left), so the request itself waits 1.25 passes, and with 4 rows
  // ahead of it 5 * 1.25.
  const double m = StepPlanner::kMargin;
  EXPECT_NEAR(planner.PlanSteps(10, 1, 1000, 8, 0, 0).finish_ms, m * (1.25 + 10) * 10, 1e-9);
  EXPECT_NEAR(planner.PlanSteps(10, 1, 1000, 8, 4, 0).finish_ms, m * (6.25 + 10) * 10, 1e-9);
  // With room in the set, no wait.
  planner.ObserveRunning(4, 4 * 5);
  EXPECT_NEAR(planner.PlanSteps(10, 1, 1000, 8, 2, 0).finish_ms, m * 10 * 10, 1e-9);
}

}  // namespace
}  // namespace diffclone::server
