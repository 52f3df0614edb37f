"""Numbers of the training scene (crates/docir-sim), copied so the twin's geometry matches.

Sources: crates/docir-sim/src/config.rs (`CamerasConfig`, `ObjectConfig`, `TaskConfig`,
`PaletteConfig`) and crates/docir-sim/src/gripper.rs (`GripperModel::robotiq_2f140`).
Only geometry, poses, intrinsics, sizes and palette names live here; appearance is the
twin's own (twin/lab.toml).
"""

import math

# ---- cameras (CamerasConfig::default) -------------------------------------------------
#: Base camera, world (= robot base) frame.
BASE_EYE = (0.20, 0.32, 0.30)
BASE_LOOK_AT = (0.48, -0.04, 0.0)
BASE_UP = (0.0, 0.0, 1.0)
#: Wrist camera, TCP frame (z = approach, y = closing axis).
WRIST_EYE = (-0.13, 0.0, -0.07)
WRIST_LOOK_AT = (0.0, 0.0, 0.12)
WRIST_UP = (-1.0, 0.0, 0.0)
FOV_DEG = 90.0  # vertical
NEAR = 0.01
FAR = 4.0

# ---- objects (ObjectConfig::default) --------------------------------------------------
CUBE_EDGE = 0.04
PLATE_RADIUS = (0.05, 0.06)
PLATE_HEIGHT = 0.012
MAX_CUBES = 5
MAX_PLATES = 4

# ---- task (TaskConfig::default) -------------------------------------------------------
LIFT_HEIGHT = 0.05
DISPLACE_TOL = 0.02

# ---- Robotiq 2F-140 (GripperModel::robotiq_2f140) ------------------------------------
#: Flange -> gripper base: 12 mm coupling, rotated -pi/4 about z.
MOUNT_Z = 0.012
MOUNT_YAW = -math.pi / 4
TCP_DEPTH = 0.202
PAD_DEPTH = 0.202
PAD_HALF = (0.0135, 0.005, 0.030)
PALM_HALF = (0.0375, 0.075, 0.07)
PALM_DEPTH = 0.07
STROKE = 0.140
#: Robotiq's datasheet: 2F-140 mass 1.025 kg, grip force 10-125 N, speed 30-250 mm/s.
GRIPPER_MASS = 1.025
FINGER_MASS = 0.08

# ---- palette (PaletteConfig::default), sRGB 0-255 -------------------------------------
PALETTE = {
    "red": (200, 40, 40),
    "green": (40, 170, 60),
    "blue": (40, 70, 210),
    "yellow": (225, 200, 40),
    "magenta": (200, 50, 190),
    "white": (235, 235, 235),
    "orange": (240, 130, 30),
    "cyan": (40, 200, 210),
    "purple": (120, 60, 170),
}
TRAIN_CUBES = ("red", "green", "blue", "yellow", "magenta")
TRAIN_PLATES = ("white", "orange", "cyan", "purple")

# ---- segmentation labels of the twin's seg.png ---------------------------------------
LABEL_BACKGROUND = 0
LABEL_TABLE = 1
LABEL_ROBOT = 2
LABEL_OBJECT_BASE = 10
LABEL_OTHER = 65535
