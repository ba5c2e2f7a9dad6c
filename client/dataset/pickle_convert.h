// Pickled values as the arrays a Trajectory holds: what `np.asarray(value, np.float32)` and
// `[str(p) for p in paths]` make of them in the Python reference (model/python/train/demos.py).
#ifndef DIFFCLONE_CLIENT_DATASET_PICKLE_CONVERT_H_
#define DIFFCLONE_CLIENT_DATASET_PICKLE_CONVERT_H_

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "client/dataset/pickle_value.h"

namespace diffclone::dataset {

struct FloatArray {
  std::vector<int64_t> shape;
  std::vector<float> values;  // C order.
};

// A bound on the work conversions may do. Pickle's memo lets a small file reference one big
// array many times (or nest lists of lists of the same list), which would otherwise expand
// into gigabytes; each value produced and each list visited spends one unit.
class ConversionBudget {
 public:
  explicit ConversionBudget(int64_t units) : left_(units), limit_(units) {}
  bool Spend(int64_t units) {
    if (units < 0 || units > left_) return false;
    left_ -= units;
    return true;
  }
  int64_t limit() const { return limit_; }

 private:
  int64_t left_, limit_;
};

// Numbers (int, float, bool), NumPy arrays of numbers or of such objects, NumPy scalars, and
// lists/tuples of them nested to a rectangular shape (up to 32 dimensions, as NumPy).
absl::StatusOr<FloatArray> AsFloatArray(const PickleValue& value, ConversionBudget& budget);

// A list or tuple of str (or NumPy str scalars), or a 1-D unicode or object array of them.
absl::StatusOr<std::vector<std::string>> AsStringList(const PickleValue& value,
                                                      ConversionBudget& budget);

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_PICKLE_CONVERT_H_
