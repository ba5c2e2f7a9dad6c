#include "model/parallel.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <mutex>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

namespace diffclone {
namespace {

TEST(ThreadPool, RunsEveryIndexExactlyOnce) {
  for (int threads : {1, 2, 4}) {
    ThreadPool pool(threads);
    EXPECT_EQ(pool.num_threads(), threads);
    for (int round = 0; round < 2000; ++round) {
      const int n = 1 + round % 9;
      std::vector<std::atomic<int>> hits(n);
      pool.Run(n, [&](int i) { hits[i].fetch_add(1); });
      for (int i = 0; i < n; ++i) ASSERT_EQ(hits[i].load(), 1) << "round " << round << " i " << i;
    }
  }
}

TEST(ThreadPool, ConcurrentCallersAreSerializedSafely) {
  ThreadPool pool(3);
  std::atomic<int64_t> total{0};
  std::vector<std::thread> callers;
  for (int c = 0; c < 4; ++c) {
    callers.emplace_back([&] {
      for (int r = 0; r < 300; ++r) pool.Run(5, [&](int i) { total.fetch_add(i + 1); });
    });
  }
  for (std::thread& t : callers) t.join();
  EXPECT_EQ(total.load(), 4 * 300 * 15);
}

TEST(ThreadPool, IdleWorkersSleepAndWakeUp) {
  ThreadPool pool(2);
  std::atomic<int> n{0};
  pool.Run(2, [&](int) { n.fetch_add(1); });
  std::this_thread::sleep_for(std::chrono::milliseconds(50));  // Past the spin: asleep.
  pool.Run(4, [&](int) { n.fetch_add(1); });
  EXPECT_EQ(n.load(), 6);
}

// The join's slow path: the caller's own tasks end at once, a worker's outlast the caller's
// spin, so Run sleeps until the worker wakes it.
TEST(ThreadPool, CallerSleepsUntilAWorkersLongTaskEnds) {
  ThreadPool pool(2);
  for (int round = 0; round < 5; ++round) {
    const std::thread::id caller = std::this_thread::get_id();
    std::atomic<int> done{0};
    pool.Run(4, [&](int) {
      if (std::this_thread::get_id() != caller) {
        std::this_thread::sleep_for(std::chrono::milliseconds(20));
      }
      done.fetch_add(1);
    });
    EXPECT_EQ(done.load(), 4) << "round " << round;
  }
}

TEST(ParallelFor, EmptyRunsInline) {
  ParallelFor inline_for;
  int sum = 0;
  inline_for(4, [&](int i) { sum += i; });
  EXPECT_EQ(sum, 6);
  EXPECT_EQ(ParallelThreads(nullptr), 1);
  ThreadPool pool(2);
  ParallelFor p = pool.AsParallelFor();
  EXPECT_EQ(ParallelThreads(&p), 2);
  std::atomic<int> s{0};
  p(4, [&](int i) { s.fetch_add(i); });
  EXPECT_EQ(s.load(), 6);
}

// ParallelRanges covers [0, n) once in parts within one item of each other, a few per thread,
// none under min_items, and runs inline as one part without a pool or below min_items.
TEST(ParallelRanges, CoverEveryItemOnceInBalancedParts) {
  ThreadPool pool(2);
  const ParallelFor parallel = pool.AsParallelFor();
  struct Case {
    const ParallelFor* parallel;
    int64_t n, min_items, parts;
  };
  for (const Case& c :
       {Case{nullptr, 1000, 1, 1}, Case{&parallel, 1000, 1, 8}, Case{&parallel, 1000, 300, 3},
        Case{&parallel, 1000, 2000, 1}, Case{&parallel, 7, 1, 7}, Case{&parallel, 0, 1, 0}}) {
    std::vector<std::atomic<int>> hits(size_t(c.n));
    std::mutex mu;
    std::vector<int64_t> sizes;
    ParallelRanges(c.parallel, c.n, c.min_items, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) hits[size_t(i)].fetch_add(1);
      std::lock_guard<std::mutex> lock(mu);
      sizes.push_back(i1 - i0);
    });
    for (int64_t i = 0; i < c.n; ++i) ASSERT_EQ(hits[size_t(i)].load(), 1) << "n " << c.n;
    EXPECT_EQ(int64_t(sizes.size()), c.parts) << "n " << c.n << " min_items " << c.min_items;
    if (sizes.empty()) continue;
    const auto [lo, hi] = std::minmax_element(sizes.begin(), sizes.end());
    EXPECT_LE(*hi - *lo, 1) << "n " << c.n;
    if (sizes.size() > 1) {
      EXPECT_GE(*lo, c.min_items);
    }
  }
}

}  // namespace
}  // namespace diffclone
