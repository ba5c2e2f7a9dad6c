// The service's messages as they cross the wire. The Policy handlers take raw bytes
// (grpc::ByteBuffer) and parse them here, because gRPC 1.51's callback API answers a request
// it cannot parse with UNIMPLEMENTED and no message (a unary or server-streaming call), or reads
// it as the client's half-close (a Control stream, which then ended OK with no answer). A robot
// must instead learn that, and where, its request is broken.
#ifndef DIFFCLONE_SERVER_WIRE_MESSAGES_H_
#define DIFFCLONE_SERVER_WIRE_MESSAGES_H_

#include <string>

#include <google/protobuf/message.h>
#include <grpcpp/support/byte_buffer.h>

#include "absl/status/status.h"

namespace diffclone::server {

// Parses `bytes` into `message` (cleared first). INVALID_ARGUMENT when they are not a valid
// encoding of it, with the message's type, the size, and where the encoding breaks: the field
// path and byte offset of malformed wire format (a bad tag, a truncated number, a length past
// the end), or the string field holding invalid UTF-8. Protobuf's own log line for invalid
// UTF-8 goes into that message instead of the server's log, so a client sending bad strings
// cannot flood it.
absl::Status ParseWireMessage(const grpc::ByteBuffer& bytes, google::protobuf::Message* message);

// Where `bytes` stop being valid wire format for `descriptor`'s message, walking nested
// messages by their declared types: "" when the whole encoding is well formed (unknown fields
// included), else e.g. "observation.image (field 2) at byte 14: its length 9000 runs past the
// end". Does not check UTF-8. Used by ParseWireMessage; exposed for its tests.
std::string FindWireFault(const std::string& bytes, const google::protobuf::Descriptor& descriptor);

// Installs the protobuf log handler that ParseWireMessage relies on. Protobuf's SetLogHandler
// is not thread-safe, so the service calls this once while it is built, before it serves;
// ParseWireMessage calls it too (a no-op after the first time).
void InstallParseLogCapture();

// `message` serialized for a write.
grpc::ByteBuffer SerializeWireMessage(const google::protobuf::Message& message);

}  // namespace diffclone::server

#endif  // DIFFCLONE_SERVER_WIRE_MESSAGES_H_
