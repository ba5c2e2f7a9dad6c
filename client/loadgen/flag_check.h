// A dry run of absl's command-line parsing that reports instead of exiting.
//
// absl::ParseCommandLine exits with status 1 on an unknown flag or a malformed value, but
// diffclone_loadgen keeps 1 for "the server could not be reached" and promises 2 for bad
// usage. Checking the arguments first, with absl's public flag reflection and the same
// syntax (-name / --name, =value or the next argument, --noname for bools, "--" ends
// flags), lets the tool exit 2 with the problem named before absl ever sees a bad flag.
#ifndef DIFFCLONE_CLIENT_LOADGEN_FLAG_CHECK_H_
#define DIFFCLONE_CLIENT_LOADGEN_FLAG_CHECK_H_

#include <string>

#include "absl/status/status.h"
#include "absl/strings/string_view.h"
#include "absl/types/span.h"

namespace diffclone::loadgen {

// InvalidArgument naming the first unknown flag, missing value or unparsable value.
// Values that parse are also set (absl::ParseCommandLine then sets them again). absl's own
// flags (--help*, --version, --flagfile, --fromenv, --tryfromenv, --undefok) are left to it.
absl::Status CheckCommandLine(int argc, char** argv);

// Whether the arguments ask for plain help (-h, -help, --help without a value). absl's own
// --help exits with status 1, which this tool reserves for an unreachable server.
bool WantsHelp(int argc, char** argv);

// `usage` followed by the flags defined in files whose path contains one of
// `file_substrings`, sorted, with their defaults; one-letter flags are shown with one dash, as
// they are typed.
std::string HelpText(absl::string_view usage, absl::Span<const absl::string_view> file_substrings);

}  // namespace diffclone::loadgen

#endif  // DIFFCLONE_CLIENT_LOADGEN_FLAG_CHECK_H_
