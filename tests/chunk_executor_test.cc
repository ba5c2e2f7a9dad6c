// ChunkExecutor's receding horizon, tick by tick, with the calls' futures fulfilled by hand so
// that "late" and "on time" are exact rather than timing-dependent.
#include "client/chunk_executor.h"

#include <cmath>
#include <future>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

namespace diffclone::client {
namespace {

using ::testing::HasSubstr;

constexpr int kHorizon = 16, kDim = 2;

// A chunk whose row r holds (base + r, -(base + r)): which chunk and row a target came from
// can be read off its value.
ActionChunk MakeChunk(double base, double latency_ms = 5) {
  ActionChunk c;
  c.horizon = kHorizon;
  c.action_dim = kDim;
  c.execute_steps = 8;
  for (int r = 0; r < kHorizon; ++r) {
    c.actions.push_back(static_cast<float>(base + r));
    c.actions.push_back(static_cast<float>(-(base + r)));
  }
  c.latency_ms = latency_ms;
  return c;
}

struct Call {
  std::promise<absl::StatusOr<ActionChunk>> promise;
  std::future<absl::StatusOr<ActionChunk>> Future() { return promise.get_future(); }
};

ChunkExecutor Make(ChunkExecutorOptions options) {
  absl::StatusOr<ChunkExecutor> e = ChunkExecutor::Create(options);
  EXPECT_TRUE(e.ok()) << e.status();
  return *std::move(e);
}

double First(const TickTarget& t) { return (*t.target)[0]; }

TEST(ChunkExecutor, RunsExecuteStepsRowsThenEntersTheNextChunkAtTheCurrentTick) {
  ChunkExecutor e = Make({.execute_steps = 8, .ask_ahead_steps = 3});
  ASSERT_TRUE(e.WantsObservation(0));
  Call c0;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(100));
  Call c1;
  for (int tick = 0; tick < 8; ++tick) {
    if (tick == 5) {
      // Three rows of the eight left: ask now, so the answer is there at tick 8.
      ASSERT_TRUE(e.WantsObservation(tick));
      e.Submit(tick, c1.Future());
      c1.promise.set_value(MakeChunk(200));
    } else {
      EXPECT_FALSE(e.WantsObservation(tick)) << tick;
    }
    absl::StatusOr<TickTarget> t = e.Tick(tick);
    ASSERT_TRUE(t.ok());
    EXPECT_EQ(t->source, TargetSource::kChunk);
    EXPECT_EQ(First(*t), 100 + tick);
    EXPECT_EQ((*t->target)[1], -(100 + tick));
  }
  // Ticks 8..15 come from the chunk observed at tick 5, rows 3..10.
  for (int tick = 8; tick < 16; ++tick) {
    absl::StatusOr<TickTarget> t = e.Tick(tick);
    ASSERT_TRUE(t.ok());
    EXPECT_EQ(t->chunk, 1);
    EXPECT_EQ(t->row, tick - 5);
    EXPECT_EQ(First(*t), 200 + tick - 5);
  }
  EXPECT_EQ(e.chunks_received(), 2);
}

// The queue priority a call carries: how close the robot is to running out of planned rows.
TEST(ChunkExecutor, PriorityRisesAsThePlannedRowsRunOut) {
  ChunkExecutor e = Make({.execute_steps = 8, .ask_ahead_steps = 0});
  EXPECT_EQ(e.PriorityFor(0), 9);  // No chunk: the arm holds until one comes.
  Call c0;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(100));
  std::vector<int> priorities;
  for (int tick = 0; tick < 10; ++tick) {
    ASSERT_TRUE(e.Tick(tick).ok());
    priorities.push_back(e.PriorityFor(tick));
  }
  // At tick k the chunk's row k runs: 8 - k planned rows are left, 0 from tick 8 on.
  EXPECT_EQ(priorities, (std::vector<int>{0, 1, 2, 3, 4, 5, 6, 7, 9, 9}));
}

// The latency budget a call carries: how long the planned rows last, at least a chunk's worth.
TEST(ChunkExecutor, BudgetIsTheTimeThePlannedRowsLast) {
  EXPECT_EQ(Make({.execute_steps = 8}).BudgetMsFor(0), 0);  // No tick period: no budget.
  ChunkExecutor e = Make({.execute_steps = 8,
                          .ask_ahead_steps = -1,
                          .tick_period = absl::Milliseconds(10),
                          .min_rate = 0.5});
  EXPECT_EQ(e.BudgetMsFor(0), 80);  // No chunk yet: one chunk's execute_steps.
  Call c0;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(100));
  ASSERT_TRUE(e.Tick(0).ok());
  EXPECT_EQ(e.BudgetMsFor(0), 80);  // Eight planned rows at rate 1.
  for (int tick = 1; tick <= 6; ++tick) ASSERT_TRUE(e.Tick(tick).ok());
  EXPECT_EQ(e.BudgetMsFor(6), 80);  // Two rows left: still a chunk's worth at least.
}

TEST(ChunkExecutor, FollowsTheChunkPastExecuteStepsWhenTheNextIsLateThenHolds) {
  ChunkExecutor e = Make({.execute_steps = 8, .ask_ahead_steps = 0});
  Call c0, c1;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(0));
  for (int tick = 0; tick < 8; ++tick) ASSERT_EQ(e.Tick(tick)->source, TargetSource::kChunk);
  ASSERT_TRUE(e.WantsObservation(8));
  e.Submit(8, c1.Future());
  for (int tick = 8; tick < 16; ++tick) {
    absl::StatusOr<TickTarget> t = e.Tick(tick);
    EXPECT_EQ(t->source, TargetSource::kOverrun) << tick;
    EXPECT_EQ(First(*t), tick);  // The old chunk's own rows for those ticks.
  }
  absl::StatusOr<TickTarget> held = e.Tick(16);
  EXPECT_EQ(held->source, TargetSource::kNone);
  EXPECT_FALSE(held->target.has_value());
  EXPECT_FALSE(e.WantsObservation(17));  // The call is still out.
  // It arrives at tick 18: entered at row 10, the row for tick 18.
  c1.promise.set_value(MakeChunk(500));
  absl::StatusOr<TickTarget> t = e.Tick(18);
  EXPECT_EQ(t->source, TargetSource::kChunk);
  EXPECT_EQ(t->row, 10);
  EXPECT_EQ(First(*t), 510);
  ASSERT_TRUE(t->call_latency_ms.has_value());
  // It runs its execute_steps from row 10, capped by the horizon: rows 10..15.
  for (int tick = 19; tick < 24; ++tick) EXPECT_EQ(e.Tick(tick)->source, TargetSource::kChunk);
  EXPECT_EQ(e.Tick(24)->source, TargetSource::kNone);
}

TEST(ChunkExecutor, DropsAChunkWhoseWholeHorizonIsInThePast) {
  ChunkExecutor e = Make({.execute_steps = 8});
  Call c0;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(0));
  absl::StatusOr<TickTarget> t = e.Tick(40);  // The loop stalled for 40 ticks.
  EXPECT_EQ(t->source, TargetSource::kNone);
  EXPECT_EQ(e.chunks_received(), 1);
  EXPECT_TRUE(e.WantsObservation(41));
}

TEST(ChunkExecutor, WaitsForTheChunkWhenGivenAWait) {
  ChunkExecutor e = Make({.execute_steps = 8});
  Call c0;
  e.Submit(0, c0.Future());
  std::thread answer([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
    c0.promise.set_value(MakeChunk(7));
  });
  absl::StatusOr<TickTarget> t = e.Tick(0, absl::InfiniteDuration());
  answer.join();
  ASSERT_TRUE(t.ok());
  EXPECT_EQ(First(*t), 7);
}

TEST(ChunkExecutor, ReportsAFailedCallAndAsksAgain) {
  ChunkExecutor e = Make({.execute_steps = 8});
  Call c0;
  e.Submit(0, c0.Future());
  c0.promise.set_value(absl::UnavailableError("server gone"));
  absl::StatusOr<TickTarget> t = e.Tick(0);
  ASSERT_TRUE(t.ok());
  EXPECT_EQ(t->call_status.code(), absl::StatusCode::kUnavailable);
  EXPECT_EQ(t->source, TargetSource::kNone);
  EXPECT_TRUE(e.WantsObservation(1));

  // With a wait there is nothing left to wait for: the error is Tick's.
  Call c1;
  e.Submit(1, c1.Future());
  c1.promise.set_value(absl::UnavailableError("still gone"));
  absl::StatusOr<TickTarget> waited = e.Tick(1, absl::InfiniteDuration());
  EXPECT_EQ(waited.status().code(), absl::StatusCode::kUnavailable);
}

TEST(ChunkExecutor, BlendsLinearlyFromTheOldChunkToTheNew) {
  ChunkExecutor e = Make({.execute_steps = 8,
                          .ask_ahead_steps = 0,
                          .continuation = Continuation::kBlend,
                          .blend_steps = 3});
  Call c0, c1;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(0));
  for (int tick = 0; tick < 8; ++tick) (void)e.Tick(tick);
  e.Submit(8, c1.Future());
  c1.promise.set_value(MakeChunk(1000));
  // Weights 1/4, 2/4, 3/4 of the new chunk's row, then the new chunk alone.
  for (int i = 0; i < 3; ++i) {
    const int tick = 8 + i;
    absl::StatusOr<TickTarget> t = e.Tick(tick);
    EXPECT_EQ(t->source, TargetSource::kBlend);
    const double w = (i + 1) / 4.0;
    EXPECT_DOUBLE_EQ(First(*t), (1 - w) * tick + w * (1000 + i));
  }
  absl::StatusOr<TickTarget> t = e.Tick(11);
  EXPECT_EQ(t->source, TargetSource::kChunk);
  EXPECT_EQ(First(*t), 1003);
}

TEST(ChunkExecutor, AdaptsTheAskAheadToTheMeasuredLatency) {
  ChunkExecutor e =
      Make({.execute_steps = 8, .ask_ahead_steps = -1, .tick_period = absl::Milliseconds(10)});
  Call c0;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(0, /*latency_ms=*/35));
  (void)e.Tick(0);
  // 35 ms is 4 ticks, plus the tick that picks the answer up.
  EXPECT_EQ(e.ask_ahead_steps(), 5);
  EXPECT_FALSE(e.WantsObservation(2));
  EXPECT_TRUE(e.WantsObservation(3));
}

TEST(ChunkExecutor, RefusesOptionsThatMakeNoSense) {
  EXPECT_THAT(ChunkExecutor::Create({.execute_steps = -1}).status().message(),
              HasSubstr("execute_steps"));
  EXPECT_THAT(ChunkExecutor::Create({.ask_ahead_steps = -2}).status().message(),
              HasSubstr("ask_ahead_steps"));
  EXPECT_THAT(ChunkExecutor::Create({.ask_ahead_steps = -1}).status().message(),
              HasSubstr("tick_period"));
  EXPECT_THAT(ChunkExecutor::Create({.continuation = Continuation::kBlend, .blend_steps = 0})
                  .status()
                  .message(),
              HasSubstr("blend_steps"));
  EXPECT_THAT(ChunkExecutor::Create({.soft_overlap_steps = -2}).status().message(),
              HasSubstr("soft_overlap_steps"));
}

// Inpainting: the request carries the current chunk's rows that run while the call is out
// (the planned rows left at the tick of the observation), then the soft guide.
TEST(ChunkExecutor, PrefixIsTheCurrentChunksRowsThatRunDuringTheCall) {
  ChunkExecutor e = Make({.execute_steps = 8,
                          .ask_ahead_steps = 3,
                          .continuation = Continuation::kInpaint,
                          .soft_overlap_steps = 2});
  EXPECT_EQ(e.PrefixFor(0).rows, 0);  // No chunk yet: nothing to continue.
  Call c0;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(100));
  for (int tick = 0; tick < 5; ++tick) (void)e.Tick(tick);
  ASSERT_TRUE(e.WantsObservation(5));
  const ChunkExecutor::Prefix p = e.PrefixFor(5);
  // Rows 5, 6, 7 run before the switch at tick 8; rows 8 and 9 guide.
  EXPECT_EQ(p.rows, 5);
  EXPECT_EQ(p.soft_rows, 2);
  ASSERT_EQ(p.actions.size(), size_t{5 * kDim});
  for (int r = 0; r < 5; ++r) {
    EXPECT_EQ(p.actions[r * kDim], 105 + r);
    EXPECT_EQ(p.actions[r * kDim + 1], -(105 + r));
  }
  // All the chunk has left (-1), and none without inpainting.
  ChunkExecutor all = Make({.execute_steps = 8,
                            .ask_ahead_steps = 3,
                            .continuation = Continuation::kInpaint,
                            .soft_overlap_steps = -1});
  Call c1;
  all.Submit(0, c1.Future());
  c1.promise.set_value(MakeChunk(0));
  (void)all.Tick(0);
  EXPECT_EQ(all.PrefixFor(5).rows, kHorizon - 5);
  EXPECT_EQ(all.PrefixFor(5).soft_rows, kHorizon - 8);
  ChunkExecutor none = Make({.execute_steps = 8, .ask_ahead_steps = 3});
  Call c2;
  none.Submit(0, c2.Future());
  c2.promise.set_value(MakeChunk(0));
  (void)none.Tick(0);
  EXPECT_EQ(none.PrefixFor(5).rows, 0);
}

// A latency longer than a chunk can hide: with min_rate the executor plays the rows slower,
// interpolated, instead of running out and holding.
TEST(ChunkExecutor, PlaysSlowerWhenTheLatencyIsLongerThanAChunkCanHide) {
  ChunkExecutor e = Make({.execute_steps = 8,
                          .ask_ahead_steps = -1,
                          .tick_period = absl::Milliseconds(10),
                          .min_rate = 0.25});
  Call c0;
  e.Submit(0, c0.Future());
  c0.promise.set_value(MakeChunk(0, /*latency_ms=*/120));
  absl::StatusOr<TickTarget> t = e.Tick(0);
  EXPECT_EQ(First(*t), 0);
  // 120 ms is 12 ticks, 13 with the pick-up; the ask-ahead may be 7 rows at most (8 of 16 rows
  // executed): 7/13 rows per tick, reached by 0.05 a tick.
  double position = 0, rate = 1;
  for (int tick = 1; tick <= 12; ++tick) {
    rate = std::max(7.0 / 13, rate - 0.05);
    position += rate;
    t = e.Tick(tick);
    ASSERT_TRUE(t->target.has_value()) << tick;
    EXPECT_NEAR(First(*t), position, 1e-6) << tick;  // Row r holds r: the position itself.
    EXPECT_NEAR((*t->target)[1], -position, 1e-6);
  }
  EXPECT_NEAR(e.rate(), 7.0 / 13, 1e-12);
  // It asks when 7 rows (13 ticks at this rate) are left of the 8, not 7 ticks.
  EXPECT_EQ(e.ask_ahead_steps(), 7);
  EXPECT_TRUE(e.WantsObservation(12));
  // The prefix is on the chunk's clock: rows from the current position, interpolated.
  ChunkExecutor inpaint = Make({.execute_steps = 8,
                                .ask_ahead_steps = -1,
                                .continuation = Continuation::kInpaint,
                                .tick_period = absl::Milliseconds(10),
                                .min_rate = 0.25});
  Call c1;
  inpaint.Submit(0, c1.Future());
  c1.promise.set_value(MakeChunk(0, 120));
  for (int tick = 0; tick <= 12; ++tick) (void)inpaint.Tick(tick);
  const ChunkExecutor::Prefix p = inpaint.PrefixFor(13);
  const double at13 = position + 7.0 / 13;
  ASSERT_GT(p.rows, 0);
  EXPECT_EQ(p.rows - p.soft_rows, static_cast<int>(std::ceil(8 - at13)));
  EXPECT_NEAR(p.actions[0], at13, 1e-5);
  EXPECT_NEAR(p.actions[kDim], at13 + 1, 1e-5);

  EXPECT_THAT(ChunkExecutor::Create({.ask_ahead_steps = 2, .min_rate = 0.5}).status().message(),
              HasSubstr("min_rate"));
  EXPECT_THAT(ChunkExecutor::Create({.min_rate = 0}).status().message(), HasSubstr("min_rate"));
}

TEST(ChunkExecutor, ContinuationFlagsResolveAgainstTheModel) {
  EXPECT_EQ(*ResolveContinuation("auto", true), Continuation::kInpaint);
  EXPECT_EQ(*ResolveContinuation("auto", false), Continuation::kNone);
  EXPECT_EQ(*ResolveContinuation("blend", false), Continuation::kBlend);
  EXPECT_THAT(ResolveContinuation("inpaint", false, "--continuation").status().message(),
              HasSubstr("--continuation: inpaint"));
  EXPECT_THAT(ResolveContinuation("smooth", true, "--continuation").status().message(),
              HasSubstr("'smooth' is not auto, none, blend or inpaint"));
}

}  // namespace
}  // namespace diffclone::client
