#include "client/robot/bridge_client.h"

#include <chrono>

#include "absl/strings/str_cat.h"

namespace diffclone::robot {

namespace {

absl::Status CallError(const char* call, const std::string& target, const grpc::Status& s) {
  return absl::Status(static_cast<absl::StatusCode>(s.error_code()),
                      absl::StrCat("RobotBridge.", call, " on ", target, ": ", s.error_message()));
}

void SetDeadline(grpc::ClientContext* context, absl::Duration timeout) {
  context->set_deadline(std::chrono::system_clock::now() + absl::ToChronoNanoseconds(timeout));
}

}  // namespace

absl::StatusOr<std::unique_ptr<BridgeClient>> BridgeClient::Create(
    const std::string& target, std::shared_ptr<grpc::ChannelCredentials> credentials) {
  if (target.empty()) return absl::InvalidArgumentError("bridge: empty; give HOST:PORT");
  grpc::ChannelArguments args;
  // A bridge that restarts should be found again within a second, not gRPC's 120 s.
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, 1000);
  auto client = std::unique_ptr<BridgeClient>(new BridgeClient());
  client->target_ = target;
  client->channel_ = grpc::CreateCustomChannel(
      target, credentials != nullptr ? credentials : grpc::InsecureChannelCredentials(), args);
  client->stub_ = v1::RobotBridge::NewStub(client->channel_);
  return client;
}

absl::StatusOr<v1::RobotInfo> BridgeClient::GetRobotInfo(absl::Duration timeout) {
  grpc::ClientContext context;
  context.set_wait_for_ready(true);  // The bridge may still be starting.
  SetDeadline(&context, timeout);
  v1::RobotInfo info;
  if (grpc::Status s = stub_->GetRobotInfo(&context, {}, &info); !s.ok()) {
    return CallError("GetRobotInfo", target_, s);
  }
  return info;
}

absl::StatusOr<v1::RobotState> BridgeClient::GetState(bool with_image, absl::Duration timeout) {
  grpc::ClientContext context;
  SetDeadline(&context, timeout);
  v1::GetStateRequest request;
  request.set_with_image(with_image);
  v1::RobotState state;
  if (grpc::Status s = stub_->GetState(&context, request, &state); !s.ok()) {
    return CallError("GetState", target_, s);
  }
  return state;
}

std::unique_ptr<TargetSession> BridgeClient::OpenSession(absl::Duration hold_after) {
  auto session = std::unique_ptr<TargetSession>(new TargetSession());
  session->target_ = target_;
  session->hold_after_ms_ = static_cast<uint32_t>(absl::ToInt64Milliseconds(hold_after));
  session->writer_ = stub_->StreamTargets(&session->context_, &session->summary_);
  return session;
}

TargetSession::~TargetSession() {
  if (!finished_) {
    context_.TryCancel();
    (void)writer_->Finish();
  }
}

bool TargetSession::Write(std::span<const double> targets, uint64_t sequence, bool holding) {
  v1::JointTargets message;
  message.mutable_positions()->Add(targets.begin(), targets.end());
  message.set_sequence(sequence);
  message.set_timestamp_ns(std::chrono::duration_cast<std::chrono::nanoseconds>(
                               std::chrono::steady_clock::now().time_since_epoch())
                               .count());
  if (first_) message.set_hold_after_ms(hold_after_ms_);
  message.set_holding(holding);
  first_ = false;
  return writer_->Write(message);
}

absl::StatusOr<v1::StreamTargetsSummary> TargetSession::Finish() {
  (void)writer_->WritesDone();
  const grpc::Status s = writer_->Finish();
  finished_ = true;
  if (!s.ok()) return CallError("StreamTargets", target_, s);
  return summary_;
}

void TargetSession::Cancel() { context_.TryCancel(); }

}  // namespace diffclone::robot
