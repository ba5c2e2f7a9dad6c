#include "client/dataset/pickle_globals.h"

#include <algorithm>
#include <array>
#include <limits>

#include "absl/strings/ascii.h"
#include "absl/strings/escaping.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_replace.h"

namespace diffclone::dataset {
namespace {

using Kind = PickleValue::Kind;

struct AllowedName {
  absl::string_view module, name;
  AllowedGlobal allowed;
};

constexpr absl::string_view kReconstructName = "numpy.core.multiarray._reconstruct";
constexpr absl::string_view kFromBufferName = "numpy.core.numeric._frombuffer";
constexpr absl::string_view kScalarName = "numpy.core.multiarray.scalar";

constexpr std::array<AllowedName, 16> kAllowed = {{
    // demos.py's _ArraysOnlyUnpickler.ALLOWED.
    {"numpy.core.multiarray", "_reconstruct", {Global::kReconstruct, kReconstructName}},
    {"numpy", "ndarray", {Global::kNdarray, "numpy.ndarray"}},
    {"numpy", "dtype", {Global::kDType, "numpy.dtype"}},
    {"numpy.core.multiarray", "scalar", {Global::kScalar, kScalarName}},
    {"builtins", "list", {Global::kList, "builtins.list"}},
    {"builtins", "dict", {Global::kDict, "builtins.dict"}},
    {"collections", "OrderedDict", {Global::kOrderedDict, "collections.OrderedDict"}},
    // What pickle.dump writes for numpy arrays under protocol 2 (bytes through
    // _codecs.encode, b'' as bytes()) and 5 (_frombuffer with an in-band buffer).
    {"_codecs", "encode", {Global::kEncode, "_codecs.encode"}},
    {"builtins", "bytes", {Global::kBytes, "builtins.bytes"}},
    {"numpy.core.numeric", "_frombuffer", {Global::kFromBuffer, kFromBufferName}},
    // Protocol 2 writes Python 3's builtins as Python 2's __builtin__ (pickle's fix_imports).
    {"__builtin__", "list", {Global::kList, "builtins.list"}},
    {"__builtin__", "dict", {Global::kDict, "builtins.dict"}},
    {"__builtin__", "bytes", {Global::kBytes, "builtins.bytes"}},
    // NumPy 2 moved numpy.core to numpy._core; its pickles name the same functions there.
    {"numpy._core.multiarray", "_reconstruct", {Global::kReconstruct, kReconstructName}},
    {"numpy._core.multiarray", "scalar", {Global::kScalar, kScalarName}},
    {"numpy._core.numeric", "_frombuffer", {Global::kFromBuffer, kFromBufferName}},
}};

absl::Status Bad(absl::string_view callable, absl::string_view what) {
  return absl::InvalidArgumentError(absl::StrCat(callable, ": ", what));
}

bool IsInt(const PickleValue* v) { return v->kind == Kind::kInt || v->kind == Kind::kBool; }
int64_t IntOf(const PickleValue* v) { return v->kind == Kind::kBool ? v->boolean : v->integer; }

// A shape argument: a tuple of non-negative ints (or one int, as NumPy also accepts).
absl::Status ParseShape(const PickleValue* v, std::vector<int64_t>* shape) {
  shape->clear();
  if (IsInt(v)) {
    shape->push_back(IntOf(v));
  } else if (v->kind == Kind::kTuple || v->kind == Kind::kList) {
    for (const PickleValue* d : v->items) {
      if (!IsInt(d)) return absl::InvalidArgumentError("the shape holds a non-integer");
      shape->push_back(IntOf(d));
    }
  } else {
    return absl::InvalidArgumentError(absl::StrCat("the shape is a ", v->TypeName()));
  }
  if (!CountElements(*shape).has_value()) {
    return absl::InvalidArgumentError(
        absl::StrCat("shape ", ShapeString(*shape), " is negative or too large"));
  }
  return absl::OkStatus();
}

// Latin-1 of a str: what NumPy and _codecs.encode(s, 'latin1') turn Python 2 strings into.
absl::StatusOr<std::string> Latin1(absl::string_view utf8) {
  std::vector<uint32_t> code_points;
  if (!DecodeUtf8(utf8, &code_points)) return absl::InvalidArgumentError("invalid UTF-8");
  std::string bytes(code_points.size(), '\0');
  for (size_t i = 0; i < code_points.size(); ++i) {
    if (code_points[i] > 0xff) {
      return absl::InvalidArgumentError(
          absl::StrCat("code point ", code_points[i], " is not latin-1"));
    }
    bytes[i] = static_cast<char>(code_points[i]);
  }
  return bytes;
}

PickleValue* OwnedBytes(std::string bytes, PickleArena& arena) {
  PickleValue* v = arena.New(Kind::kBytes);
  v->owned = std::make_unique<std::string>(std::move(bytes));
  v->text = *v->owned;
  return v;
}

// Bytes, or a str NumPy would encode as latin-1 (Python 2 pickles).
absl::StatusOr<const PickleValue*> BytesOrLatin1(const PickleValue* v, PickleArena& arena) {
  if (v->kind == Kind::kBytes) return v;
  if (v->kind != Kind::kStr) {
    return absl::InvalidArgumentError(absl::StrCat("the data is a ", v->TypeName()));
  }
  absl::StatusOr<std::string> bytes = Latin1(v->text);
  if (!bytes.ok()) return bytes.status();
  return OwnedBytes(*std::move(bytes), arena);
}

absl::Status CheckDataSize(const PickleArray& array, size_t bytes) {
  const int64_t count = *CountElements(array.shape);
  if (array.dtype.itemsize > 0 &&
      count > std::numeric_limits<int64_t>::max() / array.dtype.itemsize) {
    return absl::InvalidArgumentError("the array is too large");
  }
  if (static_cast<uint64_t>(count * array.dtype.itemsize) != bytes) {
    return absl::InvalidArgumentError(
        absl::StrCat("a ", array.dtype.Name(), " array of shape ", ShapeString(array.shape),
                     " needs ", count * array.dtype.itemsize, " data bytes, not ", bytes));
  }
  return absl::OkStatus();
}

PickleValue* NewArray(PickleArena& arena) {
  PickleValue* v = arena.New(Kind::kArray);
  v->array = std::make_unique<PickleArray>();
  return v;
}

absl::StatusOr<PickleValue*> Reconstruct(const std::vector<PickleValue*>& args,
                                         PickleArena& arena) {
  const absl::string_view self = kReconstructName;
  if (args.size() != 3) return Bad(self, "expected (numpy.ndarray, shape, typecode)");
  if (args[0]->kind != Kind::kGlobal || args[0]->global != Global::kNdarray) {
    return Bad(self, absl::StrCat("can only make a numpy.ndarray, not a ", args[0]->TypeName()));
  }
  PickleValue* v = NewArray(arena);
  if (absl::Status s = ParseShape(args[1], &v->array->shape); !s.ok()) {
    return Bad(self, s.message());
  }
  // The typecode (b'b') only matters until BUILD replaces the dtype; NumPy starts with int8.
  v->array->dtype = DType{'|', 'i', 1};
  return v;
}

absl::StatusOr<PickleValue*> FromBuffer(const std::vector<PickleValue*>& args, PickleArena& arena) {
  const absl::string_view self = kFromBufferName;
  if (args.size() != 4 || args[0]->kind != Kind::kBytes || args[1]->kind != Kind::kDType ||
      args[3]->kind != Kind::kStr) {
    return Bad(self, "expected (buffer, dtype, shape, order)");
  }
  PickleValue* v = NewArray(arena);
  PickleArray& array = *v->array;
  array.dtype = args[1]->dtype;
  if (array.dtype.kind == 'O') return Bad(self, "object arrays have no buffer");
  if (array.dtype.itemsize == 0) return Bad(self, "itemsize cannot be zero");
  if (absl::Status s = ParseShape(args[2], &array.shape); !s.ok()) return Bad(self, s.message());
  if (args[3]->text != "C" && args[3]->text != "F") {
    return Bad(self, absl::StrCat("order '", absl::CHexEscape(args[3]->text), "'"));
  }
  array.fortran_order = args[3]->text == "F";
  if (absl::Status s = CheckDataSize(array, args[0]->text.size()); !s.ok()) {
    return Bad(self, s.message());
  }
  array.data = args[0];
  return v;
}

absl::StatusOr<PickleValue*> Scalar(const std::vector<PickleValue*>& args, PickleArena& arena) {
  const absl::string_view self = kScalarName;
  if (args.size() != 2 || args[0]->kind != Kind::kDType) return Bad(self, "expected (dtype, data)");
  const DType& dtype = args[0]->dtype;
  if (dtype.kind == 'O') return args[1];  // An object scalar is the object itself.
  absl::StatusOr<const PickleValue*> data = BytesOrLatin1(args[1], arena);
  if (!data.ok()) return Bad(self, data.status().message());
  if ((*data)->text.size() < static_cast<uint64_t>(dtype.itemsize)) {
    return Bad(self, "initialization string is too small");
  }
  PickleValue* v = NewArray(arena);
  v->array->dtype = dtype;  // Shape (): a 0-d array stands for the scalar.
  PickleValue* bytes = arena.New(Kind::kBytes);
  bytes->text = (*data)->text.substr(0, dtype.itemsize);
  v->array->data = bytes;
  return v;
}

absl::StatusOr<PickleValue*> MakeDType(const std::vector<PickleValue*>& args, PickleArena& arena) {
  if (args.empty() || args.size() > 3 || args[0]->kind != Kind::kStr) {
    return Bad("numpy.dtype", "expected (type string, align, copy)");
  }
  absl::StatusOr<DType> dtype = ParseTypeString(args[0]->text);
  if (!dtype.ok()) return Bad("numpy.dtype", dtype.status().message());
  PickleValue* v = arena.New(Kind::kDType);
  v->dtype = *dtype;
  return v;
}

absl::StatusOr<PickleValue*> Encode(const std::vector<PickleValue*>& args, PickleArena& arena) {
  const absl::string_view self = "_codecs.encode";
  if (args.empty() || args.size() > 2 || args[0]->kind != Kind::kStr ||
      (args.size() == 2 && args[1]->kind != Kind::kStr)) {
    return Bad(self, "expected (str, encoding)");
  }
  // Python's codec lookup folds case and treats '-' and ' ' as '_'.
  std::string encoding = args.size() == 2 ? absl::AsciiStrToLower(args[1]->text) : "utf_8";
  absl::StrReplaceAll({{"-", "_"}, {" ", "_"}}, &encoding);
  if (encoding == "utf_8" || encoding == "utf8") {
    if (!DecodeUtf8(args[0]->text, nullptr)) return Bad(self, "invalid UTF-8");
    return OwnedBytes(std::string(args[0]->text), arena);
  }
  if (encoding == "latin_1" || encoding == "latin1" || encoding == "iso_8859_1" ||
      encoding == "iso8859_1" || encoding == "l1") {
    absl::StatusOr<std::string> bytes = Latin1(args[0]->text);
    if (!bytes.ok()) return Bad(self, bytes.status().message());
    return OwnedBytes(*std::move(bytes), arena);
  }
  return Bad(self, absl::StrCat("unsupported encoding '", absl::CHexEscape(encoding), "'"));
}

// list(), list(seq), dict(), dict(d), OrderedDict(), OrderedDict(d), bytes(), bytes(b).
absl::StatusOr<PickleValue*> Container(const PickleValue& callable,
                                       const std::vector<PickleValue*>& args, PickleArena& arena) {
  const Kind make = callable.global == Global::kList    ? Kind::kList
                    : callable.global == Global::kBytes ? Kind::kBytes
                                                        : Kind::kDict;
  if (args.size() > 1) return Bad(callable.text, "expected at most one argument");
  PickleValue* v = arena.New(make);
  if (make == Kind::kDict) {
    v->str_keys = std::make_unique<StrKeyIndex>();
  }
  if (args.empty()) return v;
  const PickleValue* from = args[0];
  const bool fits = make == Kind::kList    ? from->is_sequence()
                    : make == Kind::kBytes ? from->kind == Kind::kBytes
                                           : from->kind == Kind::kDict;
  if (!fits) return Bad(callable.text, absl::StrCat("cannot be made from a ", from->TypeName()));
  v->text = from->text;
  v->items = from->items;
  if (make == Kind::kDict && from->str_keys != nullptr) *v->str_keys = *from->str_keys;
  return v;
}

absl::Status BuildDType(DType& dtype, const std::vector<PickleValue*>& state) {
  // (version, byte order, subarray, names, fields, elsize, alignment, flags[, metadata]):
  // NumPy's dtype state since version 3.
  if ((state.size() != 8 && state.size() != 9) || !IsInt(state[0]) ||
      (IntOf(state[0]) != 3 && IntOf(state[0]) != 4) || state[1]->kind != Kind::kStr ||
      !IsInt(state[5])) {
    return Bad("numpy.dtype", "unsupported state (expected NumPy's version 3 or 4)");
  }
  for (int i : {2, 3, 4}) {
    if (state[i]->kind != Kind::kNone) {
      return Bad("numpy.dtype", "structured and subarray dtypes are not supported");
    }
  }
  const absl::string_view order = state[1]->text;
  if (order != "<" && order != ">" && order != "|" && order != "=") {
    return Bad("numpy.dtype", absl::StrCat("byte order '", absl::CHexEscape(order), "'"));
  }
  const int64_t elsize = IntOf(state[5]);
  if (dtype.kind == 'U' && elsize >= 0) {  // Flexible types carry their size here.
    if (elsize % 4 != 0) return Bad("numpy.dtype", "a unicode itemsize not a multiple of 4");
    dtype.itemsize = elsize;
  }
  if (dtype.itemsize > 1 && dtype.kind != 'O') dtype.byte_order = order == ">" ? '>' : '<';
  return absl::OkStatus();
}

absl::Status BuildArray(PickleArray& array, const std::vector<PickleValue*>& given,
                        PickleArena& arena) {
  const absl::string_view self = "numpy.ndarray";
  // (version, shape, dtype, is_fortran, data), or the same without the version.
  std::vector<PickleValue*> state = given;
  if (state.size() == 5) {
    if (!IsInt(state[0]) || (IntOf(state[0]) != 0 && IntOf(state[0]) != 1)) {
      return Bad(self, "unsupported pickle version");
    }
    state.erase(state.begin());
  }
  if (state.size() != 4 || state[1]->kind != Kind::kDType || !IsInt(state[2])) {
    return Bad(self, "expected the state (version, shape, dtype, is_fortran, data)");
  }
  PickleArray built;
  if (absl::Status s = ParseShape(state[0], &built.shape); !s.ok()) return Bad(self, s.message());
  built.dtype = state[1]->dtype;
  built.fortran_order = IntOf(state[2]) != 0;
  const PickleValue* data = state[3];
  if (built.dtype.kind == 'O') {
    built.fortran_order = false;
    // Object arrays pickle their elements as a list, in C order whatever the memory order.
    if (data->kind != Kind::kList ||
        static_cast<int64_t>(data->items.size()) != *CountElements(built.shape)) {
      return Bad(self, "an object array's data must be a list of its elements");
    }
    built.data = data;
  } else {
    absl::StatusOr<const PickleValue*> bytes = BytesOrLatin1(data, arena);
    if (!bytes.ok()) return Bad(self, bytes.status().message());
    if (absl::Status s = CheckDataSize(built, (*bytes)->text.size()); !s.ok()) {
      return Bad(self, s.message());
    }
    built.data = *bytes;
  }
  array = std::move(built);
  return absl::OkStatus();
}

}  // namespace

std::optional<AllowedGlobal> FindAllowedGlobal(absl::string_view module, absl::string_view name) {
  for (const AllowedName& entry : kAllowed) {
    if (entry.module == module && entry.name == name) return entry.allowed;
  }
  return std::nullopt;
}

absl::StatusOr<PickleValue*> CallGlobal(const PickleValue& callable, const PickleValue& args,
                                        PickleArena& arena) {
  if (callable.kind != Kind::kGlobal) {
    return absl::InvalidArgumentError(
        absl::StrCat("cannot call a ", callable.TypeName(), " (only allowed globals)"));
  }
  if (args.kind != Kind::kTuple) {
    return absl::InvalidArgumentError(
        absl::StrCat(callable.text, ": the arguments are a ", args.TypeName(), ", not a tuple"));
  }
  switch (callable.global) {
    case Global::kReconstruct:
      return Reconstruct(args.items, arena);
    case Global::kFromBuffer:
      return FromBuffer(args.items, arena);
    case Global::kScalar:
      return Scalar(args.items, arena);
    case Global::kDType:
      return MakeDType(args.items, arena);
    case Global::kEncode:
      return Encode(args.items, arena);
    case Global::kBytes:
    case Global::kList:
    case Global::kDict:
    case Global::kOrderedDict:
      return Container(callable, args.items, arena);
    case Global::kNdarray:
      break;
  }
  return Bad(callable.text, "cannot be called (it is only _reconstruct's argument)");
}

absl::Status ApplyState(PickleValue& target, const PickleValue& state, PickleArena& arena) {
  if (state.kind != Kind::kTuple) {
    return absl::InvalidArgumentError(
        absl::StrCat("BUILD with a ", state.TypeName(), " state (NumPy's is a tuple)"));
  }
  if (target.kind == Kind::kDType) return BuildDType(target.dtype, state.items);
  if (target.kind == Kind::kArray) return BuildArray(*target.array, state.items, arena);
  return absl::InvalidArgumentError(
      absl::StrCat("BUILD on a ", target.TypeName(), " (only numpy arrays and dtypes)"));
}

bool DecodeUtf8(absl::string_view text, std::vector<uint32_t>* code_points) {
  size_t i = 0;
  while (i < text.size()) {
    const auto byte = [&](size_t k) { return static_cast<unsigned char>(text[k]); };
    const unsigned char lead = byte(i);
    int extra;
    uint32_t cp, min;
    if (lead < 0x80) {
      extra = 0, cp = lead, min = 0;
    } else if ((lead & 0xe0) == 0xc0) {
      extra = 1, cp = lead & 0x1f, min = 0x80;
    } else if ((lead & 0xf0) == 0xe0) {
      extra = 2, cp = lead & 0x0f, min = 0x800;
    } else if ((lead & 0xf8) == 0xf0) {
      extra = 3, cp = lead & 0x07, min = 0x10000;
    } else {
      return false;
    }
    if (text.size() - i <= static_cast<size_t>(extra)) return false;
    for (int k = 1; k <= extra; ++k) {
      if ((byte(i + k) & 0xc0) != 0x80) return false;
      cp = cp << 6 | (byte(i + k) & 0x3f);
    }
    if (cp < min || cp > 0x10ffff) return false;  // Overlong or out of range.
    if (code_points != nullptr) code_points->push_back(cp);
    i += extra + 1;
  }
  return true;
}

}  // namespace diffclone::dataset
