#!/usr/bin/env bash
# Print the path of a Python >= 3.12: first on PATH, then through pyenv. Exit 1 with a reason if none.
set -u
ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; }
for name in python3.12 python3.13 python3.14 python3 python; do
  p=$(command -v "$name" 2>/dev/null) || continue
  if ok "$p"; then "$p" -c 'import sys; print(sys.executable)'; exit 0; fi
done
if command -v pyenv >/dev/null 2>&1 || [ -d "${PYENV_ROOT:-$HOME/.pyenv}/versions" ]; then
  root=${PYENV_ROOT:-$HOME/.pyenv}
  for p in $(ls -d "$root"/versions/3.1[2-9]*/bin/python3 2>/dev/null | sort -V); do
    if ok "$p"; then echo "$p"; exit 0; fi
  done
fi
echo "no Python >= 3.12 found on PATH or through pyenv: install one (lerobot 0.5+ needs it)" >&2
exit 1
