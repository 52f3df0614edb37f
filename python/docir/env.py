"""One simulator as a ``gymnasium.Env``."""

import json

import gymnasium as gym
import numpy as np

from . import _native
from .config import load_config, to_json
from .spaces import action_space, observation_space


class DocirEnv(gym.Env):
    """Pick or Place on the tabletop, stepped at 20 Hz (``docir_sim::SimEnv``).

    ``reset(seed=k)`` plays the Rust ``Env::reset(k)`` episode (the same episode the Rust
    trainer and ``evaluate`` number ``k``); ``reset()`` without a seed draws the next episode
    seed from ``self.np_random``; ``options={"episode_seed": k}`` picks one explicitly.
    Episodes end by success or failure (``terminated``) or at the step limit (``truncated``),
    so no ``TimeLimit`` wrapper is needed.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task=None, target=None, cubes=None, plates=None, width=None, height=None,
                 config=None, render_mode=None, **overrides):
        cfg = load_config(config, task=task, target=target, cubes=cubes, plates=plates,
                          width=width, height=height, **overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is supported")
        self._sim = _native.Sim(to_json(cfg))
        self.config = json.loads(self._sim.config_json())
        self.render_mode = render_mode
        self.id_map = self._sim.id_map()
        num_objects = len(self.id_map["objects"])
        self.observation_space = observation_space(self.config, self._sim.state_dim, num_objects)
        self.action_space = action_space()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"episode_seed"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)} (known: episode_seed)")
        if "episode_seed" in options:
            episode = int(options["episode_seed"])
        elif seed is not None:
            episode = int(seed)
        else:
            episode = int(self.np_random.integers(0, 2**63 - 1))
        if episode < 0:
            raise ValueError(f"episode seed {episode} must be non-negative")
        obs, info = self._sim.reset(episode)
        info["id_map"] = {k: list(v) for k, v in self.id_map.items()}
        return obs, info

    def step(self, action):
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        obs, reward, terminated, truncated, info = self._sim.step(a.tolist())
        return obs, float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() without render_mode: pass render_mode='rgb_array' to make()")
            return None
        return self._sim.render()
