#!/usr/bin/env bash
# Idempotent set-up: system libraries for CPU rendering, a virtual environment, CPU torch, mapvla with extras.
# Sourced by scripts/demo.sh and scripts/test.sh. Set MAPVLA_VENV to use another environment folder.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${MAPVLA_VENV:-$ROOT/.venv}"
PY="${MAPVLA_PYTHON:-python3}"

need_libs=()
for lib in libEGL.so.1 libOSMesa.so.6 libGL.so.1; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || need_libs+=("$lib")
done
if [ "${#need_libs[@]}" -gt 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "[mapvla] installing rendering libraries (${need_libs[*]} missing)" >&2
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get install -y -q libegl1 libegl-mesa0 libgl1 libglx-mesa0 libgles2 libosmesa6 >/dev/null 2>&1 || {
    $SUDO apt-get update -q >/dev/null 2>&1 && \
    $SUDO apt-get install -y -q libegl1 libegl-mesa0 libgl1 libglx-mesa0 libgles2 libosmesa6 >/dev/null; }
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[mapvla] creating virtual environment $VENV" >&2
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.mapvla-installed"
want="$(cat "$ROOT/pyproject.toml" | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[mapvla] installing torch (CPU) and mapvla[libero,dev]" >&2
  "$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
  # torch first, pinned: a bare 'torch' requirement would pull a multi-GB CUDA build
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
  "$VENV/bin/python" -m pip install -q -e "$ROOT[libero,dev]"
  echo "$want" > "$stamp"
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PATH="$VENV/bin:$PATH"
