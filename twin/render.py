"""Offscreen rendering of the twin's two cameras (MuJoCo ``Renderer``, EGL or OSMesa) in a
thread of its own, from a copy of the physics state, at a fixed rate.

Each tick renders one frame of each view: it asks the physics thread for a copy of the
physics state (``TwinSim.snapshot_into``, taken at the end of a physics step), renders the
view's RGB (and, while someone reads it, its segmentation), adds the configured sensor noise
and publishes the :class:`Frame`. Encoding (JPEG/PNG) happens on demand, once per frame.
"""

from __future__ import annotations

import copy
import io
import logging
import os
import threading
import time
from collections import deque

import mujoco
import numpy as np
from PIL import Image

from . import scene_params as S

log = logging.getLogger("twin.render")

VIEWS = ("base", "wrist")
#: Niceness of the render thread (Linux: per thread), above the rest of the process.
RENDER_NICE = 5


class Frame:
    def __init__(self, view, seq, time_us, rgb, seg, jpeg_quality):
        self.view, self.seq, self.time_us = view, seq, time_us
        self.rgb, self.seg = rgb, seg
        self.jpeg_quality = jpeg_quality
        self._enc = {}
        self._lock = threading.Lock()

    def encoded(self, kind: str) -> bytes:
        with self._lock:
            if kind not in self._enc:
                buf = io.BytesIO()
                if kind == "jpg":
                    Image.fromarray(self.rgb).save(buf, "JPEG", quality=self.jpeg_quality)
                elif kind == "png":
                    Image.fromarray(self.rgb).save(buf, "PNG", compress_level=1)
                elif kind == "seg":
                    Image.fromarray(self.seg.astype(np.uint16)).save(buf, "PNG", compress_level=1)
                else:
                    raise KeyError(kind)
                self._enc[kind] = buf.getvalue()
            return self._enc[kind]


class FrameStore:
    """The latest frame per view; ``freeze`` serves the current ones (with their original
    capture times) for a while, as a stalled camera would. Segmentation is rendered only
    while someone reads it (:meth:`want_seg`), so a run that never asks pays nothing."""

    #: How long one seg.png request keeps segmentation on.
    SEG_HOLD_S = 2.0

    def __init__(self):
        self.cond = threading.Condition()
        self.frames = {}
        self.frozen = None
        self.frozen_until = 0.0
        self.seg_until = 0.0

    def publish(self, frames: dict):
        """Replaces the latest frame of the views in ``frames``."""
        with self.cond:
            self.frames = {**self.frames, **frames}
            self.cond.notify_all()

    def freeze(self, ms: float):
        with self.cond:
            self.frozen = dict(self.frames)
            self.frozen_until = time.monotonic() + ms / 1000.0

    def frozen_ms_left(self) -> float:
        with self.cond:
            if self.frozen is None:
                return 0.0
            return max(0.0, (self.frozen_until - time.monotonic()) * 1000.0)

    def want_seg(self):
        with self.cond:
            self.seg_until = time.monotonic() + self.SEG_HOLD_S

    def seg_wanted(self) -> bool:
        return time.monotonic() < self.seg_until

    def latest(self, view):
        with self.cond:
            if self.frozen is not None:
                if time.monotonic() < self.frozen_until:
                    return self.frozen.get(view)
                self.frozen = None
            return self.frames.get(view)

    def wait_newer(self, view, seq, timeout, need_seg=False):
        """The first frame of ``view`` with a sequence number above ``seq`` (and a
        segmentation, with ``need_seg``), or the latest after ``timeout``."""
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                f = self.latest(view)
                if f is not None and f.seq > seq and (f.seg is not None or not need_seg):
                    return f
                left = end - time.monotonic()
                if left <= 0:
                    return f
                self.cond.wait(min(left, 0.05))


class Renderer:
    """Both views' RGB (+ segmentation) of one state. Must live on one thread (GL
    context); views of the same size share one MuJoCo renderer and GL context."""

    def __init__(self, model, cfg):
        self.model = copy.copy(model)  # the render thread's own copy; appearance synced in
        self.data = mujoco.MjData(self.model)
        self.cfg = cfg
        self.version = None
        self.labels = None
        self.r = {}
        self.view_size = {}
        for v in VIEWS:
            c = cfg["cameras"][v]
            size = (c["height"], c["width"])
            self.view_size[v] = size
            if size not in self.r:
                self.r[size] = mujoco.Renderer(self.model, *size)
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[:] = (1, 1, 1, 0, 0, 0)
        self.opt.sitegroup[:] = 0
        self.rng = {v: np.random.default_rng([cfg["seed"], i]) for i, v in enumerate(VIEWS)}
        self.times = {f"{v}_{k}": deque(maxlen=300) for v in VIEWS for k in ("rgb", "seg")}

    def sync(self, appearance):
        if appearance is None or appearance["version"] == self.version:
            return
        m = self.model
        m.geom_size[:] = appearance["geom_size"]
        m.geom_rbound[:] = appearance["geom_rbound"]
        m.geom_aabb[:] = appearance["geom_aabb"]
        m.mat_rgba[:] = appearance["mat_rgba"]
        self.labels = appearance["labels"]
        self.version = appearance["version"]

    def render(self, want_seg=True, views=VIEWS):
        """``{view: (rgb uint8 HxWx3, seg uint16 HxW or None)}`` of the synced state."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        out = {}
        noise = self.cfg["render"]["noise_std"]
        flags = mujoco.mjtRndFlag
        for v in views:
            r = self.r[self.view_size[v]]
            t = time.perf_counter()
            r.update_scene(self.data, camera=v, scene_option=self.opt)
            rgb = r.render()
            self.times[f"{v}_rgb"].append(time.perf_counter() - t)
            if noise > 0:
                rgb = np.clip(rgb + self.rng[v].normal(0.0, noise, rgb.shape), 0, 255).astype(np.uint8)
            seg = None
            if want_seg:
                t = time.perf_counter()
                # Labels need no lighting: skip the shadow and reflection passes.
                keep = r.scene.flags.copy()
                r.scene.flags[flags.mjRND_SHADOW] = 0
                r.scene.flags[flags.mjRND_REFLECTION] = 0
                r.scene.flags[flags.mjRND_SKYBOX] = 0
                r.enable_segmentation_rendering()
                try:
                    ids = r.render()
                finally:
                    r.disable_segmentation_rendering()
                    np.copyto(r.scene.flags, keep)
                obj, typ = ids[..., 0], ids[..., 1]
                seg = np.zeros(obj.shape, dtype=np.uint16)
                geom = (typ == int(mujoco.mjtObj.mjOBJ_GEOM)) & (obj >= 0)
                seg[geom] = self.labels[obj[geom]]
                other = (obj >= 0) & ~geom
                seg[other] = S.LABEL_OTHER
                self.times[f"{v}_seg"].append(time.perf_counter() - t)
            out[v] = (rgb, seg)
        return out

    def stats(self):
        return {k: {"mean_ms": float(np.mean(t) * 1e3), "p95_ms": float(np.percentile(t, 95) * 1e3)}
                for k, t in self.times.items() if t}

    def close(self):
        for r in self.r.values():
            r.close()
        self.r = {}


class RenderThread(threading.Thread):
    def __init__(self, sim, cfg, store: FrameStore):
        super().__init__(name="twin-render", daemon=True)
        self.sim, self.cfg, self.store = sim, cfg, store
        self.period = 1.0 / cfg["render"]["rate_hz"]
        self.stop_ev = threading.Event()
        self.started_ok = threading.Event()
        self.error = None
        self.seq = 0
        self.renderer = None
        self.tick_times = deque(maxlen=300)
        self.publish_times = deque(maxlen=300)
        self.skipped = 0
        self.missed = 0

    def run(self):
        try:
            # Rendering yields the CPU to the 1 kHz physics thread (a frame a little late
            # is a camera's normal jitter; a late physics step is a late FCI state).
            try:
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), RENDER_NICE)
            except (AttributeError, OSError):
                pass
            self.renderer = Renderer(self.sim.model, self.cfg)
            self._tick()
            self.started_ok.set()
            nxt = time.monotonic() + self.period
            while not self.stop_ev.is_set():
                now = time.monotonic()
                if nxt > now:
                    self.stop_ev.wait(nxt - now)
                    if self.stop_ev.is_set():
                        break
                t = time.perf_counter()
                try:
                    self._tick()
                except TimeoutError as e:
                    # A stalled physics loop stalls the camera too (its frames age).
                    self.missed += 1
                    log.warning("render tick skipped: %s", e)
                    nxt = time.monotonic() + self.period
                    continue
                self.tick_times.append(time.perf_counter() - t)
                nxt += self.period
                if nxt < time.monotonic():
                    # Slower than rate_hz: the next tick starts at once (the views then
                    # run at the render's own pace, their frames as fresh as it allows).
                    self.skipped += 1
                    nxt = time.monotonic()
        except Exception as e:  # surfaced on /health and by main
            self.error = e
            log.exception("render thread failed")
            self.started_ok.set()
        finally:
            if self.renderer is not None:
                self.renderer.close()

    def _tick(self):
        """One frame of each view, each from its own copy of the state (as two free-running
        cameras: a view's frame is as old as its own render, not the whole tick)."""
        r = self.renderer
        want_seg = self.cfg["render"]["segmentation"] and self.store.seg_wanted()
        q = self.cfg["render"]["jpeg_quality"]
        self.seq += 1
        for v in VIEWS:
            t_us, appearance = self.sim.snapshot_into(r.data)
            r.sync(appearance)
            rgb, seg = r.render(want_seg, views=(v,))[v]
            self.store.publish({v: Frame(v, self.seq, t_us, rgb, seg, q)})
        self.publish_times.append(time.monotonic())

    def stats(self):
        out = {"frames": self.seq, "rate_hz": 1.0 / self.period, "overruns": self.skipped,
               "missed_snapshots": self.missed}
        if self.renderer is not None:
            out["views"] = self.renderer.stats()
        if self.tick_times:
            out["tick_mean_ms"] = float(np.mean(self.tick_times) * 1e3)
            out["tick_p95_ms"] = float(np.percentile(self.tick_times, 95) * 1e3)
        p = list(self.publish_times)
        if len(p) > 2 and p[-1] > p[0]:
            # Frames per second of each view over the last few seconds.
            out["measured_hz"] = (len(p) - 1) / (p[-1] - p[0])
        return out

    def stop(self):
        self.stop_ev.set()
        self.join(timeout=5)
