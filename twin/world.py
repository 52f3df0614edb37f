"""The twin's MJCF: the arm (twin/build/arm.xml) + a Robotiq 2F-140-sized parallel gripper at
the flange + the lab (table with top at z = 0, floor, walls, window, lamp) + pre-allocated
free bodies for the scene's cubes and plates + the two cameras, all composed from the config.

Contact classes: the table, the room and the objects collide with everything
(contype 1, conaffinity 1); robot geoms (arm links, gripper) are contype 2 /
conaffinity 1, so they touch the world and the objects but never each other (franka-sim's
self-collision reflex stays off, as with .venv-peers/fr3.xml).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import scene_params as S

HERE = Path(__file__).resolve().parent
BUILD = HERE / "build"
ARM_XML = BUILD / "arm.xml"

TABLE_X = (-0.35, 1.05)
TABLE_Y = (-0.80, 0.80)
TABLE_THICK = 0.03
FLOOR_Z = -0.75
PARK = (-3.0, 3.0, -1.5)  # unused objects wait here, below the floor, floating (gravcomp 1)
#: Contact softness of the finger pads (they have priority in their contacts). MuJoCo's
#: default (0.02 s time constant) lets a 77 N grip sink the pads 12 mm into each side of a
#: 45 g cube, so the fingers never stop (no gOBJ) and gPO reads a cube half its width; with
#: these the pads stop within 0.3 mm of the faces at any rFR.
PAD_SOLREF = "0.004 1"
PAD_SOLIMP = "0.99 0.999 0.0005"


def fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _norm(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _rot(axis, deg):
    a = math.radians(deg)
    x, y, z = _norm(axis)
    c, s = math.cos(a), math.sin(a)
    C = 1 - c
    return np.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ])


def camera_axes(eye, look_at, up, rot_offset_deg=(0.0, 0.0, 0.0)):
    """MuJoCo xyaxes of a camera at ``eye`` looking at ``look_at`` (MuJoCo cameras look
    along their −z with y up), then turned by ``rot_offset_deg`` about the camera's own x,
    y and z axes, in that order."""
    f = _norm(np.subtract(look_at, eye))
    x = _norm(np.cross(f, up))
    y = np.cross(x, f)
    R = np.column_stack([x, y, -f])
    for i, deg in enumerate(rot_offset_deg):
        if deg:
            R = R @ _rot(np.eye(3)[i], deg)
    return R[:, 0], R[:, 1]


def wood_texture(path: Path, rgb, rgb2, seed: int, size: int = 256) -> None:
    """A procedural light-wood grain (streaks along x with a little waviness and noise)."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    wav = 0.04 * np.sin(2 * math.pi * (xx * 1.3 + rng.random()))
    phase = rng.random(6)
    grain = sum(
        np.sin(2 * math.pi * ((yy + wav) * f + p)) / (1 + i)
        for i, (f, p) in enumerate(zip((7, 19, 31, 53, 89, 131), phase))
    )
    grain = (grain - grain.min()) / (grain.max() - grain.min())
    grain = grain ** 1.6 + 0.08 * rng.standard_normal((size, size))
    t = np.clip(grain, 0, 1)[..., None]
    img = (1 - t) * np.asarray(rgb) + t * np.asarray(rgb2)
    Image.fromarray(np.clip(img * 255, 0, 255).astype(np.uint8)).save(path)


def build_xml(cfg: dict, arm_xml: Path = ARM_XML, build_dir: Path = BUILD) -> str:
    """The full MJCF text (assets resolved relative to ``build_dir``)."""
    arm = ET.parse(arm_xml).getroot()
    mat = cfg["materials"]
    phys = cfg["physics"]
    grip = cfg["gripper"]
    render = cfg["render"]

    root = ET.Element("mujoco", model="docir_twin")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    opt = ET.SubElement(root, "option", timestep="0.001", cone="elliptic",
                        impratio=str(phys["impratio"]), integrator="implicitfast")
    ET.SubElement(opt, "flag", multiccd="enable")
    vis = ET.SubElement(root, "visual")
    ET.SubElement(vis, "headlight", ambient=fmt(render["ambient"]), diffuse="0 0 0",
                  specular="0 0 0", active="1")
    ET.SubElement(vis, "quality", shadowsize=str(render["shadow_size"]), offsamples=str(render["msaa_samples"]))
    ET.SubElement(vis, "global", offwidth="1024", offheight="1024")
    ET.SubElement(vis, "map", znear=str(S.NEAR / 4.0), zfar=str(S.FAR * 2))

    asset = ET.SubElement(root, "asset")
    for mesh in arm.find("asset"):
        mesh.set("file", str((Path(arm_xml).parent / mesh.get("file")).resolve()))
        asset.append(mesh)
    style = mat["table_style"]
    if style == "wood":
        key = abs(hash((tuple(mat["table_rgb"]), tuple(mat["table_rgb2"]), cfg["seed"])))
        tex = build_dir / f"table_wood_{key % 10**10:010d}.png"
        if not tex.exists():
            tmp = tex.with_suffix(f".{os.getpid()}.png")
            wood_texture(tmp, mat["table_rgb"], mat["table_rgb2"], cfg["seed"])
            tmp.replace(tex)
        ET.SubElement(asset, "texture", name="table_tex", type="2d", file=str(tex.resolve()))
        ET.SubElement(asset, "material", name="table_mat", texture="table_tex",
                      texrepeat="2 2", texuniform="true", specular=str(mat["table_specular"]),
                      shininess=str(mat["table_shininess"]))
    elif style == "laminate":
        ET.SubElement(asset, "texture", name="table_tex", type="2d", builtin="flat",
                      width="512", height="512", rgb1=fmt(mat["table_rgb"]),
                      mark="random", random="0.25", markrgb=fmt(mat["table_rgb2"]))
        ET.SubElement(asset, "material", name="table_mat", texture="table_tex",
                      texrepeat="3 3", texuniform="true", specular=str(mat["table_specular"]),
                      shininess=str(mat["table_shininess"]))
    else:
        ET.SubElement(asset, "material", name="table_mat", rgba=fmt(mat["table_rgb"]) + " 1",
                      specular=str(mat["table_specular"]), shininess=str(mat["table_shininess"]))
    ET.SubElement(asset, "texture", name="floor_tex", type="2d", builtin="checker",
                  width="512", height="512", rgb1=fmt(mat["floor_rgb"]),
                  rgb2=fmt(np.asarray(mat["floor_rgb"]) * 0.92), mark="random",
                  random="0.05", markrgb=fmt(np.asarray(mat["floor_rgb"]) * 0.8))
    ET.SubElement(asset, "material", name="floor_mat", texture="floor_tex", texrepeat="8 8",
                  texuniform="true", specular="0.05")
    ET.SubElement(asset, "material", name="wall_mat", rgba=fmt(mat["wall_rgb"]) + " 1",
                  specular="0.02")
    ET.SubElement(asset, "material", name="window_mat", rgba="0.85 0.92 1 1",
                  emission="0.9", specular="0")
    ET.SubElement(asset, "material", name="lamp_mat", rgba="1 0.95 0.85 1", emission="1")
    ET.SubElement(asset, "material", name="steel_mat", rgba="0.55 0.56 0.58 1",
                  specular="0.6", shininess="0.6")
    ET.SubElement(asset, "material", name="robot_mat", rgba=fmt(mat["robot_rgb"]) + " 1",
                  specular="0.5", shininess="0.55")
    ET.SubElement(asset, "material", name="gripper_mat", rgba=fmt(mat["gripper_rgb"]) + " 1",
                  specular="0.3", shininess="0.3")
    ET.SubElement(asset, "material", name="finger_mat", rgba=fmt(mat["finger_rgb"]) + " 1",
                  specular="0.2", shininess="0.2")
    ET.SubElement(asset, "material", name="pad_mat", rgba="0.05 0.05 0.05 1", specular="0.05")
    for kind, n in (("cube", S.MAX_CUBES), ("plate", S.MAX_PLATES)):
        for i in range(n):
            ET.SubElement(asset, "material", name=f"{kind}{i}_mat", rgba="0.5 0.5 0.5 1",
                          specular=str(mat["object_specular"]),
                          shininess=str(mat["object_shininess"]))

    world = ET.SubElement(root, "worldbody")
    for i, light in enumerate(cfg["lights"]):
        diffuse = np.asarray(light["rgb"]) * light["intensity"]
        ET.SubElement(
            world, "light", name=f"light_{i}_{light['name']}", pos=fmt(light["pos"]),
            dir=fmt(light["dir"]), directional=str(light["directional"]).lower(),
            castshadow=str(light["castshadow"] and render["shadows"]).lower(),
            diffuse=fmt(diffuse), specular=fmt(diffuse * 0.3), ambient="0 0 0",
            cutoff=str(light["cutoff_deg"]), exponent=str(light["exponent"]),
            attenuation=fmt(light["attenuation"]))

    # Room: floor (label 0, background), walls, window, lamp (label 65535).
    ET.SubElement(world, "geom", name="floor", type="plane", pos=f"0 0 {FLOOR_Z}",
                  size="6 6 0.1", material="floor_mat")
    for name, pos, size in (
        ("room_wall_front", (2.6, 0, 0.6), (0.05, 3.0, 1.6)),
        ("room_wall_left", (0.3, 2.4, 0.6), (3.0, 0.05, 1.6)),
        ("room_wall_right", (0.3, -2.4, 0.6), (3.0, 0.05, 1.6)),
        ("room_wall_back", (-2.2, 0, 0.6), (0.05, 3.0, 1.6)),
    ):
        ET.SubElement(world, "geom", name=name, type="box", pos=fmt(pos), size=fmt(size),
                      material="wall_mat", contype="0", conaffinity="0")
    ET.SubElement(world, "geom", name="room_window", type="box", pos="0.8 -2.34 0.7",
                  size="0.9 0.01 0.55", material="window_mat", contype="0", conaffinity="0")
    ET.SubElement(world, "geom", name="room_lamp", type="box", pos="0.45 0.15 1.62",
                  size="0.3 0.08 0.02", material="lamp_mat", contype="0", conaffinity="0")
    ET.SubElement(world, "geom", name="room_lamp_rod", type="cylinder", pos="0.45 0.15 1.9",
                  size="0.006 0.27", material="steel_mat", contype="0", conaffinity="0")

    # Table (label 1): top surface at z = 0, the robot standing on it at the origin.
    cx, cy = (TABLE_X[0] + TABLE_X[1]) / 2, (TABLE_Y[0] + TABLE_Y[1]) / 2
    hx, hy = (TABLE_X[1] - TABLE_X[0]) / 2, (TABLE_Y[1] - TABLE_Y[0]) / 2
    # Drawn as a slab; touched as a plane at z = 0 (plane contacts are exact and give
    # cylinders and boxes their full contact patches; objects never leave the table's area,
    # POST /scene keeps them on it).
    ET.SubElement(world, "geom", name="table_top", type="box",
                  pos=fmt((cx, cy, -TABLE_THICK / 2)), size=fmt((hx, hy, TABLE_THICK / 2)),
                  material="table_mat", contype="0", conaffinity="0")
    ET.SubElement(world, "geom", name="table_surface", type="plane", pos="0 0 0",
                  size=fmt((hx, hy, 0.1)), group="3", rgba="0 0 0 0",
                  friction=fmt(phys["table_friction"]), condim="4")
    leg_h = (-TABLE_THICK - FLOOR_Z) / 2
    for j, (lx, ly) in enumerate(((TABLE_X[0] + 0.05, TABLE_Y[0] + 0.05),
                                  (TABLE_X[0] + 0.05, TABLE_Y[1] - 0.05),
                                  (TABLE_X[1] - 0.05, TABLE_Y[0] + 0.05),
                                  (TABLE_X[1] - 0.05, TABLE_Y[1] - 0.05))):
        ET.SubElement(world, "geom", name=f"table_leg{j}", type="box",
                      pos=fmt((lx, ly, -TABLE_THICK - leg_h)), size=fmt((0.025, 0.025, leg_h)),
                      material="steel_mat", contype="0", conaffinity="0")

    # Base camera (training pose + config offsets), world frame.
    bc = cfg["cameras"]["base"]
    eye = np.add(S.BASE_EYE, bc["pos_offset_m"])
    x, y = camera_axes(eye, np.add(S.BASE_LOOK_AT, bc["pos_offset_m"]), S.BASE_UP,
                       bc["rot_offset_deg"])
    ET.SubElement(world, "camera", name="base", pos=fmt(eye), xyaxes=fmt(np.r_[x, y]),
                  fovy=str(bc["fov_deg"]))

    # The arm, its link geoms named and classed as robot, and the gripper on link8.
    link0 = arm.find("worldbody").find("body")
    for body in link0.iter("body"):
        for k, geom in enumerate(body.findall("geom")):
            geom.set("name", f"{body.get('name')}_geom{k}")
            geom.set("contype", "2")
            geom.set("conaffinity", "1")
            geom.set("material", "robot_mat")
            geom.set("group", "1")
        body.set("gravcomp", "1")
    link8 = next(b for b in link0.iter("body") if b.get("name") == "panda_link8")
    link8.append(gripper_body(cfg))
    world.append(link0)

    # Pre-allocated objects, parked.
    for kind, n in (("cube", S.MAX_CUBES), ("plate", S.MAX_PLATES)):
        for i in range(n):
            b = ET.SubElement(world, "body", name=f"{kind}{i}",
                              pos=fmt((PARK[0] - 0.3 * i, PARK[1] + (0.5 if kind == "plate" else 0), PARK[2])))
            ET.SubElement(b, "freejoint", name=f"{kind}{i}_free")
            if kind == "cube":
                h = S.CUBE_EDGE / 2
                ET.SubElement(b, "geom", name=f"{kind}{i}", type="box", size=fmt((h, h, h)),
                              mass="0.06", material=f"{kind}{i}_mat", condim="4",
                              friction=fmt(phys["object_friction"]))
            else:
                ET.SubElement(b, "geom", name=f"{kind}{i}", type="cylinder",
                              size=fmt((S.PLATE_RADIUS[0], S.PLATE_HEIGHT / 2)), mass="0.1",
                              material=f"{kind}{i}_mat", condim="4",
                              friction=fmt(phys["object_friction"]))

    # Finger coupling: one motor drives both fingers (equality), a position servo on the
    # opening (tendon q_left + q_right) with the force limit set at run time from rFR.
    eq = ET.SubElement(root, "equality")
    ET.SubElement(eq, "joint", name="finger_coupling", joint1="gripper_left_slide",
                  joint2="gripper_right_slide", polycoef="0 1 0 0 0", solref="0.005 1")
    ten = ET.SubElement(root, "tendon")
    fixed = ET.SubElement(ten, "fixed", name="gripper_opening")
    ET.SubElement(fixed, "joint", joint="gripper_left_slide", coef="1")
    ET.SubElement(fixed, "joint", joint="gripper_right_slide", coef="1")
    act = ET.SubElement(root, "actuator")
    ET.SubElement(act, "position", name="gripper_servo", tendon="gripper_opening",
                  kp=str(grip["finger_kp"]), ctrlrange=f"0 {S.STROKE}",
                  forcerange=f"{-grip['force_max_n']} {grip['force_max_n']}")
    contact = ET.SubElement(root, "contact")
    ET.SubElement(contact, "exclude", body1="panda_link0", body2="panda_link1")
    return ET.tostring(root, encoding="unicode")


def gripper_body(cfg: dict) -> ET.Element:
    """The 2F-140 as boxes (gripper.rs's preset): base frame = flange · T_z(12 mm) · R_z(−π/4),
    z approach, y closing; left finger at +y. Each finger slides 0..70 mm (half the
    opening); the pads' inner faces are ``q`` from the centre line."""
    grip = cfg["gripper"]
    phys = cfg["physics"]
    c, s = math.cos(S.MOUNT_YAW / 2), math.sin(S.MOUNT_YAW / 2)
    base = ET.Element("body", name="gripper_base", pos=f"0 0 {S.MOUNT_Z}",
                      quat=fmt((c, 0, 0, s)), gravcomp="1")
    palm_mass = S.GRIPPER_MASS - 2 * S.FINGER_MASS
    ET.SubElement(base, "inertial", pos=f"0 0 {S.PALM_DEPTH}", mass=str(palm_mass),
                  diaginertia=fmt((palm_mass / 3 * (S.PALM_HALF[1] ** 2 + S.PALM_HALF[2] ** 2),
                                   palm_mass / 3 * (S.PALM_HALF[0] ** 2 + S.PALM_HALF[2] ** 2),
                                   palm_mass / 3 * (S.PALM_HALF[0] ** 2 + S.PALM_HALF[1] ** 2))))
    robot = dict(contype="2", conaffinity="1", group="1")
    ET.SubElement(base, "geom", name="gripper_coupling", type="cylinder",
                  pos=f"0 0 {-S.MOUNT_Z / 2}", size=f"0.0375 {S.MOUNT_Z / 2}",
                  material="steel_mat", **robot)
    ph = S.PALM_HALF
    # The palm box of gripper.rs, drawn as a rounded body: a central block and two side
    # housings (the 2F-140's finger-linkage covers).
    ET.SubElement(base, "geom", name="gripper_palm", type="box",
                  pos=f"0 0 {S.PALM_DEPTH}", size=fmt((ph[0], ph[1] * 0.62, ph[2])),
                  material="gripper_mat", **robot)
    for side in (1, -1):
        ET.SubElement(base, "geom", name=f"gripper_housing{'L' if side > 0 else 'R'}",
                      type="capsule", fromto=fmt((0, side * ph[1] * 0.8, S.PALM_DEPTH * 0.25,
                                                  0, side * ph[1] * 0.8, S.PALM_DEPTH * 1.75)),
                      size=str(ph[1] * 0.2), material="gripper_mat", **robot)
    px, py, pz = S.PAD_HALF
    finger_len_top = 2 * S.PALM_DEPTH  # finger links reach from the palm's bottom...
    finger_bot = S.PAD_DEPTH + pz  # ...to the fingertips
    fl_half = (finger_bot - finger_len_top) / 2
    for side, name in ((1, "left"), (-1, "right")):
        f = ET.SubElement(base, "body", name=f"gripper_{name}_finger", gravcomp="1")
        ET.SubElement(f, "inertial", pos=fmt((0, side * 0.012, S.PAD_DEPTH - 0.01)),
                      mass=str(S.FINGER_MASS), diaginertia="2e-5 2e-5 1e-5")
        ET.SubElement(f, "joint", name=f"gripper_{name}_slide", type="slide",
                      axis=fmt((0, side, 0)), range=f"0 {S.STROKE / 2}", armature="0.02",
                      damping=str(grip["finger_damping"]))
        ET.SubElement(f, "geom", name=f"gripper_{name}_pad", type="box",
                      pos=fmt((0, side * py, S.PAD_DEPTH)), size=fmt((px, py, pz)),
                      material="pad_mat", friction=fmt(phys["pad_friction"]), condim="4",
                      priority="1", solref=PAD_SOLREF, solimp=PAD_SOLIMP, **robot)
        ET.SubElement(f, "geom", name=f"gripper_{name}_link", type="box",
                      pos=fmt((0, side * (2 * py + 0.006), finger_len_top + fl_half)),
                      size=fmt((px, 0.006, fl_half)), material="finger_mat", **robot)
        ET.SubElement(f, "geom", name=f"gripper_{name}_knuckle", type="box",
                      pos=fmt((0, side * (2 * py + 0.016), finger_len_top + 0.008)),
                      size=fmt((px * 1.1, 0.012, 0.012)), material="finger_mat", **robot)
    # Wrist camera, in the TCP frame (the base frame moved tcp_depth along z).
    wc = cfg["cameras"]["wrist"]
    tcp = np.array([0.0, 0.0, S.TCP_DEPTH])
    eye = tcp + np.add(S.WRIST_EYE, wc["pos_offset_m"])
    look = tcp + np.add(S.WRIST_LOOK_AT, wc["pos_offset_m"])
    x, y = camera_axes(eye, look, S.WRIST_UP, wc["rot_offset_deg"])
    ET.SubElement(base, "camera", name="wrist", pos=fmt(eye), xyaxes=fmt(np.r_[x, y]),
                  fovy=str(wc["fov_deg"]))
    ET.SubElement(base, "site", name="tcp", pos=fmt(tcp), size="0.005", group="5")
    return base


def world_xml(cfg: dict, build_dir: Path = BUILD) -> str:
    """The world MJCF for ``cfg`` (absolute asset paths); builds the arm MJCF if missing and
    keeps a copy of the result in ``build_dir``/world.xml for people to read."""
    build_dir = Path(build_dir)
    build_dir.mkdir(parents=True, exist_ok=True)
    if not ARM_XML.exists():
        from .arm_mjcf import write_arm_xml

        write_arm_xml(ARM_XML)
    xml = build_xml(cfg, ARM_XML, build_dir)
    tmp = build_dir / f"world.xml.{os.getpid()}.tmp"
    tmp.write_text(xml, encoding="utf-8")
    tmp.replace(build_dir / "world.xml")
    return xml
