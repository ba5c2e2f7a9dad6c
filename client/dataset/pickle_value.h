// The values a restricted pickle can hold: Python's plain data (None, bool, int, float, str,
// bytes, tuple, list, dict), NumPy arrays and dtypes, and the allowed globals themselves.
// Values live in a PickleArena and point at each other by raw pointer, as pickle's memo shares
// objects (a list may even contain itself); the arena frees them all at once.
#ifndef DIFFCLONE_CLIENT_DATASET_PICKLE_VALUE_H_
#define DIFFCLONE_CLIENT_DATASET_PICKLE_VALUE_H_

#include <cstdint>
#include <deque>
#include <memory>
#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

#include "absl/strings/string_view.h"
#include "client/dataset/array.h"

namespace diffclone::dataset {

// The callables a dataset pickle may name (pickle_globals.h has the allow-list).
enum class Global : uint8_t {
  kReconstruct,  // numpy.core.multiarray._reconstruct: an empty array, filled by BUILD.
  kFromBuffer,   // numpy.core.numeric._frombuffer: protocol 5's arrays.
  kScalar,       // numpy.core.multiarray.scalar: NumPy scalars such as np.float32(1).
  kNdarray,      // numpy.ndarray: _reconstruct's first argument.
  kDType,        // numpy.dtype: made by REDUCE, completed by BUILD.
  kEncode,       // _codecs.encode: bytes under protocol 2.
  kBytes,        // builtins.bytes: b'' under protocol 2.
  kList,         // builtins.list
  kDict,         // builtins.dict
  kOrderedDict,  // collections.OrderedDict
};

struct PickleValue;

// The index in a dict's items of each str key's value.
struct StrKeyHash {
  size_t operator()(absl::string_view key) const {
    return std::hash<std::string_view>()(std::string_view(key.data(), key.size()));
  }
};
using StrKeyIndex = std::unordered_map<absl::string_view, size_t, StrKeyHash>;

struct PickleArray {
  DType dtype;
  std::vector<int64_t> shape;
  bool fortran_order = false;
  // kBytes for numbers and strings; a kList of the elements (C order) for object arrays; null
  // until BUILD fills an array from _reconstruct.
  const PickleValue* data = nullptr;
};

struct PickleValue {
  enum class Kind : uint8_t {
    kNone,
    kBool,
    kInt,
    kFloat,
    kStr,
    kBytes,
    kTuple,
    kList,
    kDict,
    kGlobal,
    kDType,
    kArray,
  };

  Kind kind = Kind::kNone;
  bool boolean = false;  // kBool
  int64_t integer = 0;   // kInt
  double real = 0;       // kFloat
  Global global{};       // kGlobal
  // kStr: UTF-8; kBytes: the bytes; kGlobal: "module.name". Views the pickle's contents, a
  // static name, or `owned`.
  absl::string_view text;
  std::vector<PickleValue*> items;     // kTuple, kList; kDict: key, value, key, value, ...
  DType dtype;                         // kDType
  std::unique_ptr<PickleArray> array;  // kArray
  std::unique_ptr<std::string> owned;  // kBytes that the reader made (e.g. _codecs.encode's).
  // kDict: where each str key's value is in `items`, so a repeated key replaces the value as
  // in Python.
  std::unique_ptr<StrKeyIndex> str_keys;

  bool is_sequence() const { return kind == Kind::kList || kind == Kind::kTuple; }
  // kDict: the value of a str key, or null.
  const PickleValue* Get(absl::string_view key) const;
  // Python's name for the type, for errors: "list", "numpy.ndarray", "numpy.dtype", ...
  std::string TypeName() const;
  // kArray with bytes data: the raw array (its data is checked by ToFloats / ToStrings).
  ArrayBytes Bytes() const;
};

class PickleArena {
 public:
  PickleValue* New(PickleValue::Kind kind);
  size_t size() const { return values_.size(); }

 private:
  std::deque<PickleValue> values_;  // A deque: pointers to its elements stay valid.
};

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_PICKLE_VALUE_H_
