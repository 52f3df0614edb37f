"""The twin's own configuration (``twin/lab.toml``): appearance, sensor and gripper
parameters of the simulated lab. Geometry comes from the training scene (``scene_params``).

Every key has a default (``DEFAULTS``); a file overrides any subset. An unknown key, a
wrong type or an out-of-range value is a ``ConfigError`` naming the key.
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path


class ConfigError(ValueError):
    pass


def _cam(width=64, height=64):
    return {
        "width": width,
        "height": height,
        "fov_deg": 90.0,
        "pos_offset_m": [0.0, 0.0, 0.0],
        "rot_offset_deg": [0.0, 0.0, 0.0],
    }


#: One light (entries of the ``[[lights]]`` array).
LIGHT_DEFAULTS = {
    "name": "light",
    "pos": [0.0, 0.0, 2.0],
    "dir": [0.0, 0.0, -1.0],
    "rgb": [1.0, 1.0, 1.0],
    "intensity": 0.5,
    "directional": False,
    "castshadow": False,
    "cutoff_deg": 60.0,
    "exponent": 2.0,
    "attenuation": [1.0, 0.0, 0.0],
}

DEFAULTS = {
    "seed": 0,
    "physics": {
        "object_friction": [1.0, 0.005, 0.0001],
        "pad_friction": [1.4, 0.01, 0.0001],
        "table_friction": [0.7, 0.005, 0.0001],
        "cube_mass_kg": 0.0,
        "plate_mass_kg": 0.0,
        "settle_ms": 30,
        "impratio": 10.0,
    },
    "gripper": {
        "force_min_n": 10.0,
        "force_max_n": 125.0,
        "speed_min_mps": 0.030,
        "speed_max_mps": 0.250,
        "activation_s": 1.2,
        "stall_speed_mps": 0.004,
        "position_tolerance": 3,
        "finger_kp": 4000.0,
        "finger_damping": 30.0,
    },
    "render": {
        "rate_hz": 30.0,
        "jpeg_quality": 90,
        "noise_std": 2.0,
        "shadows": True,
        "shadow_size": 512,
        "msaa_samples": 4,
        "segmentation": True,
        "ambient": [0.22, 0.22, 0.24],
    },
    "cameras": {"base": _cam(), "wrist": _cam()},
    "materials": {
        "table_style": "wood",
        "table_rgb": [0.76, 0.62, 0.46],
        "table_rgb2": [0.64, 0.50, 0.35],
        "table_specular": 0.2,
        "table_shininess": 0.25,
        "floor_rgb": [0.36, 0.37, 0.39],
        "wall_rgb": [0.86, 0.86, 0.83],
        "robot_rgb": [0.93, 0.93, 0.94],
        "gripper_rgb": [0.16, 0.16, 0.17],
        "finger_rgb": [0.10, 0.10, 0.11],
        "object_specular": 0.35,
        "object_shininess": 0.4,
    },
    "colour": {
        "jitter_std": 0.015,
        "shift": {
            "red": [1.0, 0.93, 0.92],
            "green": [0.95, 1.0, 0.94],
            "blue": [0.96, 0.97, 1.0],
            "yellow": [1.0, 0.96, 0.86],
            "magenta": [1.0, 0.94, 0.98],
            "white": [0.97, 0.96, 0.93],
            "orange": [1.0, 0.95, 0.9],
            "cyan": [0.93, 1.0, 0.98],
            "purple": [0.98, 0.95, 1.0],
        },
    },
    "lights": [
        {
            "name": "ceiling_lamp",
            "pos": [0.45, 0.15, 1.55],
            "dir": [0.0, -0.1, -1.0],
            "rgb": [1.0, 0.88, 0.72],
            "intensity": 0.85,
            "directional": False,
            "castshadow": True,
            "cutoff_deg": 75.0,
            "exponent": 1.0,
            "attenuation": [1.0, 0.0, 0.0],
        },
        {
            "name": "window",
            "pos": [0.6, -2.0, 1.3],
            "dir": [0.1, 0.85, -0.5],
            "rgb": [0.78, 0.85, 1.0],
            "intensity": 0.35,
            "directional": True,
            "castshadow": False,
            "cutoff_deg": 90.0,
            "exponent": 0.0,
            "attenuation": [1.0, 0.0, 0.0],
        },
    ],
}

# Keys whose value is a table of free-form names (checked per entry, not against DEFAULTS).
_FREE_TABLES = {("colour", "shift")}


def _check_type(path: str, default, value):
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: must be finite, got {value!r}")
        return float(value)
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
    elif isinstance(default, list):
        if not isinstance(value, list) or len(value) != len(default):
            raise ConfigError(f"{path}: expected a list of {len(default)} numbers, got {value!r}")
        out = []
        for i, v in enumerate(value):
            out.append(_check_type(f"{path}[{i}]", default[i], v))
        return out
    return value


def _merge(path: tuple, default: dict, given: dict) -> dict:
    out = copy.deepcopy(default)
    for key, value in given.items():
        name = ".".join(path + (key,))
        if path + (key,) in _FREE_TABLES:
            if not isinstance(value, dict):
                raise ConfigError(f"{name}: expected a table")
            for colour, rgb in value.items():
                out[key][colour] = _check_type(f"{name}.{colour}", [1.0, 1.0, 1.0], rgb)
            continue
        if key not in default:
            raise ConfigError(f"unknown config key '{name}'")
        d = default[key]
        if key == "lights" and not path:
            if not isinstance(value, list):
                raise ConfigError("lights: expected an array of tables ([[lights]])")
            lights = []
            for i, light in enumerate(value):
                if not isinstance(light, dict):
                    raise ConfigError(f"lights[{i}]: expected a table")
                lights.append(_merge((f"lights[{i}]",), LIGHT_DEFAULTS, light))
            out[key] = lights
        elif isinstance(d, dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{name}: expected a table")
            out[key] = _merge(path + (key,), d, value)
        else:
            out[key] = _check_type(name, d, value)
    return out


def _validate(c: dict) -> None:
    def need(ok, key, why):
        if not ok:
            raise ConfigError(f"{key}: {why}")

    g = c["gripper"]
    need(0 < g["force_min_n"] <= g["force_max_n"], "gripper.force_min_n", "need 0 < min <= force_max_n")
    need(0 < g["speed_min_mps"] <= g["speed_max_mps"], "gripper.speed_min_mps", "need 0 < min <= speed_max_mps")
    need(g["activation_s"] >= 0, "gripper.activation_s", "must be >= 0")
    need(g["finger_kp"] > 0, "gripper.finger_kp", "must be > 0")
    r = c["render"]
    need(0 < r["rate_hz"] <= 240, "render.rate_hz", "must be in (0, 240]")
    need(1 <= r["jpeg_quality"] <= 100, "render.jpeg_quality", "must be 1..100")
    need(r["noise_std"] >= 0, "render.noise_std", "must be >= 0")
    need(64 <= r["shadow_size"] <= 8192, "render.shadow_size", "must be 64..8192")
    need(0 <= r["msaa_samples"] <= 16, "render.msaa_samples", "must be 0..16")
    for view, cam in c["cameras"].items():
        need(8 <= cam["width"] <= 1024, f"cameras.{view}.width", "must be 8..1024")
        need(8 <= cam["height"] <= 1024, f"cameras.{view}.height", "must be 8..1024")
        need(10 < cam["fov_deg"] < 170, f"cameras.{view}.fov_deg", "must be in (10, 170)")
    m = c["materials"]
    need(m["table_style"] in ("wood", "laminate", "flat"), "materials.table_style",
         "must be wood, laminate or flat")
    need(c["colour"]["jitter_std"] >= 0, "colour.jitter_std", "must be >= 0")
    p = c["physics"]
    need(p["cube_mass_kg"] >= 0 and p["plate_mass_kg"] >= 0, "physics.cube_mass_kg",
         "masses must be >= 0 (0: as POST /scene sends)")
    need(p["settle_ms"] >= 0, "physics.settle_ms", "must be >= 0")
    need(len(c["lights"]) <= 8, "lights", "at most 8 lights")
    need(isinstance(c["seed"], int) and c["seed"] >= 0, "seed", "must be a non-negative integer")


def from_dict(given: dict) -> dict:
    c = _merge((), DEFAULTS, given)
    _validate(c)
    return c


def from_toml_str(text: str) -> dict:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"TOML syntax: {e}") from e
    return from_dict(data)


def load(path) -> dict:
    if path is None:
        return from_dict({})
    return from_toml_str(Path(path).read_text(encoding="utf-8"))
