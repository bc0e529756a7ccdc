#!/usr/bin/env bash
# Quick-start command 2: set up (if needed) and run the test suite on the CPU sim.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$ROOT"
# Three test processes (PYTEST_WORKERS=0: one), each test file in one of them, so the files' shared runs
# are made once per process, and one process's env steps overlap the others' waits; the files run
# heaviest first (conftest.FILE_SECONDS), so the processes finish together.
exec python -m pytest -n "${PYTEST_WORKERS:-3}" --dist loadfile --no-loadscope-reorder "$@"
