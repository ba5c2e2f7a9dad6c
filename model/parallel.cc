#include "model/parallel.h"

#include <algorithm>

namespace diffclone {
namespace {
// Spin iterations before a thread sleeps: tens of microseconds, longer than the gap between
// the GEMMs of one U-Net step, far shorter than the gap between requests.
constexpr int kSpinIterations = 20000;
inline void CpuRelax() { __builtin_ia32_pause(); }
}  // namespace

ThreadPool::ThreadPool(int num_threads) {
  for (int i = 1; i < std::max(1, num_threads); ++i)
    workers_.emplace_back([this] { WorkerLoop(); });
}

ThreadPool::~ThreadPool() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
    epoch_.fetch_add(1);
  }
  wake_.notify_all();
  for (std::thread& t : workers_) t.join();
}

void ThreadPool::Drain(Job& job) {
  for (int i = job.next.fetch_add(1); i < job.n; i = job.next.fetch_add(1)) {
    (*job.fn)(i);
    if (job.remaining.fetch_sub(1, std::memory_order_acq_rel) == 1) {
      std::lock_guard<std::mutex> lock(mu_);
      done_.notify_all();
    }
  }
}

void ThreadPool::WorkerLoop() {
  uint64_t seen = 0;
  while (true) {
    for (int spins = 0; epoch_.load(std::memory_order_acquire) == seen && spins < kSpinIterations;
         ++spins) {
      CpuRelax();
    }
    Job* job = nullptr;
    {
      std::unique_lock<std::mutex> lock(mu_);
      wake_.wait(lock, [&] { return epoch_.load() != seen; });
      seen = epoch_.load();
      if (stop_) return;
      job = job_;
      if (job != nullptr) attached_.fetch_add(1);
    }
    if (job == nullptr) continue;  // That job finished before this worker got to it.
    Drain(*job);
    if (attached_.fetch_sub(1, std::memory_order_acq_rel) == 1) {
      std::lock_guard<std::mutex> lock(mu_);
      done_.notify_all();
    }
  }
}

void ThreadPool::Run(int n, const std::function<void(int)>& fn) {
  if (n <= 0) return;
  if (workers_.empty() || n == 1) {
    for (int i = 0; i < n; ++i) fn(i);
    return;
  }
  std::lock_guard<std::mutex> run_lock(run_mu_);
  Job job;
  job.fn = &fn;
  job.n = n;
  job.remaining.store(n);
  {
    std::lock_guard<std::mutex> lock(mu_);
    job_ = &job;
    epoch_.fetch_add(1, std::memory_order_release);
  }
  wake_.notify_all();
  Drain(job);
  for (int spins = 0; job.remaining.load(std::memory_order_acquire) > 0 && spins < kSpinIterations;
       ++spins) {
    CpuRelax();
  }
  std::unique_lock<std::mutex> lock(mu_);
  done_.wait(lock, [&] { return job.remaining.load() == 0; });
  job_ = nullptr;  // No worker attaches from here on; wait for those still inside Drain.
  done_.wait(lock, [&] { return attached_.load() == 0; });
}

ParallelFor ThreadPool::AsParallelFor() {
  return ParallelFor{num_threads(),
                     [this](int n, const std::function<void(int)>& fn) { Run(n, fn); }};
}

}  // namespace diffclone
