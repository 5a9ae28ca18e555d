#!/usr/bin/env bash
# Idempotent set-up: system libraries for CPU rendering, a virtual environment, CPU torch, mapvla with extras.
# Sourced by scripts/demo.sh and scripts/test.sh. Set MAPVLA_VENV to use another environment folder.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${MAPVLA_VENV:-$ROOT/.venv}"
PY="${MAPVLA_PYTHON:-python3}"

# One soname per package installed below (ldconfig lists sonames: Debian's libosmesa6 provides libOSMesa.so.8,
# older releases libOSMesa.so.6, so any version counts).
# Read the cache once: under pipefail, 'ldconfig -p | grep -q' fails whenever grep exits early (SIGPIPE).
LDCONFIG="$(command -v ldconfig || echo /sbin/ldconfig)"  # /sbin is not on every user's PATH
have_libs="$("$LDCONFIG" -p 2>/dev/null || true)"
need_libs=()
for lib in 'libEGL\.so\.1' 'libEGL_mesa\.so\.0' 'libGL\.so\.1' 'libGLX_mesa\.so\.0' 'libGLESv2\.so\.2' \
           'libOSMesa\.so\.[0-9]+'; do
  grep -qE "[[:space:]]${lib}[[:space:]]" <<<"$have_libs" || need_libs+=("${lib//\\/}")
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
# openpi's client (the reference client of the serving tests) pins numpy<2, which would downgrade LIBERO's numpy 2
# and break opencv: install it without its dependencies, then the ones it needs at run time.
if ! "$VENV/bin/python" -c "import openpi_client, msgpack, websockets, tree" >/dev/null 2>&1; then
  echo "[mapvla] installing openpi-client 0.1.2 (without its numpy<2 pin)" >&2
  "$VENV/bin/python" -m pip install -q --no-deps "openpi-client==0.1.2"
  "$VENV/bin/python" -m pip install -q "msgpack>=1.0.5" "websockets>=13" "dm-tree>=0.1.8"
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PATH="$VENV/bin:$PATH"
