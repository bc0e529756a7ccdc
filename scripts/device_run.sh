#!/usr/bin/env bash
# Runs scripts/device_check.py on this workplace's bare GPU machine (PyTorch there, no ManiSkill, no network),
# from what scripts/device_bundle.sh put in .device/. Build the bundle first, here:
#     bash scripts/device_bundle.sh
# then call the device tool's `run` with
#     carry:   [".device", "demos/PickCubeBinary-v1", "demos/StackCubeBinary-v1"]
#     command: bash scripts/device_run.sh            (extra arguments go to device_check.py, e.g. --only parity)
# The report lands in $OUT/device_check/ (device_check.json, device_check.md and the training logs).
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
SITE="${DEVICE_SITE:-/tmp/aced_site}"
[ -f .device/site.tar.xz ] || { echo "error: .device/site.tar.xz not found: run scripts/device_bundle.sh and carry .device" >&2; exit 2; }
if [ ! -d "$SITE/mani_skill" ]; then
  mkdir -p "$SITE" && tar xJf .device/site.tar.xz -C "$SITE"
fi
if [ -d .device/gl ] && ! ldconfig -p | grep -q libvulkan.so.1; then
  for f in .device/gl/*.deb; do dpkg -x "$f" /; done
  ldconfig
fi
# The package as an editable install lays it out: aced_maniskill/, with tasks/ as aced_maniskill.tasks.
mkdir -p "$SITE/aced_maniskill"
ln -sf "$ROOT"/aced_maniskill/*.py "$SITE/aced_maniskill/"
ln -sfn "$ROOT/tasks" "$SITE/aced_maniskill/tasks"
# PYTHONSAFEPATH: the checkout's own aced_maniskill/ (which lacks tasks/) must not shadow that layout.
export PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 PYTHONSAFEPATH=1
if [ -f /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json ] && [ -z "${VK_DRIVER_FILES:-}" ]; then
  export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
  export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
fi
REPORT="${OUT:-$ROOT/device_check}/device_check"
mkdir -p "$REPORT"
python3 -c "import aced_maniskill, mani_skill, sapien, torch; print('imports ok: torch', torch.__version__, 'cuda', torch.cuda.is_available())" || exit 3
python3 scripts/device_check.py --out "$REPORT" "$@" 2>&1 | tee "$REPORT/console.log"
exit "${PIPESTATUS[0]}"
