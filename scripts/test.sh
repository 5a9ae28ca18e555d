#!/usr/bin/env bash
# Set up (idempotent) and run the test suite: ruff, then pytest (simulator tests included when LIBERO is installed).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/bootstrap.sh"
cd "$ROOT"
ruff check src tests benchmarks scripts
ruff format --check src tests benchmarks scripts
# exit code 5 (no tests collected) is a failure here, as is any other non-zero code
pytest -q -m "not slow" "$@"
# LeRobot's PI0 / PI05 / SmolVLA adapters: their own Python 3.12 environment (.venv-lerobot, built idempotently)
bash "$ROOT/scripts/bootstrap_lerobot.sh"
MUJOCO_GL="${MUJOCO_GL:-egl}" "$ROOT/.venv-lerobot/bin/python" -m pytest -q -m "not slow" tests/test_lerobot_*.py
