// Every conversion between the server and its API (diffclone.v1): requests in, responses and
// model descriptions out. Nothing else in server/ builds or reads these messages field by
// field, so a new field is an edit here (and in the proto).
#ifndef DIFFCLONE_SERVER_PROTO_CONVERSIONS_H_
#define DIFFCLONE_SERVER_PROTO_CONVERSIONS_H_

#include <cstdint>
#include <memory>

#include "absl/status/statusor.h"
#include "diffclone/v1/policy.pb.h"
#include "server/inference_request.h"
#include "server/model_registry.h"
#include "server/request_limits.h"

namespace diffclone::server {

// ActRequest -> InferenceRequest (the batcher's), with every check a request can fail: against
// `model` and `limits`, then the policy's own (Policy::ResolveSampling). Unset seeds are drawn
// here (reported back in every response). Errors are INVALID_ARGUMENT and name the field, so a
// robot's developer can fix the client from the message alone. The caller sets arrival,
// deadline and sink.
absl::StatusOr<std::shared_ptr<InferenceRequest>> ParseActRequest(
    const diffclone::v1::ActRequest& request, const ServedModel& model,
    const RequestLimits& limits);

// One sample's chunk of `request` as the response that carries it. `timestamp_ns` echoes the
// observation's; `request_index` counts a Control stream's requests (0 for Act).
void FillActResponse(const ServedModel& model, const SampleResult& result, int64_t timestamp_ns,
                     uint64_t request_index, diffclone::v1::ActResponse* out);

// What GetModelInfo and ListModels answer for `model`.
diffclone::v1::ModelInfo ModelInfoProto(const ServedModel& model);

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_PROTO_CONVERSIONS_H_
