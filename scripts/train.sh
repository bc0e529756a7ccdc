#!/usr/bin/env bash
# Quick-start command 1: set up (if needed), then train SAC + ACED with the demos in replay on
# PickCubeBinary-v1 from its default 100 demos (generated if missing) until convergence, and
# evaluate on 100 unseen initial states. Extra arguments go to scripts/sac_aced.py.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$ROOT"
exec python scripts/sac_aced.py --env-id PickCubeBinary-v1 --stop-on-convergence "$@"
