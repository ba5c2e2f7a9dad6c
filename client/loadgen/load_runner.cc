#include "client/loadgen/load_runner.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <latch>
#include <mutex>
#include <optional>
#include <thread>
#include <utility>

#include <grpcpp/client_context.h>
#include <grpcpp/create_channel.h>
#include <grpcpp/security/credentials.h>
#include <grpcpp/support/channel_arguments.h>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/strip.h"
#include "client/loadgen/arrivals.h"
#include "client/loadgen/pacer.h"
#include "common/status_macros.h"
#include "diffclone/v1/policy.grpc.pb.h"

namespace diffclone::loadgen {
namespace {

int64_t NanosBetween(Clock::time_point from, Clock::time_point to) {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(to - from).count();
}

int64_t SteadyNanos(Clock::time_point t) {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(t.time_since_epoch()).count();
}

ServerSample SampleOf(const v1::ActResponse& r) {
  ServerSample s;
  s.batch_size = r.batch_size();
  s.num_inference_steps = r.num_inference_steps();
  s.queue_ms = r.timings().queue_ms();
  s.decode_ms = r.timings().decode_ms();
  s.encode_ms = r.timings().encode_ms();
  s.denoise_ms = r.timings().denoise_ms();
  s.total_ms = r.timings().total_ms();
  return s;
}

// An Act call's status as the report counts it: OK with a chunk count other than expected
// fails the observation for a robot (ghz would say OK), so it counts as Unknown.
std::pair<grpc::StatusCode, std::string> ActOutcome(const grpc::Status& status, uint32_t received,
                                                    uint32_t expected) {
  if (status.ok() && received != expected) {
    return {grpc::StatusCode::UNKNOWN,
            absl::StrCat("Act returned ", received, " of ", expected, " responses")};
  }
  return {status.error_code(), status.ok() ? std::string() : status.error_message()};
}

// Hands out the run's calls to the workers: how many, and when each may start.
class Schedule {
 public:
  explicit Schedule(const LoadOptions& options) : options_(options) {}

  // Called once, before any worker asks for a call.
  void Begin(Clock::time_point start) {
    if (options_.duration > absl::ZeroDuration()) {
      deadline_ = start + absl::ToChronoNanoseconds(options_.duration);
    }
    if (options_.arrival == Arrival::kClosed && options_.rps > 0) {
      pacer_.emplace(options_.rps, start);  // kPoisson: each client keeps its own schedule.
    }
  }

  // The end of a -z run.
  const std::optional<Clock::time_point>& deadline() const { return deadline_; }

  // Sleeps until `t`, in slices that notice a cancel; false when the run was cancelled.
  bool SleepUntil(Clock::time_point t) {
    for (Clock::time_point now = Clock::now(); now < t; now = Clock::now()) {
      if (Cancelled()) return false;
      std::this_thread::sleep_until(std::min(t, now + std::chrono::milliseconds(50)));
    }
    return !Cancelled();
  }

  bool Cancelled() {
    if (options_.cancel == nullptr || !options_.cancel->load(std::memory_order_relaxed)) {
      return false;
    }
    saw_cancel_.store(true, std::memory_order_relaxed);
    return true;
  }

  // Claims the next call and waits until it may start; false when this worker is done.
  bool Next() {
    if (Cancelled()) return false;
    const uint64_t k = next_.fetch_add(1, std::memory_order_relaxed);
    if (!deadline_ && k >= options_.total) return false;
    if (pacer_) {
      const Clock::time_point release = pacer_->ReleaseTime(k);
      if (deadline_ && release >= *deadline_) return false;
      // Slices keep a cancel noticed while waiting for a slot at low rates.
      if (!SleepUntil(release)) return false;
    }
    return !deadline_ || Clock::now() < *deadline_;
  }

  bool saw_cancel() const { return saw_cancel_.load(std::memory_order_relaxed); }

 private:
  const LoadOptions& options_;
  std::optional<Clock::time_point> deadline_;
  std::optional<Pacer> pacer_;
  std::atomic<uint64_t> next_{0};
  std::atomic<bool> saw_cancel_{false};
};

struct Shared {
  const LoadOptions* options = nullptr;
  Schedule* schedule = nullptr;
  Clock::time_point start;  // Written before the workers are released.
  uint32_t responses_per_call = 1;
};

void RunActWorker(const Shared& shared, v1::Policy::Stub* stub, CallLog* log) {
  const LoadOptions& options = *shared.options;
  const bool has_timeout = options.timeout > absl::ZeroDuration();
  const std::string authorization =
      options.bearer_token.empty() ? "" : absl::StrCat("Bearer ", options.bearer_token);
  v1::ActResponse response;
  while (shared.schedule->Next()) {
    const Clock::time_point t0 = Clock::now();
    grpc::ClientContext context;
    if (has_timeout) {
      context.set_deadline(std::chrono::system_clock::now() +
                           absl::ToChronoNanoseconds(options.timeout));
    }
    if (!authorization.empty()) context.AddMetadata("authorization", authorization);
    std::unique_ptr<grpc::ClientReader<v1::ActResponse>> reader =
        stub->Act(&context, options.request);
    uint32_t received = 0;
    while (reader->Read(&response)) {
      log->AddSample(SampleOf(response));
      ++received;
    }
    const grpc::Status status = reader->Finish();
    const Clock::time_point t1 = Clock::now();
    auto [code, message] = ActOutcome(status, received, shared.responses_per_call);
    log->EndCall(NanosBetween(shared.start, t1), NanosBetween(t0, t1), code, std::move(message));
  }
}

// One open-loop client (Arrival::kPoisson): a thread that sends Act calls at their scheduled
// times through the callback API, and the calls in flight, which end on gRPC's threads.
class OpenLoopClient {
 public:
  // calls: how many to make; nullopt: until the run's deadline.
  OpenLoopClient(const Shared& shared, v1::Policy::Stub* stub, int index,
                 std::optional<uint64_t> calls, CallLog* log)
      : shared_(shared),
        options_(*shared.options),
        stub_(stub),
        index_(index),
        calls_(calls),
        log_(log),
        authorization_(options_.bearer_token.empty()
                           ? std::string()
                           : absl::StrCat("Bearer ", options_.bearer_token)) {}

  // Sends on schedule until the client's calls are made, the deadline passes or the run is
  // cancelled; then waits for every call in flight.
  void Run() {
    PoissonArrivals arrivals(options_.rps, options_.arrival_seed, static_cast<uint64_t>(index_));
    const std::optional<Clock::time_point>& deadline = shared_.schedule->deadline();
    for (uint64_t k = 0; !calls_ || k < *calls_; ++k) {
      const Clock::time_point at = shared_.start + std::chrono::nanoseconds(arrivals.Next());
      if (deadline && at >= *deadline) break;
      if (!shared_.schedule->SleepUntil(at)) break;
      Send(at);
    }
    std::unique_lock<std::mutex> lock(mu_);
    idle_.wait(lock, [this] { return in_flight_ == 0; });
  }

 private:
  class Call final : public grpc::ClientReadReactor<v1::ActResponse> {
   public:
    Call(OpenLoopClient* client, Clock::time_point scheduled)
        : client_(client), scheduled_(scheduled) {}

    void Start() {
      const LoadOptions& options = client_->options_;
      if (options.timeout > absl::ZeroDuration()) {
        // The timeout runs from the scheduled time, like the latency.
        const auto left = absl::ToChronoNanoseconds(options.timeout) - (Clock::now() - scheduled_);
        context_.set_deadline(
            std::chrono::system_clock::now() +
            std::chrono::duration_cast<std::chrono::system_clock::duration>(left));
      }
      if (!client_->authorization_.empty()) {
        context_.AddMetadata("authorization", client_->authorization_);
      }
      client_->stub_->async()->Act(&context_, &options.request, this);
      StartRead(&response_);
      StartCall();
    }

    void OnReadDone(bool ok) override {
      if (!ok) return;  // The stream is over; OnDone follows.
      samples_.push_back(SampleOf(response_));
      StartRead(&response_);
    }

    void OnDone(const grpc::Status& status) override {
      const Clock::time_point t1 = Clock::now();
      auto [code, message] = ActOutcome(status, static_cast<uint32_t>(samples_.size()),
                                        client_->shared_.responses_per_call);
      client_->Finished(samples_, scheduled_, t1, code, std::move(message));
      delete this;
    }

   private:
    OpenLoopClient* client_;
    Clock::time_point scheduled_;
    grpc::ClientContext context_;
    v1::ActResponse response_;
    std::vector<ServerSample> samples_;
  };

  void Send(Clock::time_point at) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (in_flight_ >= options_.max_in_flight) {
        const Clock::time_point now = Clock::now();
        log_->EndCall(NanosBetween(shared_.start, now), NanosBetween(at, now),
                      grpc::StatusCode::RESOURCE_EXHAUSTED,
                      absl::StrCat("loadgen: not sent, ", options_.max_in_flight,
                                   " calls of this client already in flight (--max_in_flight)"));
        return;
      }
      ++in_flight_;
    }
    (new Call(this, at))->Start();  // Deletes itself when done.
  }

  void Finished(absl::Span<const ServerSample> samples, Clock::time_point scheduled,
                Clock::time_point t1, grpc::StatusCode code, std::string message) {
    std::lock_guard<std::mutex> lock(mu_);
    log_->AddCall(samples, NanosBetween(shared_.start, t1), NanosBetween(scheduled, t1), code,
                  std::move(message));
    // Under the lock: once Run sees zero the client may be gone.
    if (--in_flight_ == 0) idle_.notify_all();
  }

  const Shared& shared_;
  const LoadOptions& options_;
  v1::Policy::Stub* stub_;
  const int index_;
  const std::optional<uint64_t> calls_;
  CallLog* log_;  // Guarded by mu_ (Run's sends and gRPC's threads write it).
  const std::string authorization_;
  std::mutex mu_;
  std::condition_variable idle_;
  int in_flight_ = 0;  // Guarded by mu_.
};

// A Control worker's stream as the watchdog sees it. gRPC deadlines bound whole RPCs, and a
// Control stream outlives many calls, so per-call timeouts are enforced by cancelling the
// stream from a watchdog thread instead.
struct StreamSlot {
  static constexpr int64_t kIdle = 0;
  static constexpr int64_t kExpired = -1;  // The watchdog cancelled the call in flight.

  std::mutex mu;
  grpc::ClientContext* context = nullptr;  // Guarded by mu.
  // The call in flight's deadline (steady clock, ns), kIdle, or kExpired. The watchdog moves
  // it to kExpired and cancels under mu; the worker moves it back to kIdle when the call
  // ends, and whoever's compare-exchange wins decides whether the call timed out.
  std::atomic<int64_t> deadline_ns{kIdle};
};

class Watchdog {
 public:
  Watchdog(std::vector<StreamSlot>* slots, absl::Duration timeout)
      : slots_(slots),
        tick_(std::clamp(absl::ToChronoMicroseconds(timeout) / 100, std::chrono::microseconds(1000),
                         std::chrono::microseconds(10000))),
        thread_([this] { Loop(); }) {}
  ~Watchdog() {
    stop_.store(true);
    thread_.join();
  }

 private:
  void Loop() {
    while (!stop_.load()) {
      const int64_t now = SteadyNanos(Clock::now());
      for (StreamSlot& slot : *slots_) {
        int64_t deadline = slot.deadline_ns.load();
        if (deadline <= 0 || now < deadline) continue;
        std::lock_guard<std::mutex> lock(slot.mu);
        if (slot.deadline_ns.compare_exchange_strong(deadline, StreamSlot::kExpired) &&
            slot.context != nullptr) {
          slot.context->TryCancel();
        }
      }
      std::this_thread::sleep_for(tick_);
    }
  }

  std::vector<StreamSlot>* slots_;
  std::chrono::microseconds tick_;
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

class ControlWorker {
 public:
  ControlWorker(const Shared& shared, v1::Policy::Stub* stub, StreamSlot* slot, CallLog* log)
      : shared_(shared), options_(*shared.options), stub_(stub), slot_(slot), log_(log) {}

  void Run() {
    while (shared_.schedule->Next()) Call();
    if (stream_) Close();
  }

 private:
  void Call() {
    const Clock::time_point t0 = Clock::now();
    if (!context_) NewContext();
    const int64_t armed = Arm(t0);
    if (!stream_) {
      stream_ = stub_->Control(context_.get());
      stream_calls_ = 0;
    }
    bool ok = stream_->Write(options_.request);
    bool in_order = true;
    uint32_t received = 0;
    uint64_t got_index = 0;
    while (ok && received < shared_.responses_per_call) {
      ok = stream_->Read(&response_);
      if (!ok) break;
      // Responses come in request order; another index means the stream is out of step.
      if (response_.request_index() != stream_calls_) {
        in_order = false;
        got_index = response_.request_index();
        break;
      }
      log_->AddSample(SampleOf(response_));
      ++received;
    }
    const bool expired = !Disarm(armed);

    if (ok && in_order && !expired) {
      const Clock::time_point t1 = Clock::now();
      log_->EndCall(NanosBetween(shared_.start, t1), NanosBetween(t0, t1), grpc::StatusCode::OK);
      ++stream_calls_;
      if (options_.stream_call_count > 0 && stream_calls_ >= options_.stream_call_count) Close();
      return;
    }

    // The stream cannot carry further calls: end it and report why this call failed.
    if (ok) context_->TryCancel();
    const grpc::Status status = Finish();
    const Clock::time_point t1 = Clock::now();
    grpc::StatusCode code = status.error_code();
    std::string message = status.error_message();
    if (expired) {
      code = grpc::StatusCode::DEADLINE_EXCEEDED;
      message = "Deadline Exceeded";
    } else if (!in_order) {
      code = grpc::StatusCode::INTERNAL;
      message = absl::StrCat("Control response for request ", got_index, " while waiting for ",
                             stream_calls_);
    } else if (status.ok()) {
      code = grpc::StatusCode::UNKNOWN;
      message = absl::StrCat("Control stream ended after ", received, " of ",
                             shared_.responses_per_call, " responses");
    }
    log_->EndCall(NanosBetween(shared_.start, t1), NanosBetween(t0, t1), code, std::move(message));
  }

  // Ends the stream between calls; untimed, and its status is not a call's.
  void Close() {
    const int64_t armed = Arm(Clock::now());
    stream_->WritesDone();
    Finish();
    Disarm(armed);
  }

  void NewContext() {
    auto context = std::make_unique<grpc::ClientContext>();
    if (!options_.bearer_token.empty()) {
      context->AddMetadata("authorization", absl::StrCat("Bearer ", options_.bearer_token));
    }
    std::lock_guard<std::mutex> lock(slot_->mu);
    slot_->context = context.get();
    context_ = std::move(context);
  }

  grpc::Status Finish() {
    const grpc::Status status = stream_->Finish();
    stream_.reset();
    {
      std::lock_guard<std::mutex> lock(slot_->mu);
      slot_->context = nullptr;
    }
    context_.reset();
    return status;
  }

  // Starts the watchdog's clock for a call that began at t0; returns what Disarm expects.
  int64_t Arm(Clock::time_point t0) {
    if (options_.timeout <= absl::ZeroDuration()) return StreamSlot::kIdle;
    const int64_t deadline = SteadyNanos(t0) + absl::ToInt64Nanoseconds(options_.timeout);
    slot_->deadline_ns.store(deadline);
    return deadline;
  }

  // False when the watchdog got there first: the call timed out and its stream is cancelled.
  bool Disarm(int64_t armed) {
    if (armed == StreamSlot::kIdle) return true;
    return slot_->deadline_ns.compare_exchange_strong(armed, StreamSlot::kIdle);
  }

  const Shared& shared_;
  const LoadOptions& options_;
  v1::Policy::Stub* stub_;
  StreamSlot* slot_;
  CallLog* log_;
  std::unique_ptr<grpc::ClientContext> context_;
  std::unique_ptr<grpc::ClientReaderWriter<v1::ActRequest, v1::ActResponse>> stream_;
  uint64_t stream_calls_ = 0;  // Calls completed on stream_: the next request's index.
  v1::ActResponse response_;
};

}  // namespace

absl::string_view CallName(CallKind kind) {
  return kind == CallKind::kControl ? "diffclone.v1.Policy.Control" : "diffclone.v1.Policy.Act";
}

absl::StatusOr<CallKind> ParseCallKind(absl::string_view text) {
  absl::string_view method = text;
  absl::ConsumePrefix(&method, "/");
  if (absl::ConsumePrefix(&method, "diffclone.v1.Policy")) {
    if (!absl::ConsumePrefix(&method, ".") && !absl::ConsumePrefix(&method, "/")) method = "";
  }
  if (method == "Act") return CallKind::kAct;
  if (method == "Control") return CallKind::kControl;
  return absl::InvalidArgumentError(absl::StrCat(
      "--call: '", text, "' is not Act, Control, diffclone.v1.Policy.Act or ",
      "diffclone.v1.Policy.Control (GetModelInfo and ListModels are not load-tested)"));
}

absl::string_view ArrivalName(Arrival arrival) {
  return arrival == Arrival::kPoisson ? "poisson" : "closed";
}

absl::StatusOr<Arrival> ParseArrival(absl::string_view text) {
  if (text == "closed") return Arrival::kClosed;
  if (text == "poisson") return Arrival::kPoisson;
  return absl::InvalidArgumentError(
      absl::StrCat("--arrival: '", text, "' is neither closed nor poisson"));
}

absl::Status ValidateLoadOptions(const LoadOptions& o) {
  if (o.concurrency < 1) return absl::InvalidArgumentError("concurrency (-c) must be at least 1");
  if (o.duration < absl::ZeroDuration()) {
    return absl::InvalidArgumentError("duration (-z) must not be negative");
  }
  if (o.duration == absl::ZeroDuration() && o.total < 1) {
    return absl::InvalidArgumentError("total (-n) must be at least 1 when no duration is given");
  }
  if (!(o.rps >= 0) || !std::isfinite(o.rps)) {
    return absl::InvalidArgumentError("rps must be a finite number >= 0");
  }
  if (o.timeout < absl::ZeroDuration()) {
    return absl::InvalidArgumentError("timeout (-t) must not be negative");
  }
  if (o.connect_timeout <= absl::ZeroDuration()) {
    return absl::InvalidArgumentError("connect_timeout must be positive");
  }
  if (o.call != CallKind::kControl && o.stream_call_count > 0) {
    return absl::InvalidArgumentError("stream_call_count applies to Control calls only");
  }
  if (o.arrival == Arrival::kPoisson) {
    if (o.call != CallKind::kAct) {
      return absl::InvalidArgumentError(
          "arrival poisson applies to Act calls only (a Control stream carries one request at "
          "a time)");
    }
    if (!(o.rps > 0)) {
      return absl::InvalidArgumentError(
          "rps (--rps) must be > 0 with arrival poisson: each client's mean calls per second");
    }
    if (o.max_in_flight < 1) {
      return absl::InvalidArgumentError("max_in_flight must be at least 1");
    }
  }
  return absl::OkStatus();
}

absl::StatusOr<LoadResult> RunLoad(const LoadOptions& options,
                                   std::shared_ptr<grpc::Channel> channel) {
  return RunLoad(options, absl::MakeConstSpan(&channel, 1));
}

absl::StatusOr<LoadResult> RunLoad(const LoadOptions& options,
                                   absl::Span<const std::shared_ptr<grpc::Channel>> channels) {
  DC_RETURN_IF_ERROR(ValidateLoadOptions(options));
  if (channels.empty()) return absl::InvalidArgumentError("RunLoad needs at least one channel");
  const auto connect_deadline =
      std::chrono::system_clock::now() + absl::ToChronoNanoseconds(options.connect_timeout);
  std::vector<std::unique_ptr<v1::Policy::Stub>> stubs;
  for (const std::shared_ptr<grpc::Channel>& channel : channels) {
    if (channel == nullptr) return absl::InvalidArgumentError("RunLoad: null channel");
    if (!channel->WaitForConnected(connect_deadline)) {
      return absl::UnavailableError(
          absl::StrCat("could not connect within ", absl::FormatDuration(options.connect_timeout)));
    }
    stubs.push_back(v1::Policy::NewStub(channel));
  }

  const int workers = options.concurrency;
  Schedule schedule(options);
  Shared shared;
  shared.options = &options;
  shared.schedule = &schedule;
  shared.responses_per_call = std::max<uint32_t>(1, options.request.num_samples());

  const bool open_loop = options.arrival == Arrival::kPoisson;
  std::vector<CallLog> logs(workers);
  if (options.duration == absl::ZeroDuration()) {
    const uint64_t per_worker = options.total / workers + 1;
    for (CallLog& log : logs) {
      log.Reserve(std::min<uint64_t>(per_worker, 1 << 20), shared.responses_per_call);
    }
  } else if (open_loop) {
    const double expected = options.rps * absl::ToDoubleSeconds(options.duration) * 1.1 + 16;
    for (CallLog& log : logs) {
      log.Reserve(static_cast<size_t>(std::min(expected, double{1 << 20})),
                  shared.responses_per_call);
    }
  }
  std::vector<StreamSlot> slots(options.call == CallKind::kControl ? workers : 0);
  std::optional<Watchdog> watchdog;
  if (options.call == CallKind::kControl && options.timeout > absl::ZeroDuration()) {
    watchdog.emplace(&slots, options.timeout);
  }

  std::latch go(1);
  std::vector<std::thread> threads;
  threads.reserve(workers);
  for (int i = 0; i < workers; ++i) {
    v1::Policy::Stub* stub = stubs[i % stubs.size()].get();
    threads.emplace_back([&, i, stub] {
      go.wait();
      if (open_loop) {
        std::optional<uint64_t> calls;
        if (options.duration == absl::ZeroDuration()) {
          calls = options.total / workers + (static_cast<uint64_t>(i) < options.total % workers);
        }
        OpenLoopClient(shared, stub, i, calls, &logs[i]).Run();
      } else if (options.call == CallKind::kControl) {
        ControlWorker(shared, stub, &slots[i], &logs[i]).Run();
      } else {
        RunActWorker(shared, stub, &logs[i]);
      }
    });
  }
  LoadResult result;
  result.start = absl::Now();
  shared.start = Clock::now();
  schedule.Begin(shared.start);
  go.count_down();
  for (std::thread& t : threads) t.join();
  const Clock::time_point joined = Clock::now();
  watchdog.reset();
  result.end = absl::Now();

  // The run lasts until its last call completes; closing Control streams afterwards is not
  // part of it.
  int64_t total_ns = 0;
  bool any_call = false;
  for (const CallLog& log : logs) {
    for (const CallRecord& call : log.calls()) {
      total_ns = std::max(total_ns, call.end_ns);
      any_call = true;
    }
  }
  if (!any_call) total_ns = NanosBetween(shared.start, joined);
  result.report = Summarize(logs, total_ns, options.skip_first,
                            int64_t{options.request.latency_budget_ms()} * 1'000'000);
  if (schedule.saw_cancel()) {
    result.end_reason = EndReason::kCancel;
  } else if (options.duration > absl::ZeroDuration()) {
    result.end_reason = EndReason::kTimeout;
  }
  return result;
}

std::vector<std::shared_ptr<grpc::Channel>> MakeChannels(
    const std::string& target, int count, std::shared_ptr<grpc::ChannelCredentials> credentials,
    const grpc::ChannelArguments& args) {
  std::vector<std::shared_ptr<grpc::Channel>> channels;
  for (int i = 0; i < count; ++i) {
    grpc::ChannelArguments own = args;
    own.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    channels.push_back(grpc::CreateCustomChannel(target, credentials, own));
  }
  return channels;
}

}  // namespace diffclone::loadgen
