// Server reflection's list_services over a generic call: the reflection service has no
// generated stub in Debian's gRPC packages, so the request is hand-encoded
// (ServerReflectionRequest{list_services: ""}: field 7, an empty string).
#ifndef DIFFCLONE_TESTS_REFLECTION_CALL_H_
#define DIFFCLONE_TESTS_REFLECTION_CALL_H_

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

namespace diffclone::testing {

// The call's status; the raw response (which names the services) in *response. `context`
// carries the caller's deadline and metadata. A step that fails is a test failure.
inline grpc::Status ListServices(const std::shared_ptr<grpc::Channel>& channel,
                                 grpc::ClientContext* context, std::string* response) {
  grpc::GenericStub generic(channel);
  grpc::CompletionQueue cq;
  auto call = generic.PrepareCall(
      context, "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo", &cq);
  auto step = [&](intptr_t tag) {
    void* got = nullptr;
    bool ok = false;
    return cq.Next(&got, &ok) && got == reinterpret_cast<void*>(tag) && ok;
  };
  call->StartCall(reinterpret_cast<void*>(1));
  EXPECT_TRUE(step(1));
  const char request[] = {0x3a, 0x00};
  grpc::Slice slice(request, sizeof(request));
  call->Write(grpc::ByteBuffer(&slice, 1), reinterpret_cast<void*>(2));
  EXPECT_TRUE(step(2));
  grpc::ByteBuffer in;
  call->Read(&in, reinterpret_cast<void*>(3));
  if (step(3)) {
    std::vector<grpc::Slice> slices;
    EXPECT_TRUE(in.Dump(&slices).ok());
    for (const grpc::Slice& s : slices) {
      response->append(reinterpret_cast<const char*>(s.begin()), s.size());
    }
  }
  call->WritesDone(reinterpret_cast<void*>(4));
  step(4);
  grpc::Status status;
  call->Finish(&status, reinterpret_cast<void*>(5));
  EXPECT_TRUE(step(5));
  return status;
}

}  // namespace diffclone::testing

#endif  // DIFFCLONE_TESTS_REFLECTION_CALL_H_
