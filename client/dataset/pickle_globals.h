// The restricted pickle reader's allow-list, and what REDUCE and BUILD make with each allowed
// global. Nothing is imported or called: each global stands for a constructor written here.
#ifndef DIFFCLONE_CLIENT_DATASET_PICKLE_GLOBALS_H_
#define DIFFCLONE_CLIENT_DATASET_PICKLE_GLOBALS_H_

#include <optional>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "client/dataset/pickle_value.h"

namespace diffclone::dataset {

struct AllowedGlobal {
  Global global;
  absl::string_view name;  // "module.name", as Python spells it today.
};

// The allowed (module, name) pairs, or nullopt for any other. The list is demos.py's
// (_ArraysOnlyUnpickler.ALLOWED) plus what pickle.dump itself emits for numpy arrays under
// protocols 2 and 5 (_codecs.encode, builtins.bytes, numpy.core.numeric._frombuffer), with
// Python 2's __builtin__ and NumPy 2's numpy._core spellings of the same names.
std::optional<AllowedGlobal> FindAllowedGlobal(absl::string_view module, absl::string_view name);

// REDUCE: the value `callable(*args)` would build; `args` is a tuple. Errors say what is wrong
// with the arguments (the reader adds the file and the offset).
absl::StatusOr<PickleValue*> CallGlobal(const PickleValue& callable, const PickleValue& args,
                                        PickleArena& arena);

// BUILD: `target.__setstate__(state)` for a numpy.dtype or numpy.ndarray.
absl::Status ApplyState(PickleValue& target, const PickleValue& state, PickleArena& arena);

// The code points of valid UTF-8 (surrogates allowed, as pickle's 'surrogatepass' decodes);
// false at the first invalid sequence.
bool DecodeUtf8(absl::string_view text, std::vector<uint32_t>* code_points);

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_PICKLE_GLOBALS_H_
