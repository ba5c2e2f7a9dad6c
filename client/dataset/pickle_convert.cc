#include "client/dataset/pickle_convert.h"

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace diffclone::dataset {
namespace {

using Kind = PickleValue::Kind;

constexpr size_t kMaxDims = 32;  // NumPy's NPY_MAXDIMS; it also stops lists that hold themselves.

absl::Status OverBudget(const ConversionBudget& budget) {
  return absl::InvalidArgumentError(
      absl::StrCat("expands to more than ", budget.limit(),
                   " values (the same objects referenced over and over?)"));
}

absl::Status NotNumbers(const PickleValue& v) {
  return absl::InvalidArgumentError(absl::StrCat("expected numbers, got ", v.TypeName()));
}

absl::Status Inhomogeneous() {
  return absl::InvalidArgumentError("the nested sequences have an inhomogeneous shape");
}

// An array's raw bytes, unless BUILD never gave it data.
absl::StatusOr<ArrayBytes> BytesOf(const PickleValue& v) {
  ArrayBytes bytes = v.Bytes();
  if (v.array->data == nullptr && CountElements(bytes.shape).value_or(1) != 0) {
    return absl::InvalidArgumentError("a numpy array without data (no BUILD state)");
  }
  return bytes;
}

bool IsScalar(const PickleValue& v) {
  return v.kind == Kind::kBool || v.kind == Kind::kInt || v.kind == Kind::kFloat;
}

float ScalarValue(const PickleValue& v) {
  if (v.kind == Kind::kBool) return v.boolean ? 1.0f : 0.0f;
  if (v.kind == Kind::kInt) return static_cast<float>(v.integer);
  return static_cast<float>(v.real);
}

// The shape NumPy infers: each level's length, following first elements.
absl::Status InferShape(const PickleValue& v, std::vector<int64_t>* shape) {
  for (const PickleValue* at = &v;;) {
    if (shape->size() > kMaxDims) {
      return absl::InvalidArgumentError(
          absl::StrCat("nested more than ", kMaxDims, " levels deep (a list holding itself?)"));
    }
    if (at->is_sequence()) {
      shape->push_back(static_cast<int64_t>(at->items.size()));
      if (at->items.empty()) return absl::OkStatus();
      at = at->items[0];
    } else if (at->kind == Kind::kArray) {
      if (!at->array->dtype.is_number() && at->array->dtype.kind != 'O') return NotNumbers(*at);
      shape->insert(shape->end(), at->array->shape.begin(), at->array->shape.end());
      return absl::OkStatus();
    } else if (IsScalar(*at)) {
      return absl::OkStatus();
    } else {
      return NotNumbers(*at);
    }
  }
}

// Appends v's values, which must have shape[dim:], in C order.
absl::Status Fill(const PickleValue& v, const std::vector<int64_t>& shape, size_t dim,
                  ConversionBudget& budget, std::vector<float>* out) {
  if (v.is_sequence()) {
    if (dim == shape.size() || static_cast<int64_t>(v.items.size()) != shape[dim]) {
      return Inhomogeneous();
    }
    if (!budget.Spend(1)) return OverBudget(budget);
    for (const PickleValue* item : v.items) {
      if (absl::Status s = Fill(*item, shape, dim + 1, budget, out); !s.ok()) return s;
    }
    return absl::OkStatus();
  }
  if (v.kind == Kind::kArray) {
    const std::vector<int64_t> rest(shape.begin() + dim, shape.end());
    if (v.array->shape != rest) return Inhomogeneous();
    if (v.array->dtype.kind == 'O') {
      // Object arrays hold their elements as a list; only numbers convert.
      if (v.array->data == nullptr) {
        return absl::InvalidArgumentError("an object array without data");
      }
      for (const PickleValue* item : v.array->data->items) {
        if (!IsScalar(*item)) return NotNumbers(*item);
        out->push_back(ScalarValue(*item));
      }
      return absl::OkStatus();
    }
    absl::StatusOr<ArrayBytes> bytes = BytesOf(v);
    if (!bytes.ok()) return bytes.status();
    absl::StatusOr<std::vector<float>> values = ToFloats(*bytes);
    if (!values.ok()) return values.status();
    out->insert(out->end(), values->begin(), values->end());
    return absl::OkStatus();
  }
  if (!IsScalar(v)) return NotNumbers(v);
  if (dim != shape.size()) return Inhomogeneous();
  out->push_back(ScalarValue(v));
  return absl::OkStatus();
}

// One path: a str, or a NumPy str scalar (pickled as a 0-d unicode array).
absl::StatusOr<std::string> AsString(const PickleValue& v) {
  if (v.kind == Kind::kStr) return std::string(v.text);
  if (v.kind == Kind::kArray && v.array->dtype.kind == 'U' && v.array->shape.empty()) {
    absl::StatusOr<ArrayBytes> bytes = BytesOf(v);
    if (!bytes.ok()) return bytes.status();
    absl::StatusOr<std::vector<std::string>> strings = ToStrings(*bytes);
    if (!strings.ok()) return strings.status();
    return std::move((*strings)[0]);
  }
  return absl::InvalidArgumentError(absl::StrCat("expected a str, got ", v.TypeName()));
}

}  // namespace

absl::StatusOr<FloatArray> AsFloatArray(const PickleValue& value, ConversionBudget& budget) {
  FloatArray array;
  if (absl::Status s = InferShape(value, &array.shape); !s.ok()) return s;
  std::optional<int64_t> count = CountElements(array.shape);
  if (!count.has_value() || !budget.Spend(*count)) return OverBudget(budget);
  array.values.reserve(*count);
  if (absl::Status s = Fill(value, array.shape, 0, budget, &array.values); !s.ok()) return s;
  return array;
}

absl::StatusOr<std::vector<std::string>> AsStringList(const PickleValue& value,
                                                      ConversionBudget& budget) {
  const std::vector<PickleValue*>* items = nullptr;
  if (value.is_sequence()) {
    items = &value.items;
  } else if (value.kind == Kind::kArray && value.array->shape.size() == 1) {
    if (value.array->dtype.kind == 'U') {
      absl::StatusOr<ArrayBytes> bytes = BytesOf(value);
      if (!bytes.ok()) return bytes.status();
      if (!budget.Spend(value.array->shape[0])) return OverBudget(budget);
      return ToStrings(*bytes);
    }
    if (value.array->dtype.kind == 'O' && value.array->data != nullptr) {
      items = &value.array->data->items;
    }
  }
  if (items == nullptr) {
    return absl::InvalidArgumentError(
        absl::StrCat("expected a list of str, got ", value.TypeName()));
  }
  if (!budget.Spend(static_cast<int64_t>(items->size()))) return OverBudget(budget);
  std::vector<std::string> strings;
  strings.reserve(items->size());
  for (size_t i = 0; i < items->size(); ++i) {
    absl::StatusOr<std::string> s = AsString(*(*items)[i]);
    if (!s.ok()) {
      return absl::InvalidArgumentError(absl::StrCat("item ", i, ": ", s.status().message()));
    }
    strings.push_back(*std::move(s));
  }
  return strings;
}

}  // namespace diffclone::dataset
