"""DOCIR's tabletop simulator (Rust, docir-sim) as Gymnasium environments.

    import gymnasium as gym
    import docir  # registers docir/Pick-v0 and docir/Place-v0

    env = gym.make("docir/Pick-v0", target="varying", cubes=3, plates=2)
    obs, info = env.reset(seed=0)          # the Rust Env::reset(0) episode
    envs = gym.make_vec("docir/Pick-v0", num_envs=16, vectorization_mode="vector_entry_point")

Observations are a dict of both cameras' RGB and segmentation, proprioception, the
privileged state and the target's object index; ``info["id_map"]`` (at reset) and
``info["interest"]`` say which segmentation ids are the robot, the objects and the objects of
interest, which is what :func:`docir.mask` and :class:`docir.DocirObservation` need to build
the DOCIR, ablation, OCR or Flat inputs.
"""

from gymnasium.envs.registration import register, registry

from . import _native
from ._native import MAX_SEG_ID, PROPRIO_DIM, mask, write_gif
from .config import load_config
from .env import DocirEnv
from .vector import DocirVectorEnv
from .wrappers import DocirObservation, EpisodeRecorder

__all__ = [
    "DocirEnv",
    "DocirVectorEnv",
    "DocirObservation",
    "EpisodeRecorder",
    "load_config",
    "mask",
    "write_gif",
    "MAX_SEG_ID",
    "PROPRIO_DIM",
]

for _task in ("Pick", "Place"):
    _id = f"docir/{_task}-v0"
    if _id not in registry:
        register(
            id=_id,
            entry_point="docir.env:DocirEnv",
            vector_entry_point="docir.vector:DocirVectorEnv",
            kwargs={"task": _task.lower()},
        )
