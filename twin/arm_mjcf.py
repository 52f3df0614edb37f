"""The arm part of the twin's MJCF: the project's vendored Panda URDF, links 0-8, with its
collision meshes kept as the visible (and colliding) link geometry.

Same cut and armature as ``scripts/franka_sim_mjcf.py`` (the MJCF the integration tests give
franka-sim), so the kinematics franka-sim serves are the same; the only difference is that
the link meshes stay in (the twin's cameras must see the arm). ``check_kinematics`` compares
link7/link8 with franka-sim's bundled FR3 URDF, the model franka-rs builds from what the
simulator serves.
"""

from __future__ import annotations

import importlib.util
import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parent.parent
PANDA_DIR = REPO / "crates" / "docir-sim" / "assets" / "franka_panda"
PANDA_URDF = PANDA_DIR / "panda.urdf"
PREFIX = "panda_"
#: Rotor inertia per joint (kg m^2), as scripts/franka_sim_mjcf.py (see its docstring: the
#: explicit joint servo franka-sim runs needs it to hold still).
ARMATURE = 0.2
TOLERANCE = 1e-4


def _peers_script():
    """scripts/franka_sim_mjcf.py as a module (its kinematic check is reused, not copied)."""
    path = REPO / "scripts" / "franka_sim_mjcf.py"
    spec = importlib.util.spec_from_file_location("franka_sim_mjcf", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def arm_urdf_text() -> str:
    """The URDF cut to panda_link0..panda_link8, collision meshes kept (absolute paths)."""
    return _peers_script().arm_only(PANDA_URDF.read_text(encoding="utf-8"), PREFIX,
                                    collision_dir=PANDA_DIR)


def arm_spec() -> "mujoco.MjSpec":
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d) / "arm.urdf"
        tmp.write_text(arm_urdf_text(), encoding="utf-8")
        spec = mujoco.MjSpec.from_file(str(tmp))
    for j in spec.joints:
        j.armature = ARMATURE
    return spec


def write_arm_xml(out: Path) -> Path:
    """Writes the arm MJCF (mesh paths relative to ``out``'s folder) and returns ``out``."""
    spec = arm_spec()
    model = spec.compile()
    names = [model.joint(i).name for i in range(model.njnt)]
    if names != [f"{PREFIX}joint{i}" for i in range(1, 8)]:
        raise RuntimeError(f"unexpected joints in the arm model: {names}")
    xml = spec.to_xml()
    root = ET.fromstring(xml)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for mesh in root.iter("mesh"):
        f = mesh.get("file")
        if f:
            mesh.set("file", os.path.relpath(f, out.parent.resolve()))
    for comp in root.iter("compiler"):
        comp.attrib.pop("meshdir", None)
        comp.attrib.pop("assetdir", None)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(ET.tostring(root, encoding="unicode"), encoding="utf-8")
    mujoco.MjModel.from_xml_path(str(tmp))
    tmp.replace(out)
    return out


def link_poses(model, data, q) -> dict:
    for i in range(7):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{PREFIX}joint{i + 1}")
        data.qpos[model.jnt_qposadr[jid]] = q[i]
    mujoco.mj_kinematics(model, data)
    out = {}
    for link in ("link7", "link8"):
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{PREFIX}{link}")
        out[link] = (data.xpos[bid].copy(), data.xmat[bid].reshape(3, 3).copy())
    return out


def kinematic_gap(model) -> tuple:
    """Largest link7/link8 position (m) and rotation-element gap from the served FR3 URDF,
    over scripts/franka_sim_mjcf.py's check poses."""
    peers = _peers_script()
    fr3 = peers.spec_from(peers.fr3_urdf(), "").compile()
    d_twin, d_fr3 = mujoco.MjData(model), mujoco.MjData(fr3)
    dp = dr = 0.0
    for q in peers.CHECK_Q:
        a = link_poses(model, d_twin, q)
        b = peers.poses(fr3, "", q)
        for link in a:
            dp = max(dp, float(np.abs(a[link][0] - b[link][0]).max()))
            dr = max(dr, float(np.abs(a[link][1] - b[link][1]).max()))
    return dp, dr


if __name__ == "__main__":
    import argparse
    import sys

    ap = argparse.ArgumentParser(description="write the twin's arm MJCF")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    p = write_arm_xml(a.out)
    m = mujoco.MjModel.from_xml_path(str(p))
    dp, dr = kinematic_gap(m)
    print(f"twin arm vs the served FR3 URDF: max link7/link8 position gap {dp:.2e} m, "
          f"rotation-element gap {dr:.2e}")
    if dp > TOLERANCE or dr > TOLERANCE:
        print("the twin arm's kinematics differ from the served model", file=sys.stderr)
        sys.exit(1)
    print(f"wrote {p}")
