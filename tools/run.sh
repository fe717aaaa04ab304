#!/usr/bin/env bash
# The README's two commands: `bash tools/run.sh demo` and `bash tools/run.sh test`.
# Each first runs the idempotent set-up (system Vulkan driver, venv, dependencies).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${METAGRASP_VENV:-$ROOT/.venv}"
job="${1:-}"
case "$job" in
    demo|test) shift ;;
    *) echo "usage: bash tools/run.sh demo|test [ARGS...]" >&2; exit 2 ;;
esac
bash "$ROOT/tools/setup.sh"
cd "$ROOT"
if [ "$job" = demo ]; then
    exec "$VENV/bin/metagrasp" demo "$@"
fi
exec "$VENV/bin/python" -m pytest "$@"
