#!/usr/bin/env bash
# Sets up the MuJoCo twin of the rig (twin/): the Debian packages MuJoCo's offscreen
# rendering needs (EGL on Mesa's llvmpipe; OSMesa only where EGL does not work), the
# virtual environment twin/.venv with twin/requirements.txt (franka-sim 1.1.7, MuJoCo,
# Pillow, pytest, all pinned), and the arm's MJCF in twin/build/. Idempotent: it skips
# whatever is already done, and redoes the venv when twin/requirements.txt changed or the
# venv no longer imports (a venv copied without its compiled modules). PYTHON=python3.11
# picks the interpreter (3.11 or newer: the config loader uses tomllib).
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=twin/.venv
PY="$VENV/bin/python"
REQ=twin/requirements.txt
STAMP="$VENV/.requirements.sha256"
ARM=twin/build/arm.xml
EGL_PKGS=(libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2)
OSMESA_PKGS=(libosmesa6)

say() { echo "twin-setup: $*"; }

missing_pkgs() {
  local p
  for p in "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || echo "$p"
  done
}

apt_install() {
  local need
  need=$(missing_pkgs "$@")
  if [ -z "$need" ]; then
    say "Debian packages present: $*"
    return
  fi
  command -v apt-get >/dev/null || { say "missing $need and no apt-get: install them by hand" >&2; exit 1; }
  [ "$(id -u)" = 0 ] || { say "missing $need: run as root (apt-get)" >&2; exit 1; }
  say "installing" $need
  apt-get update -qq
  # shellcheck disable=SC2086
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $need >/dev/null
}

venv_ok() {
  [ -x "$PY" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$(sha256sum "$REQ" | cut -d' ' -f1)" ] \
    && "$PY" -c 'import mujoco, franka_sim, numpy, PIL, pytest' 2>/dev/null
}

gl_works() {
  MUJOCO_GL=$1 PYOPENGL_PLATFORM=$1 "$PY" -c '
import mujoco
ctx = mujoco.GLContext(16, 16)
ctx.make_current()
ctx.free()' 2>/dev/null
}

# ---- Debian packages of offscreen rendering
if command -v dpkg-query >/dev/null; then
  apt_install "${EGL_PKGS[@]}"
else
  say "not a Debian system: make sure EGL (or OSMesa) and Mesa's drivers are installed"
fi

# ---- the virtual environment
if venv_ok; then
  say "$VENV is up to date with $REQ"
else
  "${PYTHON:-python3}" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
    || { say "${PYTHON:-python3} is older than 3.11 (set PYTHON)" >&2; exit 1; }
  if [ -e "$VENV" ] && ! { [ -x "$PY" ] && "$PY" -c 'import sys' 2>/dev/null; }; then
    say "$VENV is broken: recreating it"
    rm -rf "$VENV"
  fi
  if [ ! -x "$PY" ]; then
    say "creating $VENV with ${PYTHON:-python3}"
    "${PYTHON:-python3}" -m venv "$VENV"
  fi
  say "installing $REQ"
  "$PY" -m pip install --quiet --disable-pip-version-check -r "$REQ"
  if ! "$PY" -c 'import mujoco, franka_sim, numpy, PIL, pytest' 2>/dev/null; then
    # Installed but does not import (compiled modules lost): reinstall from scratch.
    say "$VENV does not import its packages: reinstalling"
    "$PY" -m pip install --quiet --disable-pip-version-check --force-reinstall --no-deps -r "$REQ"
    "$PY" -c 'import mujoco, franka_sim, numpy, PIL, pytest' \
      || { say "the packages of $REQ do not import" >&2; exit 1; }
  fi
  sha256sum "$REQ" | cut -d' ' -f1 > "$STAMP"
fi

# ---- offscreen GL: EGL, else OSMesa
if gl_works egl; then
  say "offscreen rendering works with EGL"
else
  say "EGL does not work here; trying OSMesa"
  command -v dpkg-query >/dev/null && apt_install "${OSMESA_PKGS[@]}"
  if gl_works osmesa; then
    say "offscreen rendering works with OSMesa (the twin falls back to it by itself)"
  else
    say "no offscreen GL backend works (EGL, OSMesa)" >&2
    exit 1
  fi
fi

# ---- the arm's MJCF (rebuilt when its sources change)
if [ -f "$ARM" ] && [ "$ARM" -nt twin/arm_mjcf.py ] && [ "$ARM" -nt scripts/franka_sim_mjcf.py ] \
  && [ "$ARM" -nt crates/docir-sim/assets/franka_panda/panda.urdf ]; then
  say "$ARM is up to date"
else
  "$PY" -m twin.arm_mjcf --out "$ARM" | sed 's/^/twin-setup: /'
fi
