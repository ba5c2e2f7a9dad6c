// A gRPC call with raw bytes for messages, over a generic stub: what a client with a broken
// serializer, or no protobuf at all, sends. Any method shape works on the wire as a stream: a
// unary or server-streaming call is one message, then the half-close.
#ifndef DIFFCLONE_TESTS_RAW_CALL_H_
#define DIFFCLONE_TESTS_RAW_CALL_H_

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

namespace diffclone::testing {

struct RawCallResult {
  grpc::Status status;
  std::vector<std::string> responses;  // Each response's bytes, in order.
};

// Calls `method` ("/package.Service/Method") on `channel`, writing `messages` one by one (it
// stops writing when the server has ended the call), half-closing, then reading every response
// and the status. `context` carries the caller's deadline and metadata. A step of the call
// that fails in the client's completion queue is a test failure.
inline RawCallResult RawCall(const std::shared_ptr<grpc::Channel>& channel,
                             grpc::ClientContext* context, const std::string& method,
                             const std::vector<std::string>& messages) {
  grpc::GenericStub generic(channel);
  grpc::CompletionQueue cq;
  std::unique_ptr<grpc::GenericClientAsyncReaderWriter> call =
      generic.PrepareCall(context, method, &cq);
  intptr_t next_tag = 1;
  // Runs one operation to completion: whether it succeeded.
  auto step = [&](auto&& start) {
    const intptr_t tag = next_tag++;
    start(reinterpret_cast<void*>(tag));
    void* got = nullptr;
    bool ok = false;
    EXPECT_TRUE(cq.Next(&got, &ok)) << method;
    EXPECT_EQ(got, reinterpret_cast<void*>(tag)) << method;
    return ok;
  };
  RawCallResult result;
  bool open = step([&](void* tag) { call->StartCall(tag); });
  for (const std::string& message : messages) {
    if (!open) break;
    grpc::Slice slice(message);
    grpc::ByteBuffer buffer(&slice, 1);
    open = step([&](void* tag) { call->Write(buffer, tag); });
  }
  if (open) step([&](void* tag) { call->WritesDone(tag); });
  while (true) {
    grpc::ByteBuffer in;
    if (!step([&](void* tag) { call->Read(&in, tag); })) break;
    std::vector<grpc::Slice> slices;
    EXPECT_TRUE(in.Dump(&slices).ok());
    std::string bytes;
    for (const grpc::Slice& s : slices)
      bytes.append(reinterpret_cast<const char*>(s.begin()), s.size());
    result.responses.push_back(std::move(bytes));
  }
  EXPECT_TRUE(step([&](void* tag) { call->Finish(&result.status, tag); })) << method;
  cq.Shutdown();
  void* ignored_tag;
  bool ignored_ok;
  while (cq.Next(&ignored_tag, &ignored_ok)) {
  }
  return result;
}

}  // namespace diffclone::testing

#endif  // DIFFCLONE_TESTS_RAW_CALL_H_
