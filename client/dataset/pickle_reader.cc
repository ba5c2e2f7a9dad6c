#include "client/dataset/pickle_reader.h"

#include <algorithm>
#include <bit>
#include <cstring>
#include <unordered_map>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/escaping.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/dataset/pickle_globals.h"
#include "client/dataset/pickle_opcodes.h"
#include "client/dataset/read_file.h"
#include "common/status_macros.h"

namespace diffclone::dataset {
namespace {

using Kind = PickleValue::Kind;

// Names from the file, quoted safely into an error (they may hold anything).
std::string Printable(absl::string_view text) {
  constexpr size_t kMax = 120;
  std::string escaped = absl::CHexEscape(text.substr(0, kMax));
  if (text.size() > kMax) escaped += "...";
  return escaped;
}

class Machine {
 public:
  Machine(absl::string_view source, absl::string_view bytes, PickleArena& arena)
      : source_(source), bytes_(bytes), arena_(arena) {}

  absl::StatusOr<const PickleValue*> Run() {
    if (bytes_.size() < 2 ||
        static_cast<PickleOp>(static_cast<uint8_t>(bytes_[0])) != PickleOp::kProto ||
        static_cast<uint8_t>(bytes_[1]) < 2 || static_cast<uint8_t>(bytes_[1]) > 5) {
      return absl::InvalidArgumentError(absl::StrCat(
          source_, ": cannot read: not a pickle of protocol 2 to 5 (no PROTO 2-5 at offset 0)"));
    }
    while (pos_ < bytes_.size()) {
      op_offset_ = pos_;
      op_ = static_cast<PickleOp>(static_cast<uint8_t>(bytes_[pos_++]));
      if (op_ == PickleOp::kStop) {
        PickleValue* root = nullptr;
        DC_RETURN_IF_ERROR(Pop(&root));
        return root;  // Like pickle.load, bytes after STOP are not read.
      }
      DC_RETURN_IF_ERROR(Step());
    }
    return absl::InvalidArgumentError(
        absl::StrCat(source_, ": cannot read: truncated: the pickle ends at offset ", bytes_.size(),
                     " without STOP"));
  }

 private:
  absl::Status Error(absl::string_view what) const {
    return absl::InvalidArgumentError(absl::StrCat(source_, ": cannot read: ", what, " (",
                                                   OpName(op_), " at offset ", op_offset_, ")"));
  }
  absl::Status Truncated(uint64_t need) const {
    return absl::InvalidArgumentError(
        absl::StrCat(source_, ": cannot read: truncated: ", OpName(op_), " at offset ", op_offset_,
                     " needs ", need, " more bytes, ", bytes_.size() - pos_, " are left"));
  }

  // Reading the opcode's argument.
  absl::Status Take(uint64_t n, absl::string_view* out) {
    if (n > bytes_.size() - pos_) return Truncated(n);
    *out = bytes_.substr(pos_, n);
    pos_ += n;
    return absl::OkStatus();
  }
  absl::Status TakeUInt(int width, uint64_t* out) {
    absl::string_view raw;
    DC_RETURN_IF_ERROR(Take(width, &raw));
    *out = 0;
    for (int i = 0; i < width; ++i) *out |= uint64_t{static_cast<uint8_t>(raw[i])} << (8 * i);
    return absl::OkStatus();
  }
  absl::Status TakeLine(absl::string_view* out) {
    const size_t end = bytes_.find('\n', pos_);
    if (end == absl::string_view::npos) return Truncated(bytes_.size() - pos_ + 1);
    *out = bytes_.substr(pos_, end - pos_);
    pos_ = end + 1;
    return absl::OkStatus();
  }

  // The stack. MARK fences off the values above it, as pickle's metastack does.
  size_t Floor() const { return marks_.empty() ? 0 : marks_.back(); }
  absl::Status Pop(PickleValue** out) {
    if (stack_.size() <= Floor()) return Error("stack underflow");
    *out = stack_.back();
    stack_.pop_back();
    return absl::OkStatus();
  }
  absl::Status Top(PickleValue** out) {
    if (stack_.size() <= Floor()) return Error("stack underflow");
    *out = stack_.back();
    return absl::OkStatus();
  }
  absl::Status PopMark(std::vector<PickleValue*>* items) {
    if (marks_.empty()) return Error("no MARK to pop");
    items->assign(stack_.begin() + marks_.back(), stack_.end());
    stack_.resize(marks_.back());
    marks_.pop_back();
    return absl::OkStatus();
  }
  void Push(PickleValue* v) { stack_.push_back(v); }
  PickleValue* New(Kind kind) {
    PickleValue* v = arena_.New(kind);
    if (kind == Kind::kDict) {
      v->str_keys = std::make_unique<StrKeyIndex>();
    }
    return v;
  }

  absl::Status PushInt(int64_t value) {
    PickleValue* v = New(Kind::kInt);
    v->integer = value;
    Push(v);
    return absl::OkStatus();
  }
  // LONG1/LONG4: little-endian two's complement of any width; this reader keeps int64.
  absl::Status PushLong(uint64_t width) {
    absl::string_view raw;
    DC_RETURN_IF_ERROR(Take(width, &raw));
    if (width == 0) return PushInt(0);
    const bool negative = (static_cast<uint8_t>(raw[width - 1]) & 0x80) != 0;
    for (uint64_t i = 8; i < width; ++i) {  // Wider than 8 bytes: only sign extension fits.
      if (static_cast<uint8_t>(raw[i]) != (negative ? 0xff : 0x00)) {
        return Error("integer does not fit in 64 bits");
      }
    }
    uint64_t bits = negative ? ~uint64_t{0} : 0;
    for (uint64_t i = 0; i < std::min<uint64_t>(width, 8); ++i) {
      bits &= ~(uint64_t{0xff} << (8 * i));
      bits |= uint64_t{static_cast<uint8_t>(raw[i])} << (8 * i);
    }
    if (width >= 8 && (bits >> 63 != 0) != negative) {
      return Error("integer does not fit in 64 bits");
    }
    return PushInt(static_cast<int64_t>(bits));
  }
  absl::Status PushStr(uint64_t length) {
    absl::string_view text;
    DC_RETURN_IF_ERROR(Take(length, &text));
    if (!DecodeUtf8(text, nullptr)) return Error("a str that is not UTF-8");
    PickleValue* v = New(Kind::kStr);
    v->text = text;
    Push(v);
    return absl::OkStatus();
  }
  absl::Status PushBytes(uint64_t length) {
    absl::string_view data;
    DC_RETURN_IF_ERROR(Take(length, &data));
    PickleValue* v = New(Kind::kBytes);
    v->text = data;
    Push(v);
    return absl::OkStatus();
  }
  absl::Status PushGlobal(absl::string_view module, absl::string_view name) {
    std::optional<AllowedGlobal> allowed = FindAllowedGlobal(module, name);
    if (!allowed.has_value()) {
      // demos.py's words, plus where.
      return absl::InvalidArgumentError(absl::StrCat(
          source_, ": refusing to unpickle ", Printable(module), ".", Printable(name),
          ": only numpy arrays are allowed (", OpName(op_), " at offset ", op_offset_, ")"));
    }
    PickleValue* v = New(Kind::kGlobal);
    v->global = allowed->global;
    v->text = allowed->name;
    Push(v);
    return absl::OkStatus();
  }
  absl::Status PushTuple(std::vector<PickleValue*> items) {
    PickleValue* v = New(Kind::kTuple);
    v->items = std::move(items);
    Push(v);
    return absl::OkStatus();
  }
  absl::Status PopTuple(int n) {
    if (stack_.size() - Floor() < static_cast<size_t>(n)) return Error("stack underflow");
    std::vector<PickleValue*> items(stack_.end() - n, stack_.end());
    stack_.resize(stack_.size() - n);
    return PushTuple(std::move(items));
  }

  absl::Status SetItem(PickleValue* dict, PickleValue* key, PickleValue* value) {
    if (dict->kind != Kind::kDict) {
      return Error(absl::StrCat("setting an item of a ", dict->TypeName()));
    }
    if (key->kind == Kind::kList || key->kind == Kind::kDict || key->kind == Kind::kArray) {
      return Error(absl::StrCat("unhashable dict key of type ", key->TypeName()));
    }
    if (key->kind == Kind::kStr) {
      auto [it, added] = dict->str_keys->try_emplace(key->text, dict->items.size() + 1);
      if (!added) {  // A repeated key replaces the value, as in Python.
        dict->items[it->second] = value;
        return absl::OkStatus();
      }
    }
    dict->items.push_back(key);
    dict->items.push_back(value);
    return absl::OkStatus();
  }
  absl::Status SetItems(PickleValue* dict, const std::vector<PickleValue*>& items) {
    if (items.size() % 2 != 0) return Error("an odd number of keys and values");
    for (size_t i = 0; i < items.size(); i += 2) {
      DC_RETURN_IF_ERROR(SetItem(dict, items[i], items[i + 1]));
    }
    return absl::OkStatus();
  }
  absl::Status Extend(PickleValue* list, const std::vector<PickleValue*>& items) {
    if (list->kind != Kind::kList) return Error(absl::StrCat("appending to a ", list->TypeName()));
    list->items.insert(list->items.end(), items.begin(), items.end());
    return absl::OkStatus();
  }

  absl::Status Memoize(uint64_t index) {
    PickleValue* top = nullptr;
    DC_RETURN_IF_ERROR(Top(&top));
    memo_[index] = top;
    return absl::OkStatus();
  }
  absl::Status Recall(uint64_t index) {
    auto it = memo_.find(index);
    if (it == memo_.end()) return Error(absl::StrCat("memo entry ", index, " was never stored"));
    Push(it->second);
    return absl::OkStatus();
  }

  absl::Status Step() {
    uint64_t n;
    PickleValue *a = nullptr, *b = nullptr, *c = nullptr;
    std::vector<PickleValue*> items;
    switch (op_) {
      case PickleOp::kProto:
        DC_RETURN_IF_ERROR(TakeUInt(1, &n));
        if (n > 5) return Error(absl::StrCat("unsupported pickle protocol ", n));
        return absl::OkStatus();
      case PickleOp::kFrame:
        // Frames only group opcodes for buffered reading; the whole frame must be there.
        DC_RETURN_IF_ERROR(TakeUInt(8, &n));
        if (n > bytes_.size() - pos_) return Truncated(n);
        return absl::OkStatus();
      case PickleOp::kMark:
        marks_.push_back(stack_.size());
        return absl::OkStatus();
      case PickleOp::kPop:
        if (stack_.size() > Floor()) {
          stack_.pop_back();
          return absl::OkStatus();
        }
        return PopMark(&items);  // pickle.py pops the mark when nothing is above it.
      case PickleOp::kPopMark:
        return PopMark(&items);
      case PickleOp::kDup:
        DC_RETURN_IF_ERROR(Top(&a));
        Push(a);
        return absl::OkStatus();

      case PickleOp::kNone:
        Push(New(Kind::kNone));
        return absl::OkStatus();
      case PickleOp::kNewTrue:
      case PickleOp::kNewFalse:
        a = New(Kind::kBool);
        a->boolean = op_ == PickleOp::kNewTrue;
        Push(a);
        return absl::OkStatus();
      case PickleOp::kBinInt:
        DC_RETURN_IF_ERROR(TakeUInt(4, &n));
        return PushInt(static_cast<int32_t>(static_cast<uint32_t>(n)));
      case PickleOp::kBinInt1:
        DC_RETURN_IF_ERROR(TakeUInt(1, &n));
        return PushInt(static_cast<int64_t>(n));
      case PickleOp::kBinInt2:
        DC_RETURN_IF_ERROR(TakeUInt(2, &n));
        return PushInt(static_cast<int64_t>(n));
      case PickleOp::kLong1:
        DC_RETURN_IF_ERROR(TakeUInt(1, &n));
        return PushLong(n);
      case PickleOp::kLong4:
        DC_RETURN_IF_ERROR(TakeUInt(4, &n));
        if (static_cast<int32_t>(static_cast<uint32_t>(n)) < 0) return Error("negative LONG4 size");
        return PushLong(n);
      case PickleOp::kBinFloat:
        DC_RETURN_IF_ERROR(TakeUInt(8, &n));
        a = New(Kind::kFloat);
        a->real = std::bit_cast<double>(__builtin_bswap64(n));  // Stored big-endian.
        Push(a);
        return absl::OkStatus();

      case PickleOp::kShortBinUnicode:
        DC_RETURN_IF_ERROR(TakeUInt(1, &n));
        return PushStr(n);
      case PickleOp::kBinUnicode:
        DC_RETURN_IF_ERROR(TakeUInt(4, &n));
        return PushStr(n);
      case PickleOp::kBinUnicode8:
        DC_RETURN_IF_ERROR(TakeUInt(8, &n));
        return PushStr(n);
      case PickleOp::kShortBinBytes:
        DC_RETURN_IF_ERROR(TakeUInt(1, &n));
        return PushBytes(n);
      case PickleOp::kBinBytes:
        DC_RETURN_IF_ERROR(TakeUInt(4, &n));
        return PushBytes(n);
      case PickleOp::kBinBytes8:
      case PickleOp::kByteArray8:  // A bytearray reads as bytes: nothing here mutates them.
        DC_RETURN_IF_ERROR(TakeUInt(8, &n));
        return PushBytes(n);

      case PickleOp::kEmptyTuple:
        return PushTuple({});
      case PickleOp::kTuple1:
        return PopTuple(1);
      case PickleOp::kTuple2:
        return PopTuple(2);
      case PickleOp::kTuple3:
        return PopTuple(3);
      case PickleOp::kTuple:
        DC_RETURN_IF_ERROR(PopMark(&items));
        return PushTuple(std::move(items));
      case PickleOp::kEmptyList:
        Push(New(Kind::kList));
        return absl::OkStatus();
      case PickleOp::kList:
        DC_RETURN_IF_ERROR(PopMark(&items));
        a = New(Kind::kList);
        a->items = std::move(items);
        Push(a);
        return absl::OkStatus();
      case PickleOp::kAppend:
        DC_RETURN_IF_ERROR(Pop(&b));
        DC_RETURN_IF_ERROR(Top(&a));
        return Extend(a, {b});
      case PickleOp::kAppends:
        DC_RETURN_IF_ERROR(PopMark(&items));
        DC_RETURN_IF_ERROR(Top(&a));
        return Extend(a, items);
      case PickleOp::kEmptyDict:
        Push(New(Kind::kDict));
        return absl::OkStatus();
      case PickleOp::kDict:
        DC_RETURN_IF_ERROR(PopMark(&items));
        a = New(Kind::kDict);
        DC_RETURN_IF_ERROR(SetItems(a, items));
        Push(a);
        return absl::OkStatus();
      case PickleOp::kSetItem:
        DC_RETURN_IF_ERROR(Pop(&c));
        DC_RETURN_IF_ERROR(Pop(&b));
        DC_RETURN_IF_ERROR(Top(&a));
        return SetItem(a, b, c);
      case PickleOp::kSetItems:
        DC_RETURN_IF_ERROR(PopMark(&items));
        DC_RETURN_IF_ERROR(Top(&a));
        return SetItems(a, items);

      case PickleOp::kBinPut:
        DC_RETURN_IF_ERROR(TakeUInt(1, &n));
        return Memoize(n);
      case PickleOp::kLongBinPut:
        DC_RETURN_IF_ERROR(TakeUInt(4, &n));
        return Memoize(n);
      case PickleOp::kMemoize:
        return Memoize(memo_.size());
      case PickleOp::kBinGet:
        DC_RETURN_IF_ERROR(TakeUInt(1, &n));
        return Recall(n);
      case PickleOp::kLongBinGet:
        DC_RETURN_IF_ERROR(TakeUInt(4, &n));
        return Recall(n);

      case PickleOp::kGlobal: {
        absl::string_view module, name;
        DC_RETURN_IF_ERROR(TakeLine(&module));
        DC_RETURN_IF_ERROR(TakeLine(&name));
        return PushGlobal(module, name);
      }
      case PickleOp::kStackGlobal:
        DC_RETURN_IF_ERROR(Pop(&b));
        DC_RETURN_IF_ERROR(Pop(&a));
        if (a->kind != Kind::kStr || b->kind != Kind::kStr) {
          return Error("STACK_GLOBAL needs a str module and name");
        }
        return PushGlobal(a->text, b->text);
      case PickleOp::kReduce: {
        DC_RETURN_IF_ERROR(Pop(&b));
        DC_RETURN_IF_ERROR(Pop(&a));
        absl::StatusOr<PickleValue*> made = CallGlobal(*a, *b, arena_);
        if (!made.ok()) return Error(made.status().message());
        Push(*made);
        return absl::OkStatus();
      }
      case PickleOp::kBuild:
        DC_RETURN_IF_ERROR(Pop(&b));
        DC_RETURN_IF_ERROR(Top(&a));
        if (absl::Status s = ApplyState(*a, *b, arena_); !s.ok()) return Error(s.message());
        return absl::OkStatus();
      default:
        break;
    }
    return Error("an opcode the restricted reader does not run");
  }

  const absl::string_view source_;
  const absl::string_view bytes_;
  PickleArena& arena_;
  size_t pos_ = 0;
  size_t op_offset_ = 0;
  PickleOp op_ = PickleOp::kProto;
  std::vector<PickleValue*> stack_;
  std::vector<size_t> marks_;
  std::unordered_map<uint64_t, PickleValue*> memo_;
};

}  // namespace

absl::StatusOr<std::unique_ptr<PickleDocument>> ParsePickle(std::string contents,
                                                            std::string source) {
  std::unique_ptr<PickleDocument> document(new PickleDocument());
  document->source_ = std::move(source);
  document->contents_ = std::move(contents);  // Values view these bytes: they never move again.
  Machine machine(document->source_, document->contents_, document->arena_);
  absl::StatusOr<const PickleValue*> root = machine.Run();
  if (!root.ok()) return root.status();
  document->root_ = *root;
  return document;
}

absl::StatusOr<std::unique_ptr<PickleDocument>> ReadPickleFile(const std::string& path) {
  absl::StatusOr<std::string> contents = ReadWholeFile(path);
  if (!contents.ok()) return contents.status();
  return ParsePickle(*std::move(contents), path);
}

}  // namespace diffclone::dataset
