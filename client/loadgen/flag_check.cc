#include "client/loadgen/flag_check.h"

#include <algorithm>
#include <string>
#include <vector>

#include "absl/container/flat_hash_set.h"
#include "absl/flags/commandlineflag.h"
#include "absl/flags/reflection.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/string_view.h"

namespace diffclone::loadgen {
namespace {

bool IsAbslOwnFlag(absl::string_view name) {
  static const auto* const kNames = new absl::flat_hash_set<absl::string_view>{
      "help",    "helpfull", "helpshort", "helppackage", "helpon",  "helpmatch",
      "version", "flagfile", "fromenv",   "tryfromenv",  "undefok", "only_check_args"};
  return kNames->contains(name);
}

bool TakesValue(absl::string_view name) {
  // Among absl's own flags, these are the non-boolean ones.
  return name == "helpon" || name == "helpmatch" || name == "flagfile" || name == "fromenv" ||
         name == "tryfromenv" || name == "undefok";
}

// Words of `text` in lines of at most `width` characters, each line prefixed by `indent`.
std::string Wrap(absl::string_view text, size_t width, absl::string_view indent) {
  std::string out;
  std::string line;
  for (absl::string_view word : absl::StrSplit(text, ' ', absl::SkipEmpty())) {
    if (!line.empty() && indent.size() + line.size() + 1 + word.size() > width) {
      absl::StrAppend(&out, indent, line, "\n");
      line.clear();
    }
    absl::StrAppend(&line, line.empty() ? "" : " ", word);
  }
  if (!line.empty()) absl::StrAppend(&out, indent, line, "\n");
  return out;
}

}  // namespace

bool WantsHelp(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    const absl::string_view arg = argv[i];
    if (arg == "--") return false;
    if (arg == "-h" || arg == "-help" || arg == "--help") return true;
  }
  return false;
}

std::string HelpText(absl::string_view usage, absl::Span<const absl::string_view> file_substrings) {
  std::vector<const absl::CommandLineFlag*> flags;
  for (const auto& [name, flag] : absl::GetAllFlags()) {
    for (absl::string_view file : file_substrings) {
      if (absl::StrContains(flag->Filename(), file)) {
        flags.push_back(flag);
        break;
      }
    }
  }
  std::sort(flags.begin(), flags.end(),
            [](const auto* a, const auto* b) { return a->Name() < b->Name(); });
  std::string out = absl::StrCat(usage, "\n\nFlags:\n");
  for (const absl::CommandLineFlag* flag : flags) {
    const std::string name =
        std::string(flag->Name().size() == 1 ? "-" : "--") + std::string(flag->Name());
    const std::string default_value = flag->DefaultValue();
    absl::StrAppend(&out, "  ", name,
                    default_value.empty() ? std::string(" (default: unset)")
                                          : absl::StrCat(" (default: ", default_value, ")"),
                    "\n", Wrap(flag->Help(), 94, "      "));
  }
  return out;
}

absl::Status CheckCommandLine(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    absl::string_view arg = argv[i];
    if (arg == "--") break;
    if (arg.size() < 2 || arg[0] != '-') continue;  // Positional ("-" included).
    const absl::string_view dashes = absl::StartsWith(arg, "--") ? "--" : "-";
    arg.remove_prefix(dashes.size());
    absl::string_view name = arg;
    absl::string_view value;
    bool has_value = false;
    if (const size_t eq = arg.find('='); eq != absl::string_view::npos) {
      name = arg.substr(0, eq);
      value = arg.substr(eq + 1);
      has_value = true;
    }
    if (IsAbslOwnFlag(name)) {
      if (TakesValue(name) && !has_value) ++i;
      continue;
    }
    absl::CommandLineFlag* flag = absl::FindCommandLineFlag(name);
    if (flag == nullptr && absl::StartsWith(name, "no")) {
      absl::CommandLineFlag* negated = absl::FindCommandLineFlag(name.substr(2));
      if (negated != nullptr && negated->IsOfType<bool>()) {
        if (has_value) {
          return absl::InvalidArgumentError(
              absl::StrCat(dashes, name, ": a negated boolean flag takes no value"));
        }
        continue;
      }
    }
    if (flag == nullptr) {
      return absl::InvalidArgumentError(
          absl::StrCat("unknown flag ", dashes, name, " (see --help)"));
    }
    if (flag->IsOfType<bool>() && !has_value) continue;
    if (!has_value) {
      if (i + 1 >= argc) {
        return absl::InvalidArgumentError(absl::StrCat(dashes, name, " needs a value"));
      }
      value = argv[++i];
    }
    std::string error;
    if (!flag->ParseFrom(value, &error)) {
      return absl::InvalidArgumentError(
          absl::StrCat(dashes, name, ": cannot use '", value, "': ", error));
    }
  }
  return absl::OkStatus();
}

}  // namespace diffclone::loadgen
