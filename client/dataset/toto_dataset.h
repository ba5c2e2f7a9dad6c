// TOTO pickles from bytes already in memory: LoadTotoPickle reads the file and calls this.
#ifndef DIFFCLONE_CLIENT_DATASET_TOTO_DATASET_H_
#define DIFFCLONE_CLIENT_DATASET_TOTO_DATASET_H_

#include <string>

#include "absl/status/statusor.h"
#include "client/dataset/dataset.h"

namespace diffclone::dataset {

// `path` names the pickle in errors, and its folder is where relative cam0c paths start
// (unless options.toto_image_root says otherwise).
absl::StatusOr<Dataset> ParseTotoPickle(std::string contents, const std::string& path,
                                        const LoadOptions& options = {});

}  // namespace diffclone::dataset

#endif  // DIFFCLONE_CLIENT_DATASET_TOTO_DATASET_H_
