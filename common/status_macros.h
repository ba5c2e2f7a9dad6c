// DC_RETURN_IF_ERROR(expr) and DC_ASSIGN_OR_RETURN(lhs, expr): return the absl::Status from the
// enclosing function when `expr` is not OK. For code that checks many fields and calls in a row
// (file formats, metadata, start-up), where an if per check would bury the checks themselves.
// absl 2022 has no such macros of its own.
#ifndef DIFFCLONE_COMMON_STATUS_MACROS_H_
#define DIFFCLONE_COMMON_STATUS_MACROS_H_

#include <utility>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

#define DC_RETURN_IF_ERROR(expr)              \
  do {                                        \
    if (absl::Status _s = (expr); !_s.ok()) { \
      return _s;                              \
    }                                         \
  } while (0)

// `expr` is an absl::StatusOr<T>. On error, returns its status; otherwise moves its value into
// `lhs`, which may declare a variable (`auto x`, `const Foo& y`) or name an existing one. It
// expands to several statements, so it cannot be the body of an unbraced if or loop.
#define DC_ASSIGN_OR_RETURN(lhs, expr) \
  DC_ASSIGN_OR_RETURN_IMPL_(DC_STATUS_MACROS_CONCAT_(dc_statusor_, __LINE__), lhs, expr)

#define DC_ASSIGN_OR_RETURN_IMPL_(statusor, lhs, expr)     \
  auto statusor = (expr);                                  \
  if (!statusor.ok()) return std::move(statusor).status(); \
  lhs = std::move(statusor).value()

#define DC_STATUS_MACROS_CONCAT_INNER_(a, b) a##b
#define DC_STATUS_MACROS_CONCAT_(a, b) DC_STATUS_MACROS_CONCAT_INNER_(a, b)

#endif  // DIFFCLONE_COMMON_STATUS_MACROS_H_
