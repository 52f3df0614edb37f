"""Configs: the TOML files the Rust examples read, a dict of the same keys, or keyword
overrides; the Rust side validates them and its message becomes the ``ValueError``."""

import copy
import json
import os
import tomllib
from collections.abc import Mapping

# Keyword arguments of the envs that set a top-level config key.
OVERRIDES = ("task", "target", "fixed_target", "cubes", "plates", "width", "height", "max_steps", "render", "ood")


def load_config(config=None, **overrides):
    """The config as a dict: ``config`` is ``None`` (the defaults), a path to a TOML file, or a
    mapping; keyword overrides (``task``, ``target``, ``cubes``, ...) replace top-level keys;
    ``None`` values are ignored."""
    if config is None:
        cfg = {}
    elif isinstance(config, (str, os.PathLike)):
        try:
            with open(config, "rb") as f:
                cfg = tomllib.load(f)
        except OSError as e:
            raise ValueError(f"config {os.fspath(config)!r}: {e.strerror or e}") from e
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"config {os.fspath(config)!r}: {e}") from e
    elif isinstance(config, Mapping):
        cfg = copy.deepcopy(dict(config))
    else:
        raise ValueError(f"config must be a path, a dict or None, not {type(config).__name__}")
    for key, value in overrides.items():
        if key not in OVERRIDES:
            raise ValueError(f"unknown argument {key!r} (config keys: {', '.join(OVERRIDES)})")
        if value is not None:
            cfg[key] = value
    return cfg


def to_json(cfg):
    try:
        return json.dumps(cfg)
    except (TypeError, ValueError) as e:
        raise ValueError(f"config is not plain data: {e}") from e
