#!/usr/bin/env python3
"""Write a mesh-free MJCF of the arm for franka-sim (`FR3_MJCF`), from the project's assets.

    python scripts/franka_sim_mjcf.py --out .venv-peers/fr3.xml [--source panda|fr3] [--no-check]

franka-sim (the FR3 FCI server the integration test `tests/franka_sim.rs` drives) needs an MJCF
of the arm to simulate; without one it downloads MuJoCo Menagerie, which CI cannot. The default
source is the project's vendored Panda URDF (`crates/docir-sim/assets/franka_panda/panda.urdf`,
the arm the policy is trained on), cut to the arm: `panda_link0` .. `panda_link8` (the hand and
fingers are dropped: franka-sim is run without a gripper, as the bundled FR3 URDF it serves has
none). Visual and collision elements are stripped, so the model needs no mesh files (franka-sim
then logs that its self-collision check is off), and MuJoCo is told to keep the fixed link8
body (`fusestatic="false"`).

Every joint gets an armature (rotor inertia) of 0.2 kg·m²; a bare URDF has none. franka-sim
holds the arm between motions with an explicit joint servo (KP 4500 Nm/rad, KD 450 Nm·s/rad on
joints 1-2, 1 ms steps), which is only stable when each joint carries enough inertia. Measured:
with 0.1 the Panda drifts at rest (joints 1 and 3, collinear at the start pose, fight each other
at the 87 Nm clip and the TCP slides 1.6 cm in the first second) and the FR3 model does the same
after a 0.02 rad disturbance; with 0.2 both hold still and settle from 0.1 rad. The check below
runs that hold (`--no-check` skips it).

The driver's model is not built from this file: franka-rs downloads the URDF the simulator
*serves* (franka-sim's bundled `models/fr3.urdf`). The two agree only if the simulated arm has
the FR3's kinematics, so the script checks it: it compiles both, poses them at a few joint
configurations and prints the largest difference of the link7 (the frame franka-sim reports as
`O_T_EE`) and link8 (the flange) poses. The Panda and FR3 have the same Denavit-Hartenberg
parameters (differences are in the joint limits, masses and friction), so the Panda passes;
the check fails (exit 1) above 0.1 mm / 1e-4 rad, and `--source fr3` then builds the MJCF from
franka-sim's own FR3 URDF instead, which agrees with the served model by construction.
"""

import argparse
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parent.parent
PANDA_URDF = REPO / "crates" / "docir-sim" / "assets" / "franka_panda" / "panda.urdf"
ARMATURE = 0.2
# Position (m) and rotation-matrix element tolerances of the kinematic check.
TOLERANCE = 1e-4
# Joint configurations of the check: the sim's start pose, the training start pose, and
# a few spread over the FR3's (narrower) joint ranges.
CHECK_Q = [
    [0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785],
    [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
    [0.5, 0.3, -0.4, -1.2, 0.6, 2.0, -0.3],
    [-1.0, 0.9, 1.2, -2.5, -1.5, 3.0, 2.0],
    [2.0, -1.5, 2.5, -0.3, 2.5, 0.7, -2.8],
]


def fr3_urdf() -> Path:
    import franka_sim

    return Path(franka_sim.__file__).parent / "models" / "fr3.urdf"


def arm_only(urdf_text: str, prefix: str, collision_dir: Path | None = None) -> str:
    """The URDF without visual/collision elements and without links past `<prefix>link8`.
    With `collision_dir`, the collision meshes stay, their paths made absolute under it (the
    twin's arm, whose links the cameras must see)."""
    root = ET.fromstring(urdf_text)
    keep = {f"{prefix}link{i}" for i in range(9)}
    if prefix == "":
        # franka-sim's FR3 also has a `base` link above link0.
        keep.add("base")
    for el in list(root):
        if el.tag == "link":
            if el.get("name") not in keep:
                root.remove(el)
                continue
            for child in list(el):
                if child.tag == "collision" and collision_dir is not None:
                    for mesh in child.iter("mesh"):
                        mesh.set("filename", str(collision_dir / mesh.get("filename")))
                elif child.tag in ("visual", "collision"):
                    el.remove(child)
        elif el.tag == "joint":
            parent = el.find("parent").get("link")
            child = el.find("child").get("link")
            if parent not in keep or child not in keep:
                root.remove(el)
        elif el.tag in ("transmission", "gazebo", "mujoco"):
            root.remove(el)
    mj = ET.Element("mujoco")
    compiler = {"fusestatic": "false", "discardvisual": "false", "balanceinertia": "true"}
    if collision_dir is not None:
        compiler["strippath"] = "false"
    ET.SubElement(mj, "compiler", compiler)
    root.insert(0, mj)
    return ET.tostring(root, encoding="unicode")


def spec_from(urdf: Path, prefix: str) -> "mujoco.MjSpec":
    text = arm_only(urdf.read_text(encoding="utf-8"), prefix)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d) / "arm.urdf"
        tmp.write_text(text, encoding="utf-8")
        spec = mujoco.MjSpec.from_file(str(tmp))
    for j in spec.joints:
        j.armature = ARMATURE
    return spec


def poses(model: "mujoco.MjModel", prefix: str, q) -> dict:
    data = mujoco.MjData(model)
    for i in range(7):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{prefix}joint{i + 1}")
        data.qpos[model.jnt_qposadr[jid]] = q[i]
    mujoco.mj_kinematics(model, data)
    out = {}
    for link in ("link7", "link8"):
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{prefix}{link}")
        out[link] = (data.xpos[bid].copy(), data.xmat[bid].reshape(3, 3).copy())
    return out


def kinematic_gap(model: "mujoco.MjModel", prefix: str) -> tuple:
    """Largest position (m) and rotation-element difference from the served FR3 URDF."""
    fr3 = spec_from(fr3_urdf(), "").compile()
    dp = dr = 0.0
    for q in CHECK_Q:
        a, b = poses(model, prefix, q), poses(fr3, "", q)
        for link in a:
            dp = max(dp, float(np.abs(a[link][0] - b[link][0]).max()))
            dr = max(dr, float(np.abs(a[link][1] - b[link][1]).max()))
    return dp, dr


def hold_error(xml: Path) -> float:
    """Largest joint error (rad) after 2 s of franka-sim's idle hold, from rest and kicked."""
    import logging

    from franka_sim.mujoco_franka_sim import MujocoFrankaSim

    logging.getLogger("franka_sim").setLevel(logging.ERROR)  # "self-collision check off"
    worst = 0.0
    for kick in (0.0, 0.02, 0.1):
        sim = MujocoFrankaSim(enable_vis=False, model_path=str(xml), enable_hand=False)
        sim.initialize_simulation()
        sim.data.qpos[sim.arm_qpos_adr] += kick * np.array([1, -1, 1, 1, -1, 1, 1])
        for _ in range(2000):
            sim._apply_control()
            mujoco.mj_step(sim.model, sim.data)
        err = sim.data.qpos[sim.arm_qpos_adr] - sim.latest_joint_positions
        worst = max(worst, float(np.abs(err).max()))
    return worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="where to write the MJCF")
    ap.add_argument(
        "--source",
        choices=("panda", "fr3"),
        default="panda",
        help="the project's vendored Panda URDF (default) or franka-sim's bundled FR3 URDF",
    )
    ap.add_argument("--no-check", action="store_true", help="skip the kinematic check")
    args = ap.parse_args()

    if args.source == "panda":
        urdf, prefix = PANDA_URDF, "panda_"
    else:
        urdf, prefix = fr3_urdf(), ""
    spec = spec_from(urdf, prefix)
    model = spec.compile()
    names = [model.joint(i).name for i in range(model.njnt)]
    if names != [f"{prefix}joint{i}" for i in range(1, 8)]:
        print(f"unexpected joints in the arm model: {names}", file=sys.stderr)
        return 1
    if not args.no_check:
        dp, dr = kinematic_gap(model, prefix)
        print(
            f"{args.source} vs the served FR3 URDF, link7/link8 over {len(CHECK_Q)} poses: "
            f"max position difference {dp:.2e} m, max rotation-element difference {dr:.2e}"
        )
        if dp > TOLERANCE or dr > TOLERANCE:
            print(
                "the kinematics differ from the model franka-rs loads from the simulator; "
                "use --source fr3",
                file=sys.stderr,
            )
            return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(spec.to_xml(), encoding="utf-8")
    # Check what was written loads on its own (no mesh or asset paths left) and holds still.
    mujoco.MjModel.from_xml_path(str(tmp))
    if not args.no_check:
        err = hold_error(tmp)
        print(f"franka-sim's idle hold: largest joint error after 2 s {err:.1e} rad")
        if err > 1e-4:
            print("the simulated arm does not hold still; raise ARMATURE", file=sys.stderr)
            tmp.unlink()
            return 1
    tmp.replace(args.out)
    print(f"wrote {args.out} ({model.nbody} bodies, {model.njnt} joints, armature {ARMATURE})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
