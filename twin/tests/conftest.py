"""Shared fixtures of the twin's tests: the repo root on sys.path (``import twin``), an
offscreen GL backend chosen before MuJoCo is imported, the lab config, a fresh TwinSim."""

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("LP_NUM_THREADS", "0")


@pytest.fixture(scope="session")
def cfg():
    from twin import config

    return config.load(REPO / "twin" / "lab.toml")


@pytest.fixture
def sim(cfg):
    from twin.sim import TwinSim

    s = TwinSim(cfg)
    s.initialize_simulation()
    return s
