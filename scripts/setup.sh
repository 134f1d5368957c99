#!/usr/bin/env bash
# Set up everything Scan to CAD needs, idempotently:
#   system library libusb-1.0-0 (open3d), .venv (add-on + tests), .venv-train (training),
#   and the link <venv>/site-packages/scan_to_cad -> repository root.
# Usage: scripts/setup.sh [--no-train]      (quick when already done: stamps keyed by requirements hash)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
WITH_TRAIN=1
[ "${1:-}" = "--no-train" ] && WITH_TRAIN=0

log() { echo "[setup] $*"; }

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }

APT_UPDATED=0
apt_install() {
  command -v apt-get >/dev/null || { log "apt-get not found: please install $* yourself"; return 1; }
  if [ "$APT_UPDATED" = 0 ]; then as_root apt-get update -qq; APT_UPDATED=1; fi
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq "$@"
}

# Python 3.11 (bpy 5.0 is built for it)
PY=""
for cand in "${PYTHON:-}" python3.11 python3; do
  [ -n "$cand" ] || continue
  if command -v "$cand" >/dev/null && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
    PY="$cand"; break
  fi
done
[ -n "$PY" ] || { echo "Python 3.11 is required (set PYTHON=/path/to/python3.11)" >&2; exit 1; }

# open3d loads libusb-1.0 at import time
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  log "installing libusb-1.0-0"
  apt_install libusb-1.0-0
fi
# the extension build strips debug sections from the Linux wheels (tools/build_extension.py)
if ! command -v objcopy >/dev/null; then
  log "installing binutils (objcopy)"
  apt_install binutils || true
fi

make_env() {  # make_env <dir> <requirements file>
  local dir="$1" req="$2" stamp="$1/.s2c-requirements.sha256" want
  want="$(sha256sum "$req" | cut -d' ' -f1)"
  if [ -x "$dir/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    log "$dir is up to date"
  else
    if [ ! -x "$dir/bin/python" ]; then
      log "creating $dir"
      if ! "$PY" -m venv "$dir" 2>/dev/null; then
        rm -rf "$dir"
        apt_install python3.11-venv || apt_install python3-venv
        "$PY" -m venv "$dir"
      fi
    fi
    log "installing $req into $dir"
    "$dir/bin/python" -m pip install --disable-pip-version-check -q -r "$req"
    echo "$want" > "$stamp"
  fi
  local site
  site="$("$dir/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  if [ "$(readlink "$site/scan_to_cad" 2>/dev/null)" != "$ROOT" ]; then
    rm -rf "$site/scan_to_cad"
    ln -s "$ROOT" "$site/scan_to_cad"
    log "linked $site/scan_to_cad -> $ROOT"
  fi
}

make_env .venv requirements.txt
if [ "$WITH_TRAIN" = 1 ]; then
  make_env .venv-train requirements-train.txt
fi
log "done"
