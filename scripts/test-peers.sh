#!/usr/bin/env bash
# Sets up the peers the integration tests talk to: franka-sim (an FR3 FCI server on MuJoCo,
# for tests/franka_sim.rs) in .venv-peers/, and the arm's MJCF in .venv-peers/fr3.xml, built
# from the project's vendored Panda URDF (scripts/franka_sim_mjcf.py). Run once before
# `cargo test`; it skips whatever is already done (rerun it after changing the MJCF script or
# the URDF, it rebuilds the MJCF then). PYTHON=python3.11 picks the interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv-peers
FRANKA_SIM=franka-sim==1.1.7 # pins numpy 1.26.4 and mujoco < 3.3
PY="$VENV/bin/python"
MJCF="$VENV/fr3.xml"

have_sim() {
  [ -x "$PY" ] && "$PY" - <<'EOF' 2>/dev/null
import importlib.metadata as m, sys
sys.exit(0 if m.version("franka-sim") == "1.1.7" else 1)
EOF
}

if have_sim; then
  echo "test-peers: $VENV has franka-sim 1.1.7"
else
  echo "test-peers: creating $VENV with $FRANKA_SIM"
  "${PYTHON:-python3}" -m venv "$VENV"
  "$PY" -m pip install --quiet "$FRANKA_SIM"
  have_sim || { echo "test-peers: franka-sim did not install" >&2; exit 1; }
fi

if [ -f "$MJCF" ] && [ "$MJCF" -nt scripts/franka_sim_mjcf.py ] \
  && [ "$MJCF" -nt crates/docir-sim/assets/franka_panda/panda.urdf ]; then
  echo "test-peers: $MJCF is up to date"
else
  "$PY" scripts/franka_sim_mjcf.py --out "$MJCF"
fi
