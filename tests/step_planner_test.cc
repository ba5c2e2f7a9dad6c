// Deadline-aware denoising's estimates (server/step_planner.h), on made-up measurements.
#include "server/step_planner.h"

#include <cmath>
#include <limits>

#include <gtest/gtest.h>

namespace diffclone::server {
namespace {

constexpr double kNoBudget = std::numeric_limits<double>::infinity();

TEST(StepPlanner, PassEstimatesComeFromTheNearestSizeMeasured) {
  StepPlanner planner(16);
  EXPECT_EQ(planner.PassMs(4), 0);  // Nothing measured yet.
  planner.ObservePass(4, 10);
  EXPECT_DOUBLE_EQ(planner.PassMs(4), 10);
  EXPECT_DOUBLE_EQ(planner.PassMs(8), 20);  // Scaled from 4 rows: an overestimate.
  EXPECT_DOUBLE_EQ(planner.PassMs(2), 10);  // Only a larger size seen: its time.
  EXPECT_DOUBLE_EQ(planner.PassMs(100), planner.PassMs(16));  // Clamped to max_rows.
  // Averages that follow the machine: a slower pass moves the estimate a tenth of the way.
  planner.ObservePass(4, 20);
  EXPECT_NEAR(planner.PassMs(4), 11, 1e-9);
  planner.ObserveEncode(2, 30);
  EXPECT_DOUBLE_EQ(planner.EncodeMs(1), 15);
  EXPECT_DOUBLE_EQ(planner.EncodeMs(0), 0);
}

TEST(StepPlanner, ARequestGetsTheMostStepsItsBudgetAllows) {
  StepPlanner planner(16);
  planner.ObservePass(8, 10);  // 12 ms a step once the margin is added.
  // Without a budget, or before any measurement, nothing changes.
  EXPECT_EQ(planner.PlanSteps(10, 4, kNoBudget, 8, 0, 0).steps, 10);
  EXPECT_EQ(StepPlanner(16).PlanSteps(10, 4, 1, 8, 0, 0).steps, 10);
  // Room for all ten: 120 ms.
  StepPlanner::Plan plan = planner.PlanSteps(10, 4, 130, 8, 0, 0);
  EXPECT_TRUE(plan.on_time);
  EXPECT_EQ(plan.steps, 10);
  EXPECT_NEAR(plan.finish_ms, 120, 1e-9);
  // Room for six.
  plan = planner.PlanSteps(10, 4, 75, 8, 0, 0);
  EXPECT_TRUE(plan.on_time);
  EXPECT_EQ(plan.steps, 6);
  // Not even four: refused.
  plan = planner.PlanSteps(10, 4, 40, 8, 0, 0);
  EXPECT_FALSE(plan.on_time);
  EXPECT_EQ(plan.steps, 4);
  // An image to encode first costs its share of the budget.
  planner.ObserveEncode(1, 25);  // 30 ms with the margin.
  EXPECT_EQ(planner.PlanSteps(10, 4, 75, 8, 0, 1).steps, 4);
}

TEST(StepPlanner, RowsQueuedAheadCostTheirPasses) {
  StepPlanner planner(8);
  planner.ObservePass(8, 10);
  planner.ObserveRunning(8, 8 * 5);  // A full set, 5 steps left per row on average.
  // Room now: none; each row ahead must wait for one to leave. The set frees 8 rows per
  // 10 passes (twice the steps left), so 4 rows ahead (and itself) wait 5 * 10 / 8 passes.
  const StepPlanner::Plan alone = planner.PlanSteps(10, 1, 1000, 8, 0, 0);
  const StepPlanner::Plan behind = planner.PlanSteps(10, 1, 1000, 8, 4, 0);
  EXPECT_NEAR(alone.finish_ms, 1.2 * (1.25 + 10) * 10, 1e-9);
  EXPECT_NEAR(behind.finish_ms, 1.2 * (6.25 + 10) * 10, 1e-9);
  // With room in the set, no wait.
  planner.ObserveRunning(4, 4 * 5);
  EXPECT_NEAR(planner.PlanSteps(10, 1, 1000, 8, 2, 0).finish_ms, 1.2 * 10 * 10, 1e-9);
}

}  // namespace
}  // namespace diffclone::server
