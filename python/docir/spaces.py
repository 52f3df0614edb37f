"""The observation and action spaces of one env, from its validated config."""

import numpy as np
from gymnasium import spaces

from ._native import MAX_SEG_ID, PROPRIO_DIM


def observation_space(cfg, state_dim, num_objects):
    h, w = cfg["height"], cfg["width"]
    parts = {}
    if cfg["render"]:
        for view in ("base", "wrist"):
            parts[f"{view}_rgb"] = spaces.Box(0, 255, (h, w, 3), np.uint8)
            parts[f"{view}_seg"] = spaces.Box(0, MAX_SEG_ID, (h, w), np.uint16)
    parts["proprio"] = spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), np.float32)
    parts["state"] = spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)
    parts["target"] = spaces.Discrete(num_objects)
    return spaces.Dict(parts)


def action_space():
    """``[dx, dy, dz, gripper]``: TCP displacement scaled by ``robot.max_step``, gripper > 0 closes."""
    return spaces.Box(-1.0, 1.0, (4,), np.float32)
