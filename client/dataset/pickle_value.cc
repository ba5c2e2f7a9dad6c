#include "client/dataset/pickle_value.h"

#include "absl/strings/str_cat.h"

namespace diffclone::dataset {

const PickleValue* PickleValue::Get(absl::string_view key) const {
  if (kind != Kind::kDict || str_keys == nullptr) return nullptr;
  auto it = str_keys->find(key);
  return it == str_keys->end() ? nullptr : items[it->second];
}

std::string PickleValue::TypeName() const {
  switch (kind) {
    case Kind::kNone:
      return "NoneType";
    case Kind::kBool:
      return "bool";
    case Kind::kInt:
      return "int";
    case Kind::kFloat:
      return "float";
    case Kind::kStr:
      return "str";
    case Kind::kBytes:
      return "bytes";
    case Kind::kTuple:
      return "tuple";
    case Kind::kList:
      return "list";
    case Kind::kDict:
      return "dict";
    case Kind::kGlobal:
      return std::string(text);
    case Kind::kDType:
      return "numpy.dtype";
    case Kind::kArray:
      return absl::StrCat("numpy.ndarray of ", array->dtype.Name());
  }
  return "?";
}

ArrayBytes PickleValue::Bytes() const {
  ArrayBytes bytes{array->dtype, array->shape, array->fortran_order, {}};
  if (array->data != nullptr && array->data->kind == Kind::kBytes) bytes.data = array->data->text;
  return bytes;
}

PickleValue* PickleArena::New(PickleValue::Kind kind) {
  PickleValue& value = values_.emplace_back();
  value.kind = kind;
  return &value;
}

}  // namespace diffclone::dataset
