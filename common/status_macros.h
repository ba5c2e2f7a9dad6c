// DC_RETURN_IF_ERROR(expr): returns the absl::Status `expr` gives from the enclosing function
// when it is not OK. For code that checks many fields in a row (file formats, metadata), where
// an if per check would bury the checks themselves. absl 2022 has no such macro of its own.
#ifndef DIFFCLONE_COMMON_STATUS_MACROS_H_
#define DIFFCLONE_COMMON_STATUS_MACROS_H_

#include "absl/status/status.h"

#define DC_RETURN_IF_ERROR(expr)              \
  do {                                        \
    if (absl::Status _s = (expr); !_s.ok()) { \
      return _s;                              \
    }                                         \
  } while (0)

#endif  // DIFFCLONE_COMMON_STATUS_MACROS_H_
