// Fork-join parallelism for the maths. The machines this runs on have few cores, and a
// U-Net step at batch 1 is ~50 GEMMs of a fraction of a millisecond each, so the pool is built
// for low fork latency: workers spin briefly on an epoch counter before sleeping.
#ifndef DIFFCLONE_MODEL_PARALLEL_H_
#define DIFFCLONE_MODEL_PARALLEL_H_

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <mutex>
#include <thread>
#include <vector>

namespace diffclone {

// How a kernel may split its work: `run(n, fn)` calls fn(i) for every i in [0, n), possibly
// concurrently, and returns when all calls have finished; `num_threads` is how many run at
// once (split work into that many tasks). An empty `run` runs inline.
struct ParallelFor {
  int num_threads = 1;
  std::function<void(int n, const std::function<void(int)>& fn)> run;

  void operator()(int n, const std::function<void(int)>& fn) const {
    if (run && n > 1) {
      run(n, fn);
    } else {
      for (int i = 0; i < n; ++i) fn(i);
    }
  }
};

// Threads available to a ParallelFor (null or empty means 1).
inline int ParallelThreads(const ParallelFor* parallel) {
  return parallel != nullptr && parallel->run ? std::max(1, parallel->num_threads) : 1;
}

// Calls range(i0, i1) on contiguous parts of [0, n) that together cover it once, possibly
// concurrently: a few parts per thread, sizes within one item of each other, none smaller than
// min_items (so work too small to be worth a worker's wake-up runs inline, as one part).
// For the element-wise passes between the GEMMs (normalization, FiLM, bias rows, im2col): run
// on the calling thread alone, they left the other core idle for a fifth of a batched step.
template <typename Range>
void ParallelRanges(const ParallelFor* parallel, int64_t n, int64_t min_items, const Range& range) {
  constexpr int64_t kPartsPerThread = 4;
  const int threads = ParallelThreads(parallel);
  const int64_t parts = threads <= 1 ? 1
                                     : std::min<int64_t>(int64_t(threads) * kPartsPerThread,
                                                         n / std::max<int64_t>(min_items, 1));
  if (parts <= 1) {
    if (n > 0) range(int64_t{0}, n);
    return;
  }
  (*parallel)(static_cast<int>(parts), [&](int p) { range(n * p / parts, n * (p + 1) / parts); });
}

// A fixed pool: num_threads - 1 workers plus the calling thread. One Run at a time (callers
// serialize through run_mu_); fn must not call Run on the same pool.
//
// A U-Net step forks a few hundred times, so the fork and the join are atomics only: a worker
// spins on the epoch, the caller on the job's counters, and either sleeps (on a condition
// variable) only after kSpinIterations. A mutex-and-notify per fork and join, as before, put the
// caller to sleep on most joins (the worker had finished its tasks but not yet detached): a
// futex round trip per fork, 0.9 s of system time a million forks.
class ThreadPool {
 public:
  explicit ThreadPool(int num_threads);
  ~ThreadPool();
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  int num_threads() const { return static_cast<int>(workers_.size()) + 1; }
  void Run(int n, const std::function<void(int)>& fn);
  // A ParallelFor view of this pool (valid while the pool lives).
  ParallelFor AsParallelFor();

 private:
  // One Run's work. Lives on Run's stack; Run returns only after every task is done and no
  // worker still holds it.
  struct Job {
    const std::function<void(int)>* fn = nullptr;
    int n = 0;
    std::atomic<int> next{0};
    std::atomic<int> remaining{0};
  };
  void WorkerLoop();
  void Drain(Job& job);
  // Returns once done() holds: spins, then sleeps on done_ (a worker wakes it, NotifyCaller).
  template <typename Done>
  void CallerWaitFor(const Done& done);
  void NotifyCaller();

  std::vector<std::thread> workers_;
  std::mutex run_mu_;  // Serializes Run calls.
  std::mutex mu_;      // Held around sleeping and waking only.
  std::condition_variable wake_, done_;
  std::atomic<uint64_t> epoch_{0};  // Bumped for each new job (and at shutdown).
  // The job workers may attach to. A worker counts itself in attached_ before it reads job_,
  // and Run clears job_ before it waits for attached_ to reach 0 (both sequentially
  // consistent): no worker touches a Job after its Run returned.
  std::atomic<Job*> job_{nullptr};
  std::atomic<int> attached_{0};
  std::atomic<int> sleepers_{0};            // Workers asleep on wake_ (or about to be, under mu_).
  std::atomic<bool> caller_asleep_{false};  // Run asleep on done_ (or about to be, under mu_).
  std::atomic<bool> stop_{false};
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_PARALLEL_H_
