#!/usr/bin/env bash
# Set up (idempotent) and run the main job: a short, real run of the MAP-VLA pipeline on LIBERO-Long with the
# committed base policy and memory library, then a small report in runs/demo/report/. Extra arguments go to
# `mapvla run` (e.g. --run.workers 1).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/bootstrap.sh"
cd "$ROOT"
mapvla run --preset demo "$@"
echo "open runs/demo/report/report.md"
