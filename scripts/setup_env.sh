#!/usr/bin/env bash
# Creates .venv/ at the repo root with a Python >= 3.12 and installs the project into it.
# Pins every package to constraints.txt (SFM_UNPINNED=1: pyproject.toml's ranges only). A second run
# with the same dependency set returns in a second (the stamp below).
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.venv
pins=(-c constraints.txt)
if [ -n "${SFM_UNPINNED:-}" ]; then pins=(); fi
stamp="$venv/.installed-$(cat pyproject.toml constraints.txt scripts/setup_env.sh <(echo "${pins[*]-}") | sha256sum | cut -c1-16)"
if [ -f "$stamp" ]; then exit 0; fi

find_python() {
  local cand
  for cand in "${SFM_PYTHON:-}" python3.12 python3.13 python3; do
    [ -n "$cand" ] || continue
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then
      command -v "$cand"; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    for cand in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.(1[2-9])' | sort -V); do
      cand="$(pyenv root)/versions/$cand/bin/python"
      [ -x "$cand" ] && { echo "$cand"; return 0; }
    done
  fi
  return 1
}

if [ ! -x "$venv/bin/python" ]; then
  if ! py=$(find_python); then
    cat >&2 <<'MSG'
error: lerobot-sfm needs Python >= 3.12 (lerobot 0.6 requires it), and none was found.
Install one, then run this again, for example:
  pyenv install 3.12 && pyenv local 3.12        (pyenv)
  sudo apt install python3.12 python3.12-venv   (Debian/Ubuntu with deadsnakes)
  uv python install 3.12                        (uv)
Or point SFM_PYTHON at an interpreter: SFM_PYTHON=/path/to/python3.12 make test
MSG
    exit 1
  fi
  echo "creating $venv with $py ($("$py" --version))"
  "$py" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip
if ! "$venv/bin/python" -m pip install --progress-bar off -e '.[dev]' ${pins[@]+"${pins[@]}"}; then
  if [ ${#pins[@]} -gt 0 ]; then
    echo "error: installing under constraints.txt's pins failed (a pinned version without a wheel for this" >&2
    echo "platform or Python?). SFM_UNPINNED=1 make setup installs within pyproject.toml's ranges instead." >&2
  fi
  exit 1
fi
rm -f "$venv"/.installed-*
touch "$stamp"
