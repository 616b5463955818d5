#!/usr/bin/env bash
# Print the path of a Python >= 3.12 (lerobot 0.6 needs it). 3.12 is preferred: the pinned set was
# verified on it. Looks on PATH, then in pyenv (these machines ship pyenv's 3.12.1).
set -u
ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; }
is312() { "$1" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' 2>/dev/null; }
candidates=""
for name in python3.12 python3 python3.13; do
  path=$(command -v "$name" 2>/dev/null) && candidates="$candidates $path"
done
if command -v pyenv >/dev/null 2>&1; then
  for version in $(pyenv versions --bare 2>/dev/null | sort -V); do
    candidates="$candidates $(pyenv root)/versions/$version/bin/python3"
  done
fi
candidates="$candidates $(ls -d "$HOME"/.pyenv/versions/3.1[2-9]*/bin/python3 2>/dev/null)"
for path in $candidates; do [ -x "$path" ] && is312 "$path" && { echo "$path"; exit 0; }; done
for path in $candidates; do [ -x "$path" ] && ok "$path" && { echo "$path"; exit 0; }; done
echo "error: no Python >= 3.12 found (lerobot 0.6 needs it); install one, e.g. 'pyenv install 3.12'" >&2
exit 1
