// ControlStream: one reader thread per open stream fulfils the requests' futures in order; a
// watchdog thread cancels a stream whose oldest request is past its deadline.
#include <chrono>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <thread>

#include "absl/strings/str_cat.h"
#include "client/policy_channel.h"
#include "client/policy_client.h"

namespace diffclone::client {

namespace {

using Clock = std::chrono::steady_clock;
using ChunkPromise = std::promise<absl::StatusOr<ActionChunk>>;

struct PendingRequest {
  uint64_t index = 0;  // Its request_index in the stream.
  Clock::time_point sent, deadline;
  ChunkPromise promise;
};

// One gRPC Control call and what is waiting on it.
struct OpenStream {
  grpc::ClientContext context;
  std::unique_ptr<grpc::ClientReaderWriter<v1::ActRequest, v1::ActResponse>> call;
  std::deque<PendingRequest> pending;  // Guarded by State::mu.
  uint64_t next_index = 0;
  bool ended = false;      // The reader has finished: the next Send opens a new stream.
  bool timed_out = false;  // The watchdog cancelled it.
  std::thread reader;
};

}  // namespace

struct ControlStream::State {
  std::shared_ptr<const internal::PolicyChannel> channel;
  std::mutex mu;
  std::condition_variable changed;  // A request was sent, or the stream ended or closes.
  std::shared_ptr<OpenStream> stream;
  int opened = 0;
  bool closing = false;
  std::thread watchdog;

  // Fails every pending request of `s` (mu held).
  static void FailAll(OpenStream& s, const absl::Status& status) {
    for (PendingRequest& p : s.pending) p.promise.set_value(status);
    s.pending.clear();
  }

  void Read(std::shared_ptr<OpenStream> s) {
    const std::string& target = channel->target;
    for (v1::ActResponse response; s->call->Read(&response);) {
      std::lock_guard<std::mutex> lock(mu);
      if (s->pending.empty()) {
        // An answer to nothing: this stream can no longer be trusted to be in step.
        s->context.TryCancel();
        break;
      }
      PendingRequest p = std::move(s->pending.front());
      s->pending.pop_front();
      absl::StatusOr<ActionChunk> chunk = internal::ToChunk("Control", target, response);
      if (chunk.ok() && response.request_index() != p.index) {
        chunk = internal::Malformed(
            "Control", target,
            absl::StrCat("request_index ", response.request_index(), " answers request ", p.index));
        s->context.TryCancel();
      }
      if (chunk.ok()) {
        chunk->latency_ms =
            std::chrono::duration<double, std::milli>(Clock::now() - p.sent).count();
      }
      p.promise.set_value(std::move(chunk));
    }
    const grpc::Status finish = s->call->Finish();
    std::lock_guard<std::mutex> lock(mu);
    absl::Status status;
    if (s->timed_out) {
      status = absl::DeadlineExceededError(
          absl::StrCat("Control on ", target, ": no answer within ",
                       absl::FormatDuration(channel->timeout), "; the stream was cancelled"));
    } else if (!finish.ok()) {
      status = internal::CallError("Control", target, finish);
    } else {
      status = absl::UnavailableError(absl::StrCat("Control on ", target, ": the stream ended"));
    }
    FailAll(*s, status);
    s->ended = true;
    changed.notify_all();
  }

  // Cancels the live stream when its oldest request is overdue.
  void Watch() {
    std::unique_lock<std::mutex> lock(mu);
    while (!closing) {
      std::shared_ptr<OpenStream> s = stream;
      if (s == nullptr || s->ended || s->pending.empty()) {
        changed.wait(lock);
        continue;
      }
      const Clock::time_point deadline = s->pending.front().deadline;
      if (Clock::now() >= deadline) {
        s->timed_out = true;
        s->context.TryCancel();
        changed.wait(lock);  // Until the reader has ended it.
        continue;
      }
      changed.wait_until(lock, deadline);
    }
  }
};

ControlStream::ControlStream(PolicyClient* client)
    : client_(client), state_(std::make_shared<State>()) {
  state_->channel = client->channel_;
  state_->watchdog = std::thread([state = state_.get()] { state->Watch(); });
}

ControlStream::~ControlStream() {
  std::shared_ptr<OpenStream> s;
  {
    std::lock_guard<std::mutex> lock(state_->mu);
    state_->closing = true;
    s = state_->stream;
    if (s != nullptr) s->context.TryCancel();
    state_->changed.notify_all();
  }
  if (s != nullptr && s->reader.joinable()) s->reader.join();
  state_->watchdog.join();
}

int ControlStream::streams_opened() const {
  std::lock_guard<std::mutex> lock(state_->mu);
  return state_->opened;
}

std::future<absl::StatusOr<ActionChunk>> ControlStream::Send(const Observation& observation) {
  ChunkPromise promise;
  std::future<absl::StatusOr<ActionChunk>> future = promise.get_future();
  absl::StatusOr<v1::ActRequest> request = client_->MakeRequest(observation);
  if (!request.ok()) {
    promise.set_value(request.status());
    return future;
  }
  std::shared_ptr<OpenStream> s;
  std::shared_ptr<OpenStream> ended;
  {
    std::lock_guard<std::mutex> lock(state_->mu);
    if (state_->stream != nullptr && state_->stream->ended) ended = std::move(state_->stream);
    if (state_->stream == nullptr) {
      s = std::make_shared<OpenStream>();
      if (!state_->channel->authorization.empty()) {
        s->context.AddMetadata(kAuthorizationMetadata, state_->channel->authorization);
      }
      s->call = state_->channel->policy->Control(&s->context);
      s->reader = std::thread([state = state_.get(), s] { state->Read(s); });
      state_->stream = s;
      ++state_->opened;
    }
    s = state_->stream;
    PendingRequest p;
    p.index = s->next_index++;
    p.sent = Clock::now();
    p.deadline = p.sent + absl::ToChronoNanoseconds(state_->channel->timeout);
    p.promise = std::move(promise);
    s->pending.push_back(std::move(p));
    state_->changed.notify_all();
  }
  if (ended != nullptr) ended->reader.join();  // It has finished; only the thread is left.
  // Only Send writes, and Send is not called concurrently. A failed write means the call is
  // over: its reader then fails this request with the call's status.
  (void)s->call->Write(*request);
  return future;
}

}  // namespace diffclone::client
