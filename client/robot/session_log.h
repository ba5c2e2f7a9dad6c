// Every diffclone_robot session is recorded: one JSON object per line (the header with the
// options, robot and model; one line per tick with the joint state, the target sent and where
// it came from; the policy calls; events such as the server lost and back; the summary), and
// optionally the JPEG frames sent to the server. Lines are flushed as they are written, so a
// session that ends in a crash still leaves its record up to the last tick.
#ifndef DIFFCLONE_CLIENT_ROBOT_SESSION_LOG_H_
#define DIFFCLONE_CLIENT_ROBOT_SESSION_LOG_H_

#include <cstdint>
#include <fstream>
#include <memory>
#include <string>
#include <string_view>

#include <nlohmann/json.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace diffclone::robot {

class SessionLog {
 public:
  // Creates DIR (and DIR/frames when `frames`), and DIR/session.jsonl. Errors name the path.
  static absl::StatusOr<std::unique_ptr<SessionLog>> Create(const std::string& dir, bool frames);

  // Writes {"type": TYPE, ...fields}. The first error sticks and is returned by status().
  void Write(const std::string& type, nlohmann::json fields);
  // DIR/frames/TICK.jpg, when frames were asked for.
  void SaveFrame(int64_t tick, std::string_view jpeg);

  absl::Status status() const { return status_; }
  const std::string& dir() const { return dir_; }
  std::string path() const { return dir_ + "/session.jsonl"; }

 private:
  SessionLog() = default;
  std::string dir_;
  bool frames_ = false;
  std::ofstream out_;
  absl::Status status_;
};

}  // namespace diffclone::robot

#endif  // DIFFCLONE_CLIENT_ROBOT_SESSION_LOG_H_
