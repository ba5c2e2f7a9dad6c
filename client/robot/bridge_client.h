// diffclone_robot's side of the RobotBridge service (proto/diffclone/v1/robot_bridge.proto):
// the robot's info and state, and a session that streams joint targets.
#ifndef DIFFCLONE_CLIENT_ROBOT_BRIDGE_CLIENT_H_
#define DIFFCLONE_CLIENT_ROBOT_BRIDGE_CLIENT_H_

#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "diffclone/v1/robot_bridge.grpc.pb.h"

namespace diffclone::robot {

// One session of StreamTargets. Write is for the control loop's thread; Cancel may come from
// any thread (the watchdog).
class TargetSession {
 public:
  ~TargetSession();  // Cancels the stream if it was not finished.

  // False when the stream is over: the bridge ended the session or it broke; Finish says why.
  bool Write(std::span<const double> targets, uint64_t sequence, bool holding);
  // Closes our side and returns the bridge's summary, or its error.
  absl::StatusOr<v1::StreamTargetsSummary> Finish();
  void Cancel();  // The bridge sees the stream break and holds the arm.

 private:
  friend class BridgeClient;
  TargetSession() = default;

  grpc::ClientContext context_;
  v1::StreamTargetsSummary summary_;
  std::unique_ptr<grpc::ClientWriter<v1::JointTargets>> writer_;
  std::string target_;
  uint32_t hold_after_ms_ = 0;
  bool first_ = true;
  bool finished_ = false;
};

class BridgeClient {
 public:
  // `credentials` null: plaintext. Does not connect: the first call does.
  static absl::StatusOr<std::unique_ptr<BridgeClient>> Create(
      const std::string& target, std::shared_ptr<grpc::ChannelCredentials> credentials = nullptr);

  // Waits up to `timeout` for the bridge to answer.
  absl::StatusOr<v1::RobotInfo> GetRobotInfo(absl::Duration timeout);
  absl::StatusOr<v1::RobotState> GetState(bool with_image, absl::Duration timeout);
  // A new session; `hold_after` is the bridge's watchdog for it.
  std::unique_ptr<TargetSession> OpenSession(absl::Duration hold_after);

  const std::string& target() const { return target_; }

 private:
  BridgeClient() = default;
  std::string target_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::RobotBridge::Stub> stub_;
};

}  // namespace diffclone::robot

#endif  // DIFFCLONE_CLIENT_ROBOT_BRIDGE_CLIENT_H_
