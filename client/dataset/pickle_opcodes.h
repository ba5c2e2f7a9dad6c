// The pickle opcodes the restricted reader knows, with pickletools' names.
#ifndef DIFFCLONE_CLIENT_DATASET_PICKLE_OPCODES_H_
#define DIFFCLONE_CLIENT_DATASET_PICKLE_OPCODES_H_

#include <cstdint>
#include <string>

namespace diffclone::dataset {

enum class PickleOp : uint8_t {
  // What pickle.dump writes for plain data and NumPy arrays under protocols 2 to 5: the reader
  // runs these.
  kMark = '(',
  kStop = '.',
  kPop = '0',
  kPopMark = '1',
  kDup = '2',
  kBinFloat = 'G',
  kBinInt = 'J',
  kBinInt1 = 'K',
  kBinInt2 = 'M',
  kNone = 'N',
  kReduce = 'R',
  kBinUnicode = 'X',
  kEmptyList = ']',
  kAppend = 'a',
  kBuild = 'b',
  kGlobal = 'c',
  kDict = 'd',
  kEmptyDict = '}',
  kAppends = 'e',
  kBinGet = 'h',
  kLongBinGet = 'j',
  kList = 'l',
  kBinPut = 'q',
  kLongBinPut = 'r',
  kSetItem = 's',
  kTuple = 't',
  kEmptyTuple = ')',
  kSetItems = 'u',
  kBinBytes = 'B',
  kShortBinBytes = 'C',
  kProto = 0x80,
  kTuple1 = 0x85,
  kTuple2 = 0x86,
  kTuple3 = 0x87,
  kNewTrue = 0x88,
  kNewFalse = 0x89,
  kLong1 = 0x8a,
  kLong4 = 0x8b,
  kShortBinUnicode = 0x8c,
  kBinUnicode8 = 0x8d,
  kBinBytes8 = 0x8e,
  kStackGlobal = 0x93,
  kMemoize = 0x94,
  kFrame = 0x95,
  kByteArray8 = 0x96,
  // Refused: protocol 0/1 text forms, object construction beyond the allow-list's, persistent
  // ids, extension codes, sets and out-of-band buffers.
  kInt = 'I',
  kLong = 'L',
  kFloat = 'F',
  kString = 'S',
  kBinString = 'T',
  kShortBinString = 'U',
  kUnicode = 'V',
  kPut = 'p',
  kGet = 'g',
  kInst = 'i',
  kObj = 'o',
  kPersId = 'P',
  kBinPersId = 'Q',
  kNewObj = 0x81,
  kExt1 = 0x82,
  kExt2 = 0x83,
  kExt4 = 0x84,
  kEmptySet = 0x8f,
  kAddItems = 0x90,
  kFrozenSet = 0x91,
  kNewObjEx = 0x92,
  kNextBuffer = 0x97,
  kReadOnlyBuffer = 0x98,
};

// "BINUNICODE", "INST", or "unknown opcode 0xf0": for errors.
std::string OpName(PickleOp op);

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_PICKLE_OPCODES_H_
