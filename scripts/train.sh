#!/usr/bin/env bash
# Quick-start command 1: set up (if needed) and train ACED + BC with PPO on PickCubeBinary-v1
# with its default demos (generated if missing). Extra arguments go to scripts/ppo_aced.py.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$ROOT"
exec python scripts/ppo_aced.py --env-id PickCubeBinary-v1 "$@"
