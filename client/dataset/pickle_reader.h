// A restricted pickle reader: a small pickle virtual machine for what `pickle.dump` writes for
// lists, dicts, tuples, str, bytes, int, float, bool, None and NumPy arrays under protocols 2 to
// 5. Globals outside an allow-list (pickle_globals.h) are refused, and nothing is ever imported
// or executed: an allowed global only selects a constructor written in C++.
#ifndef DIFFCLONE_CLIENT_DATASET_PICKLE_READER_H_
#define DIFFCLONE_CLIENT_DATASET_PICKLE_READER_H_

#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "client/dataset/pickle_value.h"

namespace diffclone::dataset {

// A loaded pickle: its root value and everything the root reaches, which views the file's bytes.
class PickleDocument {
 public:
  PickleDocument(const PickleDocument&) = delete;
  PickleDocument& operator=(const PickleDocument&) = delete;

  const PickleValue& root() const { return *root_; }
  const std::string& source() const { return source_; }
  // The pickle's size in bytes, and the values it made: bounds for what converting it may cost.
  size_t size() const { return contents_.size(); }
  size_t value_count() const { return arena_.size(); }

 private:
  friend absl::StatusOr<std::unique_ptr<PickleDocument>> ParsePickle(std::string contents,
                                                                     std::string source);
  PickleDocument() = default;

  std::string source_;
  std::string contents_;
  PickleArena arena_;
  const PickleValue* root_ = nullptr;
};

// Errors name `source` and the offset: "SOURCE: cannot read: truncated: ... at offset N", or
// "SOURCE: refusing to unpickle os.system: only numpy arrays are allowed (offset N)".
absl::StatusOr<std::unique_ptr<PickleDocument>> ParsePickle(std::string contents,
                                                            std::string source);
absl::StatusOr<std::unique_ptr<PickleDocument>> ReadPickleFile(const std::string& path);

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_PICKLE_READER_H_
