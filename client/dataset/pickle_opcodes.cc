#include "client/dataset/pickle_opcodes.h"

#include <utility>

#include "absl/strings/str_format.h"

namespace diffclone::dataset {
namespace {

constexpr std::pair<PickleOp, const char*> kOpNames[] = {
    {PickleOp::kMark, "MARK"},
    {PickleOp::kStop, "STOP"},
    {PickleOp::kPop, "POP"},
    {PickleOp::kPopMark, "POP_MARK"},
    {PickleOp::kDup, "DUP"},
    {PickleOp::kBinFloat, "BINFLOAT"},
    {PickleOp::kBinInt, "BININT"},
    {PickleOp::kBinInt1, "BININT1"},
    {PickleOp::kBinInt2, "BININT2"},
    {PickleOp::kNone, "NONE"},
    {PickleOp::kReduce, "REDUCE"},
    {PickleOp::kBinUnicode, "BINUNICODE"},
    {PickleOp::kEmptyList, "EMPTY_LIST"},
    {PickleOp::kAppend, "APPEND"},
    {PickleOp::kBuild, "BUILD"},
    {PickleOp::kGlobal, "GLOBAL"},
    {PickleOp::kDict, "DICT"},
    {PickleOp::kEmptyDict, "EMPTY_DICT"},
    {PickleOp::kAppends, "APPENDS"},
    {PickleOp::kBinGet, "BINGET"},
    {PickleOp::kLongBinGet, "LONG_BINGET"},
    {PickleOp::kList, "LIST"},
    {PickleOp::kBinPut, "BINPUT"},
    {PickleOp::kLongBinPut, "LONG_BINPUT"},
    {PickleOp::kSetItem, "SETITEM"},
    {PickleOp::kTuple, "TUPLE"},
    {PickleOp::kEmptyTuple, "EMPTY_TUPLE"},
    {PickleOp::kSetItems, "SETITEMS"},
    {PickleOp::kBinBytes, "BINBYTES"},
    {PickleOp::kShortBinBytes, "SHORT_BINBYTES"},
    {PickleOp::kProto, "PROTO"},
    {PickleOp::kTuple1, "TUPLE1"},
    {PickleOp::kTuple2, "TUPLE2"},
    {PickleOp::kTuple3, "TUPLE3"},
    {PickleOp::kNewTrue, "NEWTRUE"},
    {PickleOp::kNewFalse, "NEWFALSE"},
    {PickleOp::kLong1, "LONG1"},
    {PickleOp::kLong4, "LONG4"},
    {PickleOp::kShortBinUnicode, "SHORT_BINUNICODE"},
    {PickleOp::kBinUnicode8, "BINUNICODE8"},
    {PickleOp::kBinBytes8, "BINBYTES8"},
    {PickleOp::kStackGlobal, "STACK_GLOBAL"},
    {PickleOp::kMemoize, "MEMOIZE"},
    {PickleOp::kFrame, "FRAME"},
    {PickleOp::kByteArray8, "BYTEARRAY8"},
    {PickleOp::kInt, "INT"},
    {PickleOp::kLong, "LONG"},
    {PickleOp::kFloat, "FLOAT"},
    {PickleOp::kString, "STRING"},
    {PickleOp::kBinString, "BINSTRING"},
    {PickleOp::kShortBinString, "SHORT_BINSTRING"},
    {PickleOp::kUnicode, "UNICODE"},
    {PickleOp::kPut, "PUT"},
    {PickleOp::kGet, "GET"},
    {PickleOp::kInst, "INST"},
    {PickleOp::kObj, "OBJ"},
    {PickleOp::kPersId, "PERSID"},
    {PickleOp::kBinPersId, "BINPERSID"},
    {PickleOp::kNewObj, "NEWOBJ"},
    {PickleOp::kExt1, "EXT1"},
    {PickleOp::kExt2, "EXT2"},
    {PickleOp::kExt4, "EXT4"},
    {PickleOp::kEmptySet, "EMPTY_SET"},
    {PickleOp::kAddItems, "ADDITEMS"},
    {PickleOp::kFrozenSet, "FROZENSET"},
    {PickleOp::kNewObjEx, "NEWOBJ_EX"},
    {PickleOp::kNextBuffer, "NEXT_BUFFER"},
    {PickleOp::kReadOnlyBuffer, "READONLY_BUFFER"},
};

}  // namespace

std::string OpName(PickleOp op) {
  for (const auto& [code, name] : kOpNames) {
    if (code == op) return name;
  }
  return absl::StrFormat("unknown opcode 0x%02x", static_cast<unsigned>(op));
}

}  // namespace diffclone::dataset
