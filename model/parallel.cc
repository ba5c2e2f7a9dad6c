#include "model/parallel.h"

#include <algorithm>

namespace diffclone {
namespace {
// Spin iterations before a thread sleeps: a fraction of a millisecond (PAUSE takes tens to
// ~140 cycles, by CPU), longer than the gap between the GEMMs of one U-Net step, far shorter
// than the gap between requests.
constexpr int kSpinIterations = 20000;
inline void CpuRelax() { __builtin_ia32_pause(); }

// Spins until done() or kSpinIterations; returns done().
template <typename Done>
bool SpinFor(const Done& done) {
  for (int spins = 0; spins < kSpinIterations; ++spins) {
    if (done()) return true;
    CpuRelax();
  }
  return done();
}
}  // namespace

ThreadPool::ThreadPool(int num_threads) {
  for (int i = 1; i < std::max(1, num_threads); ++i)
    workers_.emplace_back([this] { WorkerLoop(); });
}

ThreadPool::~ThreadPool() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_.store(true);
    epoch_.fetch_add(1);
  }
  wake_.notify_all();
  for (std::thread& t : workers_) t.join();
}

void ThreadPool::NotifyCaller() {
  // Run sets caller_asleep_ under mu_ before it tests its condition and sleeps; this thread
  // changed the condition before reading the flag. Either Run's test sees the change, or this
  // read sees the flag and the lock orders the notify after Run is waiting.
  if (caller_asleep_.load()) {
    std::lock_guard<std::mutex> lock(mu_);
    done_.notify_all();
  }
}

template <typename Done>
void ThreadPool::CallerWaitFor(const Done& done) {
  if (SpinFor(done)) return;
  std::unique_lock<std::mutex> lock(mu_);
  caller_asleep_.store(true);
  done_.wait(lock, done);
  caller_asleep_.store(false);
}

void ThreadPool::Drain(Job& job) {
  for (int i = job.next.fetch_add(1); i < job.n; i = job.next.fetch_add(1)) {
    (*job.fn)(i);
    job.remaining.fetch_sub(1);  // Sequentially consistent: NotifyCaller's argument needs it.
  }
}

void ThreadPool::WorkerLoop() {
  uint64_t seen = 0;
  while (true) {
    auto fresh = [&] { return epoch_.load() != seen; };
    if (!SpinFor(fresh)) {
      // As NotifyCaller, the other way round: Run bumps the epoch, then reads sleepers_.
      std::unique_lock<std::mutex> lock(mu_);
      sleepers_.fetch_add(1);
      wake_.wait(lock, fresh);
      sleepers_.fetch_sub(1);
    }
    seen = epoch_.load();
    if (stop_.load()) return;
    attached_.fetch_add(1);
    if (Job* job = job_.load()) Drain(*job);  // Null: that job finished before this worker came.
    attached_.fetch_sub(1);
    NotifyCaller();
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
  job_.store(&job);
  epoch_.fetch_add(1);
  if (sleepers_.load() > 0) {
    std::lock_guard<std::mutex> lock(mu_);
    wake_.notify_all();
  }
  Drain(job);
  // The last task may still run on a worker, which wakes a sleeping caller once it detaches.
  CallerWaitFor([&] { return job.remaining.load() == 0; });
  job_.store(nullptr);  // No worker attaches to this job from here on.
  CallerWaitFor([&] { return attached_.load() == 0; });
}

ParallelFor ThreadPool::AsParallelFor() {
  return ParallelFor{num_threads(),
                     [this](int n, const std::function<void(int)>& fn) { Run(n, fn); }};
}

}  // namespace diffclone
