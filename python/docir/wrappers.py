"""Observation transforms (DOCIR, ablations A/B/C, OCR, Flat) and an episode GIF recorder."""

import numpy as np
import gymnasium as gym
from gymnasium import spaces

from ._native import mask, write_gif

_GROUPS = {"docir": (3, 4), "ablation-a": (2, 4), "ablation-b": (2, 4), "ablation-c": (2, 4), "flat": (1, 3)}


class DocirObservation(gym.Wrapper):
    """Replaces both views' RGB and segmentation by the grouping's masked images, as the Rust
    trainer feeds its encoders: ``{"base": (groups, channels, H, W), "wrist": ..., "proprio"}``
    (channels ``R, G, B, mask``, or ``R, G, B`` for Flat), float32 in [0, 1] or uint8.

    The objects of interest are the episode's (``info["interest"]``: the target for Pick, the
    target and the held cube for Place); OCR gets one slot per object (``slots``, default the
    scene's object count).
    """

    def __init__(self, env, grouping="docir", slots=None, dtype="float32"):
        super().__init__(env)
        base = env.unwrapped
        if not base.config["render"]:
            raise ValueError("DocirObservation needs rendered views (config render = true)")
        self.id_map = base.id_map
        n_objects = len(self.id_map["objects"])
        if grouping == "ocr":
            slots = n_objects if slots is None else slots
            groups, channels = 1 + slots, 4
        elif grouping in _GROUPS:
            groups, channels = _GROUPS[grouping]
        else:
            raise ValueError(f"unknown grouping {grouping!r} (docir, ablation-a, ablation-b, ablation-c, ocr, flat)")
        if dtype not in ("float32", "uint8"):
            raise ValueError(f"dtype {dtype!r}: float32 or uint8")
        self.grouping, self.slots, self.dtype = grouping, slots, dtype
        h, w = base.config["height"], base.config["width"]
        high = 1.0 if dtype == "float32" else 255
        img = spaces.Box(0, high, (groups, channels, h, w), np.dtype(dtype))
        self.observation_space = spaces.Dict({
            "base": img,
            "wrist": img,
            "proprio": env.observation_space["proprio"],
        })
        self._interest = None

    def _transform(self, obs):
        out = {}
        for view in ("base", "wrist"):
            out[view] = mask(obs[f"{view}_rgb"], obs[f"{view}_seg"], self.id_map, self._interest,
                             self.grouping, self.slots, self.dtype)
        out["proprio"] = obs["proprio"]
        return out

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._interest = list(info["interest"])
        return self._transform(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._interest = list(info["interest"])
        return self._transform(obs), reward, terminated, truncated, info


class EpisodeRecorder(gym.Wrapper):
    """Writes each episode as an animated GIF: both views side by side, then the three DOCIR
    groups of each view, with the action drawn as bars under the frame. ``path`` may contain
    ``{episode}``."""

    def __init__(self, env, path, fps=None):
        super().__init__(env)
        if not env.unwrapped.config["render"]:
            raise ValueError("EpisodeRecorder needs rendered views (config render = true)")
        self.path, self.fps = path, fps or env.metadata.get("render_fps", 20)
        self.episode, self.frames, self._interest = -1, [], None

    def _frame(self, obs, action):
        id_map = self.env.unwrapped.id_map
        rows = []
        for view in ("base", "wrist"):
            rgb, seg = obs[f"{view}_rgb"], obs[f"{view}_seg"]
            groups = mask(rgb, seg, id_map, self._interest, "docir", None, "uint8")
            tiles = [rgb] + [np.transpose(g[:3], (1, 2, 0)) for g in groups]
            gap = np.zeros((rgb.shape[0], 2, 3), np.uint8)
            rows.append(np.concatenate(sum(([t, gap] for t in tiles), [])[:-1], axis=1))
        frame = np.concatenate(rows, axis=0)
        bars = np.zeros((8, frame.shape[1], 3), np.uint8)
        mid, span = frame.shape[1] // 8, frame.shape[1] // 8 - 2
        for k, v in enumerate(np.clip(np.asarray(action, np.float32), -1, 1)):
            x0 = (2 * k + 1) * mid
            x1 = x0 + int(round(float(v) * span))
            lo, hi = sorted((x0, x1))
            bars[2:6, lo:hi + 1] = (80, 200, 80) if v >= 0 else (220, 80, 80)
            bars[:, x0] = 255
        return np.ascontiguousarray(np.concatenate([frame, bars], axis=0))

    def _flush(self):
        if self.frames:
            write_gif(str(self.path).format(episode=self.episode), self.frames, float(self.fps))
        self.frames = []

    def reset(self, **kwargs):
        self._flush()
        obs, info = self.env.reset(**kwargs)
        self.episode += 1
        self._interest = list(info["interest"])
        self.frames.append(self._frame(obs, np.zeros(4, np.float32)))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._interest = list(info["interest"])
        self.frames.append(self._frame(obs, action))
        if terminated or truncated:
            self._flush()
        return obs, reward, terminated, truncated, info

    def close(self):
        self._flush()
        super().close()
