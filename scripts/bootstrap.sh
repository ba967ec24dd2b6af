#!/usr/bin/env bash
# Set up the project from nothing: uv, a Python 3.12 interpreter, and the locked .venv.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v uv >/dev/null 2>&1; then
  export PATH="$HOME/.local/bin:$PATH"
  if ! command -v uv >/dev/null 2>&1; then
    echo "bootstrap: installing uv" >&2
    python3 -m pip install --quiet --user uv 2>/dev/null || python3 -m pip install --quiet uv
  fi
fi
UV=$(command -v uv || echo "$HOME/.local/bin/uv")

# Python 3.12: what uv already knows, else pyenv's, else let uv fetch one.
PY=""
if "$UV" python find 3.12 >/dev/null 2>&1; then
  PY=$("$UV" python find 3.12)
else
  for cand in "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /root/.pyenv/versions/3.12*/bin/python3.12; do
    [ -x "$cand" ] && PY="$cand"
  done
fi
if [ -n "$PY" ]; then export UV_PYTHON="$PY"; export UV_PYTHON_DOWNLOADS=never; fi

# --inexact: a user who added an extra (uv sync --extra ray) keeps it; LVS_EXTRAS=ray adds it here
"$UV" sync --frozen --inexact ${LVS_EXTRAS:+--extra "$LVS_EXTRAS"} ${PY:+--python "$PY"} >&2
echo "$UV"
