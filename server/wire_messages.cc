#include "server/wire_messages.h"

#include <cstdint>
#include <mutex>
#include <vector>

#include <google/protobuf/descriptor.h>
#include <google/protobuf/io/coded_stream.h>
#include <google/protobuf/stubs/logging.h>
#include <google/protobuf/wire_format_lite.h>
#include <grpcpp/impl/codegen/proto_utils.h>
#include <grpcpp/support/proto_buffer_reader.h>

#include "absl/strings/str_cat.h"

namespace diffclone::server {
namespace {

using google::protobuf::Descriptor;
using google::protobuf::FieldDescriptor;
using google::protobuf::internal::WireFormatLite;
using google::protobuf::io::CodedInputStream;

// Protobuf's default nesting limit for parsing.
constexpr int kMaxDepth = 100;

// ---------------------------------------------------------------------------------------------
// Protobuf's log lines during a parse (its only report of invalid UTF-8) are caught here, into
// the parsing thread's buffer, instead of reaching stderr once per bad request.

thread_local std::string* parse_log = nullptr;
google::protobuf::LogHandler* previous_log_handler = nullptr;

void LogHandler(google::protobuf::LogLevel level, const char* filename, int line,
                const std::string& message) {
  if (parse_log != nullptr && level != google::protobuf::LOGLEVEL_FATAL) {
    if (parse_log->empty()) *parse_log = message;
    return;
  }
  if (previous_log_handler != nullptr) previous_log_handler(level, filename, line, message);
}

// "String field 'diffclone.v1.ActRequest.model' contains invalid UTF-8 data when parsing a
// protocol buffer. Use the 'bytes' ..." -> "string field 'diffclone.v1.ActRequest.model'
// contains invalid UTF-8 data".
std::string Reason(std::string log) {
  if (const size_t when = log.find(" when parsing"); when != std::string::npos) log.resize(when);
  if (!log.empty() && log[0] >= 'A' && log[0] <= 'Z')
    log[0] = static_cast<char>(log[0] - 'A' + 'a');
  return log;
}

// ---------------------------------------------------------------------------------------------
// The wire-format walk.

int FixedWidth(const FieldDescriptor& field) {
  switch (field.type()) {
    case FieldDescriptor::TYPE_FLOAT:
    case FieldDescriptor::TYPE_FIXED32:
    case FieldDescriptor::TYPE_SFIXED32:
      return 4;
    case FieldDescriptor::TYPE_DOUBLE:
    case FieldDescriptor::TYPE_FIXED64:
    case FieldDescriptor::TYPE_SFIXED64:
      return 8;
    default:
      return 0;
  }
}

std::string WalkMessage(const uint8_t* data, int size, int base, const Descriptor& descriptor,
                        const std::string& prefix, int depth) {
  if (depth > kMaxDepth) {
    return absl::StrCat(prefix, " at byte ", base, ": nested deeper than ", kMaxDepth);
  }
  CodedInputStream in(data, size);
  while (in.CurrentPosition() < size) {
    const int at = base + in.CurrentPosition();
    const uint32_t tag = in.ReadTag();
    const int number = WireFormatLite::GetTagFieldNumber(tag);
    if (tag == 0 || number == 0) {
      return absl::StrCat(prefix.empty() ? "" : prefix + ": ", "byte ", at,
                          " does not start a valid field tag");
    }
    const FieldDescriptor* field = descriptor.FindFieldByNumber(number);
    const std::string name = absl::StrCat(prefix, prefix.empty() ? "" : ".",
                                          field != nullptr ? field->name() : "unknown field");
    const std::string where = absl::StrCat(name, " (field ", number, ") at byte ", at);
    switch (WireFormatLite::GetTagWireType(tag)) {
      case WireFormatLite::WIRETYPE_VARINT: {
        uint64_t value;
        if (!in.ReadVarint64(&value)) return where + ": a truncated or overlong varint";
        break;
      }
      case WireFormatLite::WIRETYPE_FIXED64: {
        uint64_t value;
        if (!in.ReadLittleEndian64(&value)) return where + ": fewer than 8 bytes left";
        break;
      }
      case WireFormatLite::WIRETYPE_FIXED32: {
        uint32_t value;
        if (!in.ReadLittleEndian32(&value)) return where + ": fewer than 4 bytes left";
        break;
      }
      case WireFormatLite::WIRETYPE_LENGTH_DELIMITED: {
        uint32_t length;
        if (!in.ReadVarint32(&length)) return where + ": a truncated length";
        const int start = in.CurrentPosition();
        if (length > static_cast<uint32_t>(size - start)) {
          return absl::StrCat(where, ": its length ", length, " runs past the end (", size - start,
                              " bytes left)");
        }
        if (field != nullptr && field->type() == FieldDescriptor::TYPE_MESSAGE) {
          std::string fault = WalkMessage(data + start, static_cast<int>(length), base + start,
                                          *field->message_type(), name, depth + 1);
          if (!fault.empty()) return fault;
        } else if (field != nullptr && field->is_packable() && FixedWidth(*field) > 0 &&
                   length % FixedWidth(*field) != 0) {
          return absl::StrCat(where, ": ", length, " bytes of packed values ", FixedWidth(*field),
                              " bytes wide");
        }
        in.Skip(static_cast<int>(length));
        break;
      }
      case WireFormatLite::WIRETYPE_START_GROUP:
        if (!WireFormatLite::SkipField(&in, tag)) return where + ": a group that never ends";
        break;
      case WireFormatLite::WIRETYPE_END_GROUP:
        return where + ": the end of a group that never began";
      default:
        return absl::StrCat(where, ": wire type ", WireFormatLite::GetTagWireType(tag),
                            ", which does not exist");
    }
  }
  return "";
}

}  // namespace

void InstallParseLogCapture() {
  static std::once_flag once;
  std::call_once(once, [] { previous_log_handler = google::protobuf::SetLogHandler(&LogHandler); });
}

std::string FindWireFault(const std::string& bytes, const Descriptor& descriptor) {
  return WalkMessage(reinterpret_cast<const uint8_t*>(bytes.data()), static_cast<int>(bytes.size()),
                     0, descriptor, "", 0);
}

absl::Status ParseWireMessage(const grpc::ByteBuffer& bytes, google::protobuf::Message* message) {
  InstallParseLogCapture();
  message->Clear();
  // Parsed in place over the buffer's slices, as gRPC's own deserializer does; the bytes are
  // gathered into one string only for a request that does not parse, to say where it breaks.
  grpc::ByteBuffer view(bytes);  // A reference to the same slices, for the non-const reader.
  grpc::ProtoBufferReader reader(&view);
  std::string log;
  parse_log = &log;
  const bool parsed = message->ParseFromZeroCopyStream(&reader) && reader.status().ok();
  parse_log = nullptr;
  if (parsed) return absl::OkStatus();
  std::vector<grpc::Slice> slices;
  std::string data;
  if (bytes.Dump(&slices).ok()) {
    for (const grpc::Slice& s : slices)
      data.append(reinterpret_cast<const char*>(s.begin()), s.size());
  }
  const size_t size = data.size();
  std::string reason = FindWireFault(data, *message->GetDescriptor());
  if (reason.empty()) reason = log.empty() ? "protobuf gives no reason" : Reason(log);
  message->Clear();
  return absl::InvalidArgumentError(absl::StrCat(
      "the request is not a valid ", message->GetTypeName(), " (", size, " bytes): ", reason));
}

grpc::ByteBuffer SerializeWireMessage(const google::protobuf::Message& message) {
  // gRPC's own serializer: straight into the buffer's slices, no intermediate string.
  grpc::ByteBuffer bytes;
  bool own_buffer;
  grpc::SerializationTraits<google::protobuf::Message>::Serialize(message, &bytes, &own_buffer)
      .IgnoreError();  // Fails only for a message over 2 GB, which no response is.
  return bytes;
}

}  // namespace diffclone::server
