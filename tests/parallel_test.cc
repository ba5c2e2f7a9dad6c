#include "model/parallel.h"

#include <atomic>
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

}  // namespace
}  // namespace diffclone
