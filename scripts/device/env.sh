# Sourced by the device scripts, from the repository root: what scripts/device/prepare.sh put in .device/ made
# usable there (the EGL loaders unpacked, the wheels installed into /tmp/site), and `rb` for robloc's CLI.
D=.device
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl ROBLOC_CACHE=$PWD/$D/cache
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
for f in "$D"/gl/*.deb; do [ -e "$f" ] && dpkg -x "$f" /; done; ldconfig 2>/dev/null || true
[ -n "${SKIP_WHEELS:-}" ] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site "$D"/whl/*.whl
export PYTHONPATH=/tmp/site:$PWD/$D/site:$PWD/src
rb() { python3 -m robloc.cli "$@"; }
