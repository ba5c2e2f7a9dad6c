// PolicyClient: action chunks from a diffclone_server, for robot clients (the simulation's
// closed loop, a hardware client). One call sends one observation and returns one chunk; the
// robot executes its first execute_steps rows and asks again (docs/api.md).
//
// It wraps the generated stubs so that robot code sees no gRPC or protobuf message types
// except ModelInfo: errors come back as absl::Status with gRPC's code, and responses are
// checked before a robot acts on them.
//
//   auto client = PolicyClient::Create({.target = "localhost:50051", .seed = 7});
//   if (!client.ok()) ...
//   if (absl::Status s = (*client)->WaitForServing(absl::Seconds(60)); !s.ok()) ...
//   RgbImageView frame{.width = 640, .height = 480, .rgb = pixels};
//   absl::StatusOr<ActionChunk> chunk = (*client)->Act({.joint_positions = q, .image = frame});
//
// A PolicyClient is thread-safe; every call gets its own deadline (the options' timeout).
// Every struct member has a default member initializer, so designated initializers that leave
// some out stay clean under -Wextra (-Wmissing-field-initializers).
#ifndef DIFFCLONE_CLIENT_POLICY_CLIENT_H_
#define DIFFCLONE_CLIENT_POLICY_CLIENT_H_

#include <atomic>
#include <cstdint>
#include <future>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "client/connection.h"
#include "client/tls.h"
#include "diffclone/v1/policy.pb.h"

namespace diffclone::client {

namespace internal {
struct PolicyChannel;
}  // namespace internal

struct PolicyClientOptions {
  std::string target{};  // HOST:PORT, or any gRPC target URI ("dns:///policy:50051").
  std::string model{};   // Empty: the server's default model.
  // "" (the model's default), "ddpm" or "ddim", case-insensitive.
  std::string scheduler{};
  int num_inference_steps = 0;  // 0: the model's default.
  // DDIM's eta in [0, 1] for every call (ActRequest.eta); unset: the model's default.
  std::optional<float> eta{};
  // ActRequest.min_inference_steps of every call: the fewest steps the server may shorten a
  // call's schedule to when its latency_budget_ms would otherwise be missed (docs/api.md,
  // "Deadlines and priorities"). 0: never shortened.
  int min_inference_steps = 0;
  // Seed of the sampling noise. When set, the i-th Act or ActAsync call of this client (i from
  // 0, in call order) uses seed + i, so a run with the same observations is reproduced
  // exactly. Unset: the server draws a seed per call and reports it in ActionChunk::seed.
  std::optional<uint64_t> seed{};
  // The deadline of each call. A chunk that arrives later is useless to a robot, so calls
  // fail with DEADLINE_EXCEEDED instead of waiting.
  absl::Duration timeout = absl::Seconds(10);
  // TLS or mutual TLS to the server (client/tls.h); all unset: plaintext.
  ClientTlsOptions tls{};
  // For a server run with --auth_tokens (docs/api.md, "Authentication"): every call, health
  // checks included, carries "authorization: Bearer TOKEN". Give the token, or a file that
  // holds it (token_file, --token_file: read by Create, see client/connection.h), not both.
  // Use TLS with it: over plaintext anyone on the path can read the token.
  std::string bearer_token{};
  std::string token_file{};
  // The channel's load balancing: "" (gRPC's default, pick_first: one connection, to the
  // first address that answers), "pick_first", or "round_robin": a connection to every
  // address the target resolves to, each call (each Control stream) on the next. With
  // "dns:///policy-headless:50051" a client then uses every pod of a Kubernetes headless
  // Service.
  std::string load_balancing{};
};

// An 8-bit RGB image, not owned: rows top to bottom, 3 bytes per pixel, no padding
// (sim::Frame's layout). It is sent raw, so the server decodes nothing; it resizes and crops
// any size as the model was trained.
struct RgbImageView {
  int width = 0;
  int height = 0;
  std::span<const uint8_t> rgb{};  // height * width * 3 bytes.
};

// One observation, not owned: Act reads it before returning, ActAsync and ControlStream::Send
// copy it before returning. Set exactly one of `image`, `encoded_image` and `embedding`.
struct Observation {
  std::span<const double> joint_positions{};  // Radians: the model's joint_dim values.
  std::optional<RgbImageView> image{};
  // A JPEG or PNG file's bytes: a tenth of raw RGB's size, for robots on a real network. The
  // server decodes it (INVALID_ARGUMENT naming observation.image when it cannot).
  std::span<const uint8_t> encoded_image{};
  // A precomputed image embedding (the model's embedding_dim floats) instead of the image:
  // for models without an encoder (ModelInfo::has_encoder) and clients that run it themselves.
  std::span<const float> embedding{};
  // Continuing the motion (docs/api.md): the targets the robot executes from this
  // observation's tick on while the chunk is computed, rows of action_dim absolute targets
  // (rad), row 0 for the observation's tick (ChunkExecutor::PrefixFor). The chunk's first rows
  // then equal them and the later ones continue from them. The last soft_overlap_steps of the
  // rows are only a guide, with a weight that decays to zero. Empty: an independent chunk.
  std::span<const float> prefix_actions{};
  int soft_overlap_steps = 0;
  // The call's queue priority, 0 to 9 (ActRequest.priority: a higher one is served first;
  // ChunkExecutor::PriorityFor says how urgent the robot's call is).
  int priority = 0;
  // How long after the server receives it the chunk is still useful (ActRequest's field of
  // this name; ChunkExecutor::BudgetMsFor); 0: the call's timeout only.
  int latency_budget_ms = 0;
};

// One action chunk, checked: actions.size() == horizon * action_dim.
struct ActionChunk {
  int horizon = 0;     // Rows (time steps).
  int action_dim = 0;  // Joint targets per row.
  // How many rows to execute before asking again (receding horizon).
  int execute_steps = 0;
  std::vector<float> actions{};  // horizon x action_dim absolute joint targets (rad), row-major.
  uint64_t seed = 0;             // The seed the server sampled with: reproduces this chunk.
  int batch_size = 0;            // Samples, across all clients, in the batch that computed it.
  double server_total_ms = 0;    // The server's time from arrival to the chunk being ready.
  double latency_ms = 0;         // Round trip measured by the client: server_total_ms + network.
  std::string model{};           // The model that computed it.

  // The target of `joint` at `step` (no bounds check beyond the vector's).
  float at(int step, int joint) const { return actions[step * action_dim + joint]; }
};

class ControlStream;

class PolicyClient {
 public:
  // Checks the options (INVALID_ARGUMENT names the option) and makes the channel. It does not
  // connect: a server that is down shows up as UNAVAILABLE on the first call, or use
  // WaitForServing.
  static absl::StatusOr<std::unique_ptr<PolicyClient>> Create(const PolicyClientOptions& options);
  ~PolicyClient();
  PolicyClient(const PolicyClient&) = delete;
  PolicyClient& operator=(const PolicyClient&) = delete;

  // Polls the standard health service (grpc.health.v1) until it reports SERVING for
  // diffclone.v1.Policy: the server reports NOT_SERVING while it loads and warms up its models,
  // which takes seconds. DEADLINE_EXCEEDED, with the last answer, when `timeout` passes first;
  // UNIMPLEMENTED at once when the target has no health service.
  absl::Status WaitForServing(absl::Duration timeout);

  // The options' model: dimensions, horizon, execute steps, scheduler defaults.
  absl::StatusOr<v1::ModelInfo> GetModelInfo();

  // One chunk for `observation` (Act with num_samples = 1). Errors: the server's status with
  // its code (INVALID_ARGUMENT names the field, e.g. observation.joint_positions), prefixed
  // with "Act on TARGET: "; INTERNAL naming the field when the response is malformed.
  absl::StatusOr<ActionChunk> Act(const Observation& observation);

  // Act on another thread, so a robot can ask for its next chunk while it executes the
  // current one. The observation is copied (and the seed taken) before this returns. Calls may
  // overlap; each is independent. The future waits for the call when destroyed (std::async's
  // rule), which the options' timeout bounds; the call may outlive the client.
  std::future<absl::StatusOr<ActionChunk>> ActAsync(const Observation& observation);

  // A Control stream for a closed-loop session (see ControlStream). It opens on its first Send.
  std::unique_ptr<ControlStream> OpenControl();

  const PolicyClientOptions& options() const { return options_; }

 private:
  friend class ControlStream;
  using Channel = internal::PolicyChannel;  // The channel and stubs, shared with calls in flight.

  PolicyClient(const PolicyClientOptions& options, v1::Scheduler scheduler,
               std::shared_ptr<const Channel> channel);
  // The request for `observation` with the options' settings and the next seed.
  absl::StatusOr<v1::ActRequest> MakeRequest(const Observation& observation);
  // The call itself, for Act and ActAsync's thread (which holds `channel`).
  static absl::StatusOr<ActionChunk> RunAct(const Channel& channel, const v1::ActRequest& request);

  PolicyClientOptions options_;
  v1::Scheduler scheduler_;  // options_.scheduler, parsed.
  std::shared_ptr<const Channel> channel_;
  std::atomic<uint64_t> next_request_{0};  // Counts Act/ActAsync calls, for the seed.
};

// A closed-loop session on one Control stream: the server answers the stream's requests one at
// a time, in order, so a robot that asks while the previous answer is still coming never has
// its chunks overtake each other, and the server keeps one stream per robot instead of a call
// per chunk. Send returns at once; its future holds the chunk (checked as Act's are) or the
// error. Every request has the options' timeout: one not answered in time cancels the stream
// (DEADLINE_EXCEEDED for it and any behind it). A stream that ends or breaks (the server
// restarting, draining, refusing a request) fails what was in flight, and the next Send opens
// a new stream, so a robot rides out a server restart by carrying on sending.
//
// Send must not be called from two threads at once; the futures may be waited on anywhere.
// Destroying the stream cancels it: pending futures get CANCELLED.
class ControlStream {
 public:
  ~ControlStream();
  ControlStream(const ControlStream&) = delete;
  ControlStream& operator=(const ControlStream&) = delete;

  std::future<absl::StatusOr<ActionChunk>> Send(const Observation& observation);

  // Streams opened so far (1 after the first Send; more after breaks).
  int streams_opened() const;

 private:
  friend class PolicyClient;
  struct State;
  explicit ControlStream(PolicyClient* client);

  PolicyClient* client_;
  std::shared_ptr<State> state_;
};

}  // namespace diffclone::client

#endif  // DIFFCLONE_CLIENT_POLICY_CLIENT_H_
