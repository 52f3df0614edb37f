"""A batch of simulators stepped in Rust threads as a ``gymnasium.vector.VectorEnv``."""

import json
import os

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from . import _native
from .config import load_config, to_json
from .spaces import action_space, observation_space

_MODES = {AutoresetMode.NEXT_STEP: "next_step", AutoresetMode.SAME_STEP: "same_step"}


class DocirVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` simulators of one config, stepped on ``threads`` Rust threads (default:
    all cores) with the GIL released; observations come back as batched numpy arrays.

    Episode ``k`` of env ``i`` plays the seed ``seed + k * num_envs + i``: the episodes of the
    Rust ``VecEnv`` with that base seed, and for ``k = 0`` Gymnasium's convention of seeding
    env ``i`` with ``seed + i``. ``autoreset_mode`` is ``NEXT_STEP`` (Gymnasium's default: the
    step after an episode ends resets that env, ignores its action and returns reward 0) or
    ``SAME_STEP`` (the ending step resets; the last observation is in
    ``infos["final_obs"]`` and its objects of interest in ``infos["final_info"]``, both
    masked by ``infos["_final_obs"]``).
    """

    def __init__(self, num_envs=1, task=None, target=None, cubes=None, plates=None, width=None,
                 height=None, config=None, threads=None, autoreset_mode=AutoresetMode.NEXT_STEP,
                 render_mode=None, **overrides):
        cfg = load_config(config, task=task, target=target, cubes=cubes, plates=plates,
                          width=width, height=height, **overrides)
        mode = AutoresetMode(autoreset_mode)
        if mode not in _MODES:
            raise ValueError(f"autoreset_mode {mode}: NEXT_STEP or SAME_STEP")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is supported")
        threads = os.cpu_count() or 1 if threads is None else int(threads)
        self._sim = _native.VecSim(to_json(cfg), int(num_envs), threads, _MODES[mode])
        self.num_envs = self._sim.num_envs
        self.config = json.loads(self._sim.config_json())
        self.id_map = self._sim.id_map()
        self.metadata = {"autoreset_mode": mode, "render_modes": ["rgb_array"], "render_fps": 20}
        self.render_mode = render_mode
        self.single_observation_space = observation_space(
            self.config, self._sim.state_dim, len(self.id_map["objects"]))
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed=None, options=None):
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}")
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs or any(s != seed[0] + i for i, s in enumerate(seed)):
                raise ValueError("per-env seeds must be consecutive (seed + i for env i); pass one int")
            seed = seed[0]
        super().reset(seed=seed)
        base = int(self.np_random.integers(0, 2**62)) if seed is None else int(seed)
        if base < 0:
            raise ValueError(f"seed {base} must be non-negative")
        obs, infos = self._sim.reset(base)
        return obs, self._vector_info(infos)

    def step(self, actions):
        actions = np.ascontiguousarray(actions, dtype=np.float32).reshape(self.num_envs, -1)
        obs, rewards, terminations, truncations, infos = self._sim.step(actions)
        return obs, rewards, terminations, truncations, self._vector_info(infos)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() without render_mode: pass render_mode='rgb_array'")
            return None
        return tuple(self._sim.render(i) for i in range(self.num_envs))

    def _vector_info(self, infos):
        """Gymnasium's vector info layout: every key has a boolean mask ``_key``."""
        out = {}
        finals = infos.pop("final_obs")
        every = np.ones(self.num_envs, dtype=bool)
        for key, value in infos.items():
            out[key] = value
            out[f"_{key}"] = every
        if finals:
            final_obs = np.full(self.num_envs, None, dtype=object)
            final_info = np.full(self.num_envs, None, dtype=object)
            mask = np.zeros(self.num_envs, dtype=bool)
            for i, o, interest in finals:
                final_obs[i], final_info[i], mask[i] = o, {"interest": interest}, True
            out["final_obs"], out["_final_obs"] = final_obs, mask
            out["final_info"], out["_final_info"] = final_info, mask
        return out
