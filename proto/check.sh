#!/usr/bin/env bash
# proto/check.sh [TOOLS_DIR]: diffclone.v1 stays compatible with the robots and bridges that use
# it (docs/api.md, "Compatibility"). With buf (npm package @bufbuild/buf, installed into
# TOOLS_DIR, default build/tools, on first use: the only download, from the npm registry):
#   1. `buf lint` of proto/ (proto/buf.yaml);
#   2. `buf breaking` of the working tree against HEAD: what is not committed yet;
#   3. `buf breaking` of every commit since kFrozenAt that changed proto/, against its parent:
#      so a change breaks the build wherever in a series of commits it lands.
# Exit 0 when all pass; buf's findings name the file, line and element.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD
tools=$(realpath -m "${1:-build/tools}")
buf_version=1.76.0
# diffclone.v1 as robots in the field run it: the commit from which every change is checked.
frozen_at=ea21d5ba26a5e6c62e5ecc429800e6d1d103a25e

buf=$tools/node_modules/.bin/buf
if [[ ! -x $buf || $("$buf" --version 2>/dev/null) != "$buf_version" ]]; then
  command -v npm >/dev/null || { echo "proto/check.sh: npm is missing (scripts/install_deps.sh)" >&2; exit 1; }
  echo "proto/check.sh: installing @bufbuild/buf@$buf_version into $tools" >&2
  npm install --prefix "$tools" --no-save --no-audit --no-fund --loglevel=error \
    "@bufbuild/buf@$buf_version" >&2
fi

(cd proto && "$buf" lint)
echo "buf lint: ok"

if ! git -C "$repo" rev-parse --verify -q HEAD >/dev/null; then
  echo "proto/check.sh: not a git checkout with commits: nothing to check against" >&2
  exit 1
fi
if ! git -C "$repo" cat-file -e "$frozen_at^{commit}" 2>/dev/null &&
  [[ $(git -C "$repo" rev-parse --is-shallow-repository) == true ]]; then
  git -C "$repo" fetch -q --unshallow 2>/dev/null || true
fi
since=$frozen_at
if ! git -C "$repo" cat-file -e "$frozen_at^{commit}" 2>/dev/null; then
  # A shallow clone that cannot fetch: the commits it has are checked, and it says so.
  since=$(git -C "$repo" rev-list --max-parents=0 HEAD | tail -1)
  echo "proto/check.sh: WARNING: ${frozen_at:0:7} is not in this clone; checking from ${since:0:7}" >&2
fi
git_input() { echo "$repo/.git#ref=$(git -C "$repo" rev-parse "$1"),subdir=proto"; }

"$buf" breaking proto --against "$(git_input HEAD)"
echo "buf breaking: the working tree against HEAD: ok"
checked=0
for commit in $(git -C "$repo" rev-list --reverse "$since..HEAD" -- proto); do
  "$buf" breaking "$(git_input "$commit")" --against "$(git_input "$commit^")" ||
    { echo "proto/check.sh: commit $(git -C "$repo" log -1 --format='%h %s' "$commit") breaks diffclone.v1" >&2; exit 1; }
  checked=$((checked + 1))
done
echo "buf breaking: $checked commit(s) since ${since:0:7} that changed proto/, each against its parent: ok"
