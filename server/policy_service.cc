#include "server/policy_service.h"

#include <algorithm>
#include <chrono>
#include <deque>
#include <memory>
#include <utility>

#include "absl/strings/str_cat.h"
#include "server/proto_conversions.h"
#include "server/wire_messages.h"

namespace diffclone::server {
namespace {

using diffclone::v1::ActRequest;
using diffclone::v1::ActResponse;

grpc::Status ToGrpc(const absl::Status& s) {
  return grpc::Status(static_cast<grpc::StatusCode>(s.code()), std::string(s.message()));
}

absl::Status FromGrpc(const grpc::Status& s) {
  return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
}

std::string CodeName(const grpc::Status& s) {
  return absl::StatusCodeToString(static_cast<absl::StatusCode>(s.error_code()));
}

// How a call that gRPC cancelled ended: its deadline passed, or the client cancelled it (or
// went away). gRPC reports both as a cancellation, and most deadlines reach the server as the
// client's cancellation: the client's deadline timer fires first and resets the stream, while
// the server's copy of the deadline was measured from the call's arrival, one transit later.
// So a cancellation with at most a tenth of the call's time left (at least 50 ms) counts as
// DEADLINE_EXCEEDED (docs/api.md, "Metrics"). `arrival`: when the call's handler ran.
grpc::Status CancelledStatus(const grpc::CallbackServerContext* context,
                             std::chrono::system_clock::time_point arrival) {
  const auto deadline = context->deadline();
  if (deadline != std::chrono::system_clock::time_point::max()) {
    const auto slack = std::max<std::chrono::system_clock::duration>((deadline - arrival) / 10,
                                                                     std::chrono::milliseconds(50));
    if (std::chrono::system_clock::now() >= deadline - slack) {
      return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED, "the call's deadline passed");
    }
  }
  return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled by the client");
}

// The client's deadline on the batcher's clock (steady), or none.
Clock::time_point DeadlineOf(const grpc::CallbackServerContext* context) {
  const auto deadline = context->deadline();
  if (deadline == std::chrono::system_clock::time_point::max()) return Clock::time_point::max();
  return Clock::now() +
         std::chrono::duration_cast<Clock::duration>(deadline - std::chrono::system_clock::now());
}

// Responses, serialized, wait here while one write is in flight (gRPC allows one at a time).
// Used under the call's mutex; the returned pointers stay valid until the next Pop
// (std::deque keeps references across push_back and pop_front).
class WriteQueue {
 public:
  // The response to start writing now, or null when a write is already in flight.
  const grpc::ByteBuffer* Push(const ActResponse& response) {
    pending_.push_back(SerializeWireMessage(response));
    if (writing_) return nullptr;
    writing_ = true;
    return &pending_.front();
  }
  // A write finished: the next one to start, or null (idle).
  const grpc::ByteBuffer* Pop() {
    pending_.pop_front();
    if (pending_.empty()) {
      writing_ = false;
      return nullptr;
    }
    return &pending_.front();
  }
  bool writing() const { return writing_; }
  // The call is ending: only the write in flight completes.
  void DropQueued() {
    while (pending_.size() > (writing_ ? 1u : 0u)) pending_.pop_back();
  }

 private:
  std::deque<grpc::ByteBuffer> pending_;
  bool writing_ = false;
};

// What Act and Control share: responses written one at a time, and an ending that waits for
// the write in flight (gRPC allows Finish only once no write is pending).
template <class Reactor>
class ChunkCall : public Reactor {
 protected:
  // Drops the queued responses and ends the call with `status`: now, or once the write in
  // flight completes (OnWriteDone then finishes with it). The latest ending wins.
  void EndAfterWrite(const grpc::Status& status) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (finished_) return;
      writes_.DropQueued();
      if (writes_.writing()) {
        ending_ = status;
        return;
      }
      finished_ = true;
    }
    this->Finish(RecordFinish(status));
  }
  ChunkCall(ServerMetrics* metrics, const char* method) : metrics_(metrics), method_(method) {}

  // Called once, just before the call's Finish. The call is counted here, so the requests
  // metric has it before the client has its status.
  const grpc::Status& RecordFinish(const grpc::Status& status) {
    Count(CodeName(status));
    BeforeFinish();
    return status;
  }
  virtual void BeforeFinish() {}
  // Counts the call once: at Finish, or at OnDone (as UNKNOWN) if it never finished.
  void Count(const std::string& code) {
    if (!counted_.exchange(true)) metrics_->CountRequest(method_, code);
  }

  std::mutex mu_;
  WriteQueue writes_;
  bool finished_ = false;
  std::optional<grpc::Status> ending_;  // Finish with this once the write in flight is done.

 private:
  ServerMetrics* const metrics_;
  const char* const method_;  // For the requests metric: "Act", "Control".
  std::atomic<bool> counted_{false};
};

// Act: one request, num_samples responses, then OK. Owns itself until gRPC's OnDone; the
// request it queued points back at it weakly, so results for a call that is gone are dropped,
// and results for one that finished are ignored.
class ActCall final : public ChunkCall<grpc::ServerWriteReactor<grpc::ByteBuffer>>,
                      public ResultSink,
                      public std::enable_shared_from_this<ActCall> {
 public:
  using Base = ChunkCall<grpc::ServerWriteReactor<grpc::ByteBuffer>>;
  using Base::Count;
  using Base::EndAfterWrite;
  using Base::ending_;
  using Base::finished_;
  using Base::mu_;
  using Base::RecordFinish;
  using Base::writes_;

  ActCall(PolicyService* service, grpc::CallbackServerContext* context)
      : Base(&service->metrics(), "Act"), service_(service), context_(context) {}

  void Start(std::shared_ptr<ActCall> self, const grpc::ByteBuffer& bytes) {
    self_ = std::move(self);
    absl::Status status = service_->Identify(context_).status();
    if (status.ok()) status = service_->Admission();
    ActRequest request;
    if (status.ok()) status = ParseWireMessage(bytes, &request);
    absl::StatusOr<const ServedModel*> model =
        status.ok() ? service_->registry().Resolve(request.model()) : status;
    if (!model.ok()) return EndAfterWrite(ToGrpc(model.status()));
    model_ = *model;
    absl::StatusOr<std::shared_ptr<InferenceRequest>> parsed =
        ParseActRequest(request, *model_, service_->limits());
    if (!parsed.ok()) return EndAfterWrite(ToGrpc(parsed.status()));
    request_ = *std::move(parsed);
    request_->deadline = std::min(request_->deadline, DeadlineOf(context_));
    request_->sink = shared_from_this();
    timestamp_ns_ = request.observation().timestamp_ns();
    if (absl::Status s = model_->batcher->Submit(request_); !s.ok()) EndAfterWrite(ToGrpc(s));
  }

  void OnSample(const SampleResult& result) override {
    ActResponse response;
    FillActResponse(*model_, result, timestamp_ns_, 0, &response);
    const grpc::ByteBuffer* next;
    bool write_and_finish = false;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (finished_ || ending_.has_value()) return;  // Failing: the error goes out instead.
      ++delivered_;
      // The last chunk with nothing else in flight goes out with the trailers in one step
      // (no OnWriteDone round through gRPC's threads): the common single-sample Act.
      write_and_finish = delivered_ == request_->num_samples && !writes_.writing();
      if (write_and_finish) finished_ = true;
      next = writes_.Push(response);  // Kept until OnDone, as gRPC requires.
    }
    if (write_and_finish) {
      StartWriteAndFinish(next, grpc::WriteOptions(), RecordFinish(grpc::Status::OK));
    } else if (next != nullptr) {
      StartWrite(next);
    }
  }

  void OnFailure(const absl::Status& status) override { EndAfterWrite(ToGrpc(status)); }

  void OnWriteDone(bool ok) override {
    const grpc::ByteBuffer* next;
    std::optional<grpc::Status> finish;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (!ok) writes_.DropQueued();
      next = writes_.Pop();
      if (next == nullptr) {
        if (!ok) {
          finish =
              ending_.value_or(grpc::Status(grpc::StatusCode::CANCELLED, "the client went away"));
        } else if (ending_.has_value()) {
          finish = *ending_;
        } else if (delivered_ == request_->num_samples) {
          finish = grpc::Status::OK;
        }
      }
      if (finish.has_value()) {
        if (finished_) return;
        finished_ = true;
      }
    }
    if (next != nullptr) StartWrite(next);
    if (finish.has_value()) Finish(RecordFinish(*finish));
  }

  void OnCancel() override {
    const grpc::Status status = CancelledStatus(context_, arrival_);
    if (request_ != nullptr) {
      request_->cancelled = true;
      model_->batcher->Cancel(request_.get(), FromGrpc(status));  // Frees its queue slot.
    }
    EndAfterWrite(status);
  }

  void OnDone() override {
    // Counted at Finish already, unless it never ran.
    Count("UNKNOWN");
    self_.reset();  // May delete this: nothing may follow.
  }

 private:
  PolicyService* service_;
  grpc::CallbackServerContext* context_;
  const std::chrono::system_clock::time_point arrival_ = std::chrono::system_clock::now();
  std::shared_ptr<ActCall> self_;
  const ServedModel* model_ = nullptr;
  std::shared_ptr<InferenceRequest> request_;
  int64_t timestamp_ns_ = 0;
  int delivered_ = 0;  // Under mu_.
};

}  // namespace

// Control: reads a request, answers it, reads the next. One request is in flight at a time,
// so responses keep the requests' order and a slow robot link backs up into its own stream.
class ControlCall final
    : public ChunkCall<grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>>,
      public ResultSink,
      public std::enable_shared_from_this<ControlCall> {
 public:
  using Base = ChunkCall<grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>>;
  using Base::Count;
  using Base::EndAfterWrite;
  using Base::ending_;
  using Base::finished_;
  using Base::mu_;
  using Base::RecordFinish;
  using Base::writes_;

  ControlCall(PolicyService* service, grpc::CallbackServerContext* context)
      : Base(&service->metrics(), "Control"), service_(service), context_(context) {}

  void Start(std::shared_ptr<ControlCall> self) {
    self_ = std::move(self);
    absl::StatusOr<std::string> client = service_->Identify(context_);
    if (!client.ok()) return EndNow(ToGrpc(client.status()));
    if (absl::Status s = service_->Admission(); !s.ok()) return EndNow(ToGrpc(s));
    client_ = *std::move(client);
    // Refused when draining began after the admission check, or over the per-client limit.
    if (absl::Status s = service_->AddStream(self_, client_); !s.ok()) return EndNow(ToGrpc(s));
    holds_slot_ = true;
    registered_ = true;
    service_->metrics().active_streams().Increment();
    StartRead(&incoming_);
  }

  // The server is draining: end after the request in flight, or now when idle.
  void Drain() {
    EndWhenIdle(grpc::Status(grpc::StatusCode::UNAVAILABLE,
                             "the server is shutting down; reconnect to continue"));
  }

  void OnReadDone(bool ok) override {
    if (!ok) {  // The client closed its side (or the call broke): end once answered.
      EndWhenIdle(grpc::Status::OK);
      return;
    }
    const uint64_t index = next_index_++;
    auto fail = [&](const absl::Status& s) {
      EndNow(ToGrpc(absl::Status(s.code(), absl::StrCat("request ", index, ": ", s.message()))));
    };
    if (absl::Status s = ParseWireMessage(incoming_, &request_message_); !s.ok()) return fail(s);
    if (request_message_.observe_only()) {
      StartRead(&incoming_);
      return;
    }
    absl::StatusOr<const ServedModel*> model =
        service_->registry().Resolve(request_message_.model());
    if (!model.ok()) return fail(model.status());
    absl::StatusOr<std::shared_ptr<InferenceRequest>> parsed =
        ParseActRequest(request_message_, **model, service_->limits());
    if (!parsed.ok()) return fail(parsed.status());
    std::shared_ptr<InferenceRequest> request = *std::move(parsed);
    request->deadline = std::min(request->deadline, DeadlineOf(context_));
    request->sink = shared_from_this();
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (finished_ || ending_.has_value()) return;  // Draining or cancelled meanwhile.
      model_ = *model;
      request_ = request;
      request_index_ = index;
      timestamp_ns_ = request_message_.observation().timestamp_ns();
      delivered_ = 0;
    }
    if (absl::Status s = (*model)->batcher->Submit(request); !s.ok()) fail(s);
  }

  void OnSample(const SampleResult& result) override {
    ActResponse response;
    const grpc::ByteBuffer* next;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (finished_ || request_ == nullptr) return;
      FillActResponse(*model_, result, timestamp_ns_, request_index_, &response);
      ++delivered_;
      next = writes_.Push(response);
    }
    if (next != nullptr) StartWrite(next);
  }

  void OnFailure(const absl::Status& status) override {
    uint64_t index;
    {
      std::lock_guard<std::mutex> lock(mu_);
      index = request_index_;
    }
    EndNow(ToGrpc(
        absl::Status(status.code(), absl::StrCat("request ", index, ": ", status.message()))));
  }

  void OnWriteDone(bool ok) override {
    if (!ok) {
      {
        std::lock_guard<std::mutex> lock(mu_);
        writes_.DropQueued();
        writes_.Pop();
      }
      return EndNow(grpc::Status(grpc::StatusCode::CANCELLED, "the client went away"));
    }
    const grpc::ByteBuffer* next;
    std::optional<grpc::Status> finish;
    bool read = false;
    {
      std::lock_guard<std::mutex> lock(mu_);
      next = writes_.Pop();
      if (next == nullptr) {
        if (request_ != nullptr && delivered_ == request_->num_samples) {
          request_.reset();  // Answered: on to the next request.
        }
        if (request_ == nullptr) {
          if (ending_.has_value()) {
            if (finished_) return;
            finished_ = true;
            finish = *ending_;
          } else {
            read = true;
          }
        }
      }
    }
    if (next != nullptr) StartWrite(next);
    if (read) StartRead(&incoming_);
    if (finish.has_value()) Finish(RecordFinish(*finish));
  }

  void OnCancel() override { EndNow(CancelledStatus(context_, arrival_)); }

  void OnDone() override {
    BeforeFinish();  // Normally done already; this is in case Finish never ran.
    if (registered_) {
      service_->RemoveStream(this);
      service_->metrics().active_streams().Decrement();
    }
    // Counted at Finish already, unless it never ran.
    Count("UNKNOWN");
    self_.reset();  // May delete this: nothing may follow.
  }

 private:
  // Ends the stream once the request in flight is answered and written (now when idle).
  void EndWhenIdle(const grpc::Status& status) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (finished_ || ending_.has_value()) return;
      if (request_ != nullptr || writes_.writing()) {
        ending_ = status;
        return;
      }
      finished_ = true;
    }
    Finish(RecordFinish(status));
  }
  // Abandons the request in flight (its queue slot is freed, its running batch discards it)
  // and ends the stream, after the write in flight if any. Setting ending_ in the same
  // critical section keeps a concurrent OnReadDone from starting another request.
  void EndNow(const grpc::Status& status) {
    std::shared_ptr<InferenceRequest> abandoned;
    const ServedModel* model;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (finished_) return;
      abandoned = std::move(request_);
      model = model_;
      ending_ = status;
    }
    if (abandoned != nullptr) {
      abandoned->cancelled = true;
      model->batcher->Cancel(abandoned.get(), FromGrpc(status));
    }
    EndAfterWrite(status);
  }

  // The client's stream slot is given back as the stream finishes, before its status leaves,
  // so a client that has seen one stream end can open another at once.
  void BeforeFinish() override {
    if (holds_slot_.exchange(false)) service_->ReleaseStreamSlot(client_);
  }

  PolicyService* service_;
  grpc::CallbackServerContext* context_;
  const std::chrono::system_clock::time_point arrival_ = std::chrono::system_clock::now();
  std::shared_ptr<ControlCall> self_;
  bool registered_ = false;
  std::string client_;  // Identify's name; set before holds_slot_.
  std::atomic<bool> holds_slot_{false};
  grpc::ByteBuffer incoming_;   // The read buffer; parsed before the next read starts,
  ActRequest request_message_;  // into this.
  uint64_t next_index_ = 0;

  // Under mu_:
  const ServedModel* model_ = nullptr;
  std::shared_ptr<InferenceRequest> request_;  // In flight, or null.
  uint64_t request_index_ = 0;
  int64_t timestamp_ns_ = 0;
  int delivered_ = 0;
};

PolicyService::PolicyService(const ModelRegistry* registry, ServerMetrics* metrics,
                             RequestLimits limits, const Authenticator* auth)
    : registry_(registry), metrics_(metrics), limits_(limits), auth_(auth) {
  InstallParseLogCapture();  // Before any call is served (wire_messages.h says why).
}

absl::StatusOr<std::string> PolicyService::Identify(
    const grpc::CallbackServerContext* context) const {
  if (auth_ == nullptr) return absl::StrCat("client address ", PeerHost(context->peer()));
  absl::StatusOr<std::string> name = auth_->Authenticate(context->client_metadata());
  if (!name.ok()) return name.status();
  return absl::StrCat("client '", *name, "'");
}

absl::Status PolicyService::Admission() const {
  if (draining_) {
    return absl::UnavailableError("the server is shutting down; retry on another replica");
  }
  if (!ready_) return absl::UnavailableError("the server is warming up its models; retry shortly");
  return absl::OkStatus();
}

void PolicyService::BeginDrain() {
  {
    std::lock_guard<std::mutex> lock(streams_mu_);  // Ordered with AddStream's check.
    draining_ = true;
  }
  // Strong references taken under the lock and used outside it: Drain may run the call's
  // OnDone (which takes the lock) before returning.
  std::vector<std::shared_ptr<ControlCall>> open;
  {
    std::lock_guard<std::mutex> lock(streams_mu_);
    for (const auto& [call, weak] : streams_) {
      if (std::shared_ptr<ControlCall> strong = weak.lock()) open.push_back(std::move(strong));
    }
  }
  for (const auto& call : open) call->Drain();
}

absl::Status PolicyService::AddStream(const std::shared_ptr<ControlCall>& call,
                                      const std::string& client) {
  std::lock_guard<std::mutex> lock(streams_mu_);
  if (draining_) return Admission();
  int& open = streams_per_client_[client];
  if (limits_.max_streams_per_client > 0 && open >= limits_.max_streams_per_client) {
    const int held = open;
    if (held == 0) streams_per_client_.erase(client);
    return absl::ResourceExhaustedError(
        absl::StrCat(client, " already has ", held,
                     " open Control streams, the server's limit per client "
                     "(--max_streams_per_client); end one before opening another"));
  }
  ++open;
  streams_[call.get()] = call;
  return absl::OkStatus();
}

void PolicyService::ReleaseStreamSlot(const std::string& client) {
  std::lock_guard<std::mutex> lock(streams_mu_);
  auto it = streams_per_client_.find(client);
  if (it != streams_per_client_.end() && --it->second <= 0) streams_per_client_.erase(it);
}

int PolicyService::StreamsOf(const std::string& client) const {
  std::lock_guard<std::mutex> lock(streams_mu_);
  auto it = streams_per_client_.find(client);
  return it == streams_per_client_.end() ? 0 : it->second;
}

void PolicyService::RemoveStream(const ControlCall* call) {
  std::lock_guard<std::mutex> lock(streams_mu_);
  streams_.erase(call);
}

grpc::ServerWriteReactor<grpc::ByteBuffer>* PolicyService::Act(grpc::CallbackServerContext* context,
                                                               const grpc::ByteBuffer* request) {
  auto call = std::make_shared<ActCall>(this, context);
  call->Start(call, *request);
  return call.get();
}

grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* PolicyService::Control(
    grpc::CallbackServerContext* context) {
  auto call = std::make_shared<ControlCall>(this, context);
  call->Start(call);
  return call.get();
}

grpc::ServerUnaryReactor* PolicyService::GetModelInfo(grpc::CallbackServerContext* context,
                                                      const grpc::ByteBuffer* request,
                                                      grpc::ByteBuffer* response) {
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  grpc::Status status = grpc::Status::OK;
  diffclone::v1::GetModelInfoRequest parsed;
  if (absl::StatusOr<std::string> client = Identify(context); !client.ok()) {
    status = ToGrpc(client.status());
  } else if (absl::Status s = ParseWireMessage(*request, &parsed); !s.ok()) {
    status = ToGrpc(s);
  } else if (absl::StatusOr<const ServedModel*> model = registry_->Resolve(parsed.model());
             model.ok()) {
    *response = SerializeWireMessage(ModelInfoProto(**model));
  } else {
    status = ToGrpc(model.status());
  }
  metrics_->CountRequest("GetModelInfo", CodeName(status));
  reactor->Finish(status);
  return reactor;
}

grpc::ServerUnaryReactor* PolicyService::ListModels(grpc::CallbackServerContext* context,
                                                    const grpc::ByteBuffer* request,
                                                    grpc::ByteBuffer* response) {
  grpc::Status status = grpc::Status::OK;
  diffclone::v1::ListModelsRequest parsed;
  if (absl::StatusOr<std::string> client = Identify(context); !client.ok()) {
    status = ToGrpc(client.status());
  } else if (absl::Status s = ParseWireMessage(*request, &parsed); !s.ok()) {
    status = ToGrpc(s);
  } else {
    diffclone::v1::ListModelsResponse list;
    for (const auto& m : registry_->models()) *list.add_models() = ModelInfoProto(*m);
    *response = SerializeWireMessage(list);
  }
  metrics_->CountRequest("ListModels", CodeName(status));
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  reactor->Finish(status);
  return reactor;
}

}  // namespace diffclone::server
