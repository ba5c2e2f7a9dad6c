// Server reflection's list_services over a raw call (tests/raw_call.h): the reflection service
// has no generated stub in Debian's gRPC packages, so the request is hand-encoded
// (ServerReflectionRequest{list_services: ""}: field 7, an empty string).
#ifndef DIFFCLONE_TESTS_REFLECTION_CALL_H_
#define DIFFCLONE_TESTS_REFLECTION_CALL_H_

#include <memory>
#include <string>

#include "tests/raw_call.h"

namespace diffclone::testing {

inline constexpr char kReflectionMethod[] =
    "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo";

// The call's status; the raw responses (which name the services), one after the other, in
// *response. `context` carries the caller's deadline and metadata.
inline grpc::Status ListServices(const std::shared_ptr<grpc::Channel>& channel,
                                 grpc::ClientContext* context, std::string* response) {
  RawCallResult result = RawCall(channel, context, kReflectionMethod, {std::string("\x3a\x00", 2)});
  for (const std::string& r : result.responses) *response += r;
  return result.status;
}

}  // namespace diffclone::testing

#endif  // DIFFCLONE_TESTS_REFLECTION_CALL_H_
