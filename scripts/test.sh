#!/usr/bin/env bash
# Quick-start command 2: set up (if needed) and run the test suite on the CPU sim.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$ROOT"
exec python -m pytest "$@"
