#!/usr/bin/env bash
# Idempotent set-up shared by the quick-start commands: a virtual environment in
# the checkout with the pinned packages, and a Vulkan device that SAPIEN accepts.
# Source it (it activates the venv); a second run on a set-up machine takes seconds.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PYTHON="${PYTHON:-python3}"

log() { echo "[setup] $*" >&2; }
die() { echo "[setup] ERROR: $*" >&2; exit 1; }

# --- Python packages -------------------------------------------------------
# Reinstall only when pyproject.toml changed since the last successful install.
if [ ! -x "$VENV/bin/python" ]; then
  log "creating virtual environment in $VENV"
  "$PYTHON" -m venv "$VENV" || die "could not create a venv with $PYTHON (on Debian: apt-get install python3-venv)"
fi
stamp="$VENV/.aced-installed"
want="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  log "installing pinned packages (first run: about a minute plus downloads)"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -e "$ROOT[test]"
  # Let ManiSkill's own tools (replay_trajectory, ...) see our tasks: see aced_maniskill/autoload.py.
  site="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  echo "import importlib.util as u; s = u.spec_from_file_location('aced_maniskill_autoload', '$ROOT/aced_maniskill/autoload.py'); s.loader.exec_module(u.module_from_spec(s))" > "$site/aced_maniskill_autoload.pth"
  echo "$want" > "$stamp"
fi
# shellcheck disable=SC1091
source "$VENV/bin/activate"

# --- Vulkan device for SAPIEN ----------------------------------------------
# SAPIEN needs one even for state-only simulation (every cube gets a render material).
has_render_device() {
  python - <<'PY' >/dev/null 2>&1
import warnings
warnings.simplefilter("ignore")
import sapien
sapien.render.get_device_summary()
PY
}

install_lavapipe() {
  [ "$(id -u)" = 0 ] || return 1
  [ -r /etc/os-release ] || return 1
  # shellcheck disable=SC1091
  . /etc/os-release
  [ "${ID:-}" = debian ] || return 1
  export DEBIAN_FRONTEND=noninteractive
  case "${VERSION_CODENAME:-}" in
    bookworm)
      # Debian 12's Mesa 22.3 lavapipe lacks descriptorBindingPartiallyBound; backports has 25.x.
      if ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d/; then
        log "adding bookworm-backports to apt sources"
        cat > /etc/apt/sources.list.d/bookworm-backports.sources <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
      fi
      apt-get update -qq
      apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
      ;;
    *)
      apt-get update -qq
      apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
      ;;
  esac
}

if ! has_render_device; then
  log "SAPIEN finds no Vulkan device; trying to install Mesa's lavapipe (Mesa >= 23)"
  install_lavapipe || true
  has_render_device || die "SAPIEN still finds no Vulkan device.
  SAPIEN needs one even without rendering. Fix it by hand with one of:
    - an NVIDIA GPU with its Vulkan driver (nvidia_icd.json under /usr/share/vulkan/icd.d), or
    - Mesa's lavapipe, version 23 or newer: on Debian 13 'apt-get install mesa-vulkan-drivers libvulkan1';
      on Debian 12 enable bookworm-backports and 'apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1'.
  Check with: python -c 'import sapien; print(sapien.render.get_device_summary())'"
  log "Vulkan device ready"
fi
