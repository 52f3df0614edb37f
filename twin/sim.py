"""The twin's physics: franka-sim's MuJoCo FR3 simulator (``MujocoFrankaSim``), subclassed
to load the twin's world and to run the twin's own per-step work in its physics thread, in
lockstep with the 1 kHz FCI loop:

* ``_apply_control`` (called by franka-sim before each ``mj_step``): franka-sim's arm
  control, then the Robotiq's servo target and force limit (``Registers.step``);
* ``_read_and_publish_state`` (called by franka-sim after each step): franka-sim's state
  publish, then :meth:`TwinSim._after_step`: queued scene changes, the judge, frame
  snapshots for the render thread (state copied under a lock) and loop timing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque

import mujoco
import numpy as np
from franka_sim import mujoco_franka_sim as fsim
from franka_sim.mujoco_franka_sim import MujocoFrankaSim

from . import scene_params as S
from . import world
from .robotiq import Registers

log = logging.getLogger("twin.sim")

JUDGE_EVERY = 5  # physics steps between judge updates (200 Hz)


def copy_state(dst, src) -> None:
    """The physics state (time, qpos, qvel, act, mocap) of ``src`` into ``dst`` (the Python
    bindings of MuJoCo 3.2 have no ``mj_copyData``; the render side recomputes the rest with
    ``mj_kinematics``)."""
    dst.time = src.time
    dst.qpos[:] = src.qpos
    dst.qvel[:] = src.qvel
    if src.act.size:
        dst.act[:] = src.act
    if src.mocap_pos.size:
        dst.mocap_pos[:] = src.mocap_pos
        dst.mocap_quat[:] = src.mocap_quat


class SceneError(ValueError):
    """A POST /scene that cannot be laid out (the HTTP layer answers 400)."""


def _quat_yaw(yaw: float):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


class TwinSim(MujocoFrankaSim):
    def __init__(self, cfg: dict):
        super().__init__(enable_vis=False, model_path=None, enable_hand=False)
        self.cfg = cfg
        self.gripper = Registers(cfg, S.STROKE)
        self.snap_lock = threading.Lock()
        self._snap_requests: list = []  # (dst MjData, event, holder dict)
        self._pending = deque()  # scene jobs for the physics thread
        self._job = None
        self.scene = None
        self.judge_state = {"outcome": "idle", "why": "no scene laid out yet", "grasped": False,
                            "target_lift_m": 0.0, "displaced": []}
        self.scene_version = 0
        self.appearance = None  # arrays the render thread copies into its model
        self.labels = None
        self._steps = 0
        self._last_tick = None
        self.periods = deque(maxlen=20000)  # wall seconds between physics steps
        self._rtf_window = deque(maxlen=2000)  # (wall, sim time)
        self.ready = threading.Event()
        self.rng = np.random.default_rng(cfg["seed"])

    # ---- construction --------------------------------------------------------------------
    def initialize_simulation(self) -> None:
        xml = world.world_xml(self.cfg)
        self.model_path = str(world.BUILD / "world.xml")
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.prefix = "panda_"
        self.data = mujoco.MjData(self.model)
        self._bind_model()
        self._configure_model()
        self._bind_twin()
        self.data.qpos[self.arm_qpos_adr] = fsim.ARM_INITIAL_Q
        # The fingers start open, where the servo's initial target (Registers.ctrl) is.
        for qa in self.finger_q:
            self.data.qpos[qa] = S.STROKE / 2
        self._park_all()
        mujoco.mj_forward(self.model, self.data)
        for _ in range(fsim.SETTLE_STEPS):
            self._apply_control()
            mujoco.mj_step(self.model, self.data)
        self._read_and_publish_state()
        log.info("twin world compiled: %d bodies, %d geoms, %d dofs", self.model.nbody,
                 self.model.ngeom, self.model.nv)

    def _bind_twin(self):
        m = self.model
        name = lambda t, n: mujoco.mj_name2id(m, t, n)
        G, B, J = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT
        self.act_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "gripper_servo")
        self.finger_q = [m.jnt_qposadr[name(J, f"gripper_{s}_slide")] for s in ("left", "right")]
        self.finger_v = [m.jnt_dofadr[name(J, f"gripper_{s}_slide")] for s in ("left", "right")]
        self.pad_geoms = (name(G, "gripper_left_pad"), name(G, "gripper_right_pad"))
        self.slots = {}
        for kind, n in (("cube", S.MAX_CUBES), ("plate", S.MAX_PLATES)):
            for i in range(n):
                b = name(B, f"{kind}{i}")
                j = name(J, f"{kind}{i}_free")
                self.slots[(kind, i)] = {
                    "body": b, "geom": name(G, f"{kind}{i}"),
                    "qpos": m.jnt_qposadr[j], "dof": m.jnt_dofadr[j],
                    "mat": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, f"{kind}{i}_mat"),
                }
        # Segmentation labels per geom.
        robot_root = name(B, "panda_link0")
        lut = np.full(m.ngeom, S.LABEL_OTHER, dtype=np.uint16)
        for g in range(m.ngeom):
            gname = mujoco.mj_id2name(m, G, g) or ""
            b = m.geom_bodyid[g]
            if gname == "floor":
                lut[g] = S.LABEL_BACKGROUND
            elif gname.startswith("table_"):
                lut[g] = S.LABEL_TABLE
            elif m.body_rootid[b] == robot_root:
                lut[g] = S.LABEL_ROBOT
        self.robot_geoms = np.flatnonzero(lut == S.LABEL_ROBOT)
        self.base_lut = lut
        self.labels = lut.copy()
        self._scratch = mujoco.MjData(m)
        self._publish_appearance()

    def _publish_appearance(self):
        m = self.model
        self.appearance = {
            "version": self.scene_version,
            "geom_size": m.geom_size.copy(), "geom_rbound": m.geom_rbound.copy(),
            "geom_aabb": m.geom_aabb.copy(), "mat_rgba": m.mat_rgba.copy(),
            "labels": self.labels.copy(),
        }

    def _park(self, slot):
        m, d = self.model, self.data
        kind, i = slot
        s = self.slots[slot]
        qa, da = s["qpos"], s["dof"]
        d.qpos[qa:qa + 3] = (world.PARK[0] - 0.3 * i, world.PARK[1] + (0.5 if kind == "plate" else 0.0), world.PARK[2])
        d.qpos[qa + 3:qa + 7] = (1, 0, 0, 0)
        d.qvel[da:da + 6] = 0
        m.body_gravcomp[s["body"]] = 1.0
        m.geom_contype[s["geom"]] = 0
        m.geom_conaffinity[s["geom"]] = 0

    def _park_all(self):
        for slot in self.slots:
            self._park(slot)

    # ---- franka-sim hooks ----------------------------------------------------------------
    def _apply_control(self) -> None:
        super()._apply_control()
        d = self.data
        opening = d.qpos[self.finger_q[0]] + d.qpos[self.finger_q[1]]
        speed = d.qvel[self.finger_v[0]] + d.qvel[self.finger_v[1]]
        force = float(d.actuator_force[self.act_id])
        target, flim = self.gripper.step(self.dt, float(opening), float(speed), force)
        d.ctrl[self.act_id] = target
        self.model.actuator_forcerange[self.act_id] = (-flim, flim)

    def _read_and_publish_state(self) -> None:
        super()._read_and_publish_state()
        if self.appearance is not None:
            self._after_step()

    def _after_step(self):
        now = time.perf_counter()
        if self._last_tick is not None and self.running:
            self.periods.append(now - self._last_tick)
        self._last_tick = now
        self._rtf_window.append((now, self.data.time))
        self._steps += 1
        if self._job is None and self._pending:
            self._start_job(self._pending.popleft())
        if self._job is not None:
            self._job["settle"] -= 1
            if self._job["settle"] <= 0:
                self._finish_job()
        elif self.scene is not None and self._steps % JUDGE_EVERY == 0:
            self._judge()
        if self._snap_requests:
            with self.snap_lock:
                reqs, self._snap_requests = self._snap_requests, []
                t_us = time.time_ns() // 1000
                for dst, ev, holder in reqs:
                    copy_state(dst, self.data)
                    holder["time_us"] = t_us
                    holder["appearance"] = self.appearance
                    ev.set()
        if not self.ready.is_set():
            self.ready.set()

    def run_twin_steps(self, n: int) -> None:
        """Steps the physics ``n`` times as fast as the host can, hooks included (tests and
        tools that own the clock; not while the FCI loop runs)."""
        for _ in range(n):
            self._apply_control()
            mujoco.mj_step(self.model, self.data)
            self._read_and_publish_state()

    # ---- frames --------------------------------------------------------------------------
    def snapshot_into(self, dst, timeout=0.5):
        """Copies the physics state into ``dst`` at the end of the next physics step;
        returns ``(CLOCK_REALTIME µs of the copy, appearance)``."""
        ev, holder = threading.Event(), {}
        if not self.running:
            with self.snap_lock:
                copy_state(dst, self.data)
                return time.time_ns() // 1000, self.appearance
        with self.snap_lock:
            self._snap_requests.append((dst, ev, holder))
        if not ev.wait(timeout):
            with self.snap_lock:
                self._snap_requests = [r for r in self._snap_requests if r[1] is not ev]
            raise TimeoutError("physics loop did not answer a snapshot request")
        return holder["time_us"], holder["appearance"]

    # ---- scenes --------------------------------------------------------------------------
    def submit_scene(self, request: dict, timeout: float = 5.0) -> dict:
        """Validates and lays out a scene (in the physics thread); returns the answer or
        raises SceneError."""
        objects = validate_scene(request, self.cfg)
        job = {"request": request, "objects": objects, "done": threading.Event(),
               "error": None, "result": None}
        if self.running:
            self._pending.append(job)
            if not job["done"].wait(timeout):
                raise TimeoutError("the physics loop did not lay out the scene in time")
        else:
            self._start_job(job)
            while self._job is job:
                self.run_twin_steps(1)
        if job["error"]:
            raise SceneError(job["error"])
        return job["result"]

    def _start_job(self, job):
        m, d = self.model, self.data
        self._park_all()
        objects = job["objects"]
        shift = self.cfg["colour"]["shift"]
        jitter = self.cfg["colour"]["jitter_std"]
        rng = np.random.default_rng([self.cfg["seed"], int(job["request"].get("seed", 0))])
        labels = self.base_lut.copy()
        used = {"cube": 0, "plate": 0}
        placed = []
        phys = self.cfg["physics"]
        for k, o in enumerate(objects):
            kind = o["kind"]
            slot = (kind, used[kind])
            used[kind] += 1
            s = self.slots[slot]
            g, b = s["geom"], s["body"]
            if kind == "cube":
                hx, hy, hz = o["half_extents"]
                m.geom_size[g] = (hx, hy, hz)
                m.geom_aabb[g] = (0, 0, 0, hx, hy, hz)
                m.geom_rbound[g] = math.sqrt(hx * hx + hy * hy + hz * hz)
                mass = phys["cube_mass_kg"] or o["mass"]
                inertia = mass / 3.0 * np.array([hy * hy + hz * hz, hx * hx + hz * hz, hx * hx + hy * hy])
            else:
                r, h = o["radius"], o["half_height"]
                m.geom_size[g] = (r, h, 0)
                m.geom_aabb[g] = (0, 0, 0, r, r, h)
                m.geom_rbound[g] = math.sqrt(r * r + h * h)
                mass = phys["plate_mass_kg"] or o["mass"]
                inertia = mass * np.array([(3 * r * r + 4 * h * h) / 12, (3 * r * r + 4 * h * h) / 12, r * r / 2])
            m.body_mass[b] = mass
            m.body_inertia[b] = inertia
            m.body_gravcomp[b] = 0.0
            m.geom_contype[g] = 1
            m.geom_conaffinity[g] = 1
            rgb = np.asarray(o["rgb"], dtype=float)
            colour = o["class"].rsplit("_", 1)[-1] if o.get("class") else ""
            if colour in shift:
                rgb = rgb * np.asarray(shift[colour])
            if jitter > 0:
                rgb = rgb + rng.normal(0.0, jitter, 3)
            m.mat_rgba[s["mat"]] = (*np.clip(rgb, 0, 1), 1.0)
            qa, da = s["qpos"], s["dof"]
            d.qpos[qa:qa + 3] = o["pos"]
            d.qpos[qa + 3:qa + 7] = _quat_yaw(o["yaw"])
            d.qvel[da:da + 6] = 0
            labels[g] = S.LABEL_OBJECT_BASE + k
            placed.append((o["name"], slot))
        # Masses changed: refresh the model's derived constants on a scratch copy.
        mujoco.mj_setConst(m, self._scratch)
        mujoco.mj_forward(m, d)
        err = self._overlaps(placed)
        if err:
            self._park_all()
            mujoco.mj_forward(m, d)
            self.labels = self.base_lut.copy()
            self.scene = None
            self.judge_state = {"outcome": "idle", "why": f"scene rejected: {err}", "grasped": False,
                                "target_lift_m": 0.0, "displaced": []}
            self.scene_version += 1
            self._publish_appearance()
            job["error"] = err
            job["done"].set()
            return
        self.labels = labels
        self.scene_version += 1
        self._publish_appearance()
        job["placed"] = placed
        job["settle"] = max(1, int(round(phys["settle_ms"] / (self.dt * 1000))))
        self._job = job
        self.scene = None

    def _overlaps(self, placed):
        """A reason the laid-out objects are not physical (interpenetrating each other, the
        gripper, the arm or the table), or ``None``."""
        m, d = self.model, self.data
        geom_of = {self.slots[slot]["geom"]: name for name, slot in placed}
        robot = set(self.robot_geoms.tolist())
        table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_surface")
        for c in range(d.ncon):
            con = d.contact[c]
            if con.dist > -1e-3:
                continue
            g1, g2 = int(con.geom[0]), int(con.geom[1])
            for a, b in ((g1, g2), (g2, g1)):
                if a in geom_of:
                    if b in geom_of:
                        return (f"objects {geom_of[a]} and {geom_of[b]} overlap "
                                f"({-con.dist * 1000:.1f} mm)")
                    if b in robot:
                        where = "the gripper" if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, b) or "").startswith("gripper_") else "the arm"
                        return f"object {geom_of[a]} is inside {where} ({-con.dist * 1000:.1f} mm)"
                    if b == table:
                        return f"object {geom_of[a]} is below the table top ({-con.dist * 1000:.1f} mm)"
        return None

    def _finish_job(self):
        job, self._job = self._job, None
        d = self.data
        req = job["request"]
        rest = {}
        for name, slot in job["placed"]:
            qa = self.slots[slot]["qpos"]
            rest[name] = d.qpos[qa:qa + 3].copy()
        target = req.get("target")
        self.scene = {
            "seed": req.get("seed", 0), "task": req.get("task", "pick"), "target": target,
            "lift": float(req.get("lift_height_m", S.LIFT_HEIGHT)),
            "tol": float(req.get("displace_tol_m", S.DISPLACE_TOL)),
            "slots": {name: slot for name, slot in job["placed"]}, "rest": rest,
            "max_disp": {name: 0.0 for name in rest}, "t0": d.time,
        }
        self.judge_state = {"outcome": "running", "why": "episode running", "grasped": False,
                            "target_lift_m": 0.0, "displaced": []}
        settled = {n: [round(float(v), 5) for v in p] for n, p in rest.items()}
        job["result"] = {"ok": True, "objects": len(rest), "scene_version": self.scene_version,
                         "settled_pos": settled, "sim_time_s": d.time}
        job["done"].set()

    def _judge(self):
        sc, d = self.scene, self.data
        js = self.judge_state
        target = sc["target"]
        tslot = sc["slots"].get(target)
        grasped = False
        lift = 0.0
        if tslot is not None:
            tg = self.slots[tslot]["geom"]
            qa = self.slots[tslot]["qpos"]
            lift = float(d.qpos[qa + 2] - sc["rest"][target][2])
            n = d.ncon
            if n:
                geoms = d.contact.geom[:n]
                left, right = self.pad_geoms
                has = lambda pad: bool(np.any(((geoms[:, 0] == tg) & (geoms[:, 1] == pad)) |
                                              ((geoms[:, 1] == tg) & (geoms[:, 0] == pad))))
                grasped = has(left) and has(right)
        worst = []
        for name, slot in sc["slots"].items():
            if name == target:
                continue
            qa = self.slots[slot]["qpos"]
            dist = float(np.linalg.norm(d.qpos[qa:qa + 3] - sc["rest"][name]))
            sc["max_disp"][name] = max(sc["max_disp"][name], dist)
            if dist > sc["tol"]:
                worst.append((name, dist))
        js["grasped"] = grasped
        js["target_lift_m"] = lift
        if js["outcome"] != "running":
            return
        if worst:
            js["outcome"] = "failed"
            js["displaced"] = [n for n, _ in worst]
            js["why"] = "displaced " + ", ".join(f"{n} by {dd * 100:.1f} cm" for n, dd in worst) + \
                f" (tolerance {sc['tol'] * 100:.1f} cm)"
        elif tslot is None:
            js["why"] = f"target {target!r} is not in the scene"
        elif grasped and lift >= sc["lift"]:
            js["outcome"] = "success"
            js["why"] = f"{target} lifted {lift * 100:.1f} cm while grasped, nothing displaced"
        else:
            js["why"] = "episode running"

    def judge(self) -> dict:
        js = dict(self.judge_state)
        js["displaced"] = list(js["displaced"])
        js["sim_time_s"] = float(self.data.time)
        if self.scene is not None:
            js["max_displacement_m"] = {k: round(v, 5) for k, v in self.scene["max_disp"].items()}
        return js

    def object_poses(self) -> dict:
        if self.scene is None:
            return {}
        out = {}
        for name, slot in self.scene["slots"].items():
            qa = self.slots[slot]["qpos"]
            out[name] = [float(v) for v in self.data.qpos[qa:qa + 7]]
        return out

    # ---- timing --------------------------------------------------------------------------
    def timing(self) -> dict:
        p = np.array(self.periods, dtype=float)
        out = {"steps": self._steps, "sim_time_s": float(self.data.time)}
        if p.size:
            out.update({
                "period_mean_ms": float(p.mean() * 1e3),
                "period_p50_ms": float(np.percentile(p, 50) * 1e3),
                "period_p99_ms": float(np.percentile(p, 99) * 1e3),
                "period_max_ms": float(p.max() * 1e3),
                "jitter_std_ms": float(p.std() * 1e3),
                "late_over_2ms": int((p > 0.002).sum()),
                "window": int(p.size),
            })
        w = self._rtf_window
        if len(w) > 10:
            (t0, s0), (t1, s1) = w[0], w[-1]
            if t1 > t0:
                out["rtf"] = float((s1 - s0) / (t1 - t0))
        return out


def validate_scene(req: dict, cfg: dict) -> list:
    """The objects of a POST /scene body, checked and normalised; SceneError names the
    problem."""
    if not isinstance(req, dict):
        raise SceneError("body must be a JSON object")
    objs = req.get("objects")
    if not isinstance(objs, list):
        raise SceneError("'objects' must be a list")
    task = req.get("task", "pick")
    if task != "pick":
        raise SceneError(f"unknown task {task!r} (this twin judges 'pick')")
    counts = {"cube": 0, "plate": 0}
    names = set()
    out = []
    for i, o in enumerate(objs):
        if not isinstance(o, dict):
            raise SceneError(f"objects[{i}] must be an object")
        kind = o.get("kind")
        if kind not in counts:
            raise SceneError(f"objects[{i}]: unknown kind {kind!r} (cube or plate)")
        counts[kind] += 1
        name = o.get("name")
        if not isinstance(name, str) or not name:
            raise SceneError(f"objects[{i}]: 'name' must be a non-empty string")
        if name in names:
            raise SceneError(f"objects[{i}]: duplicate name {name!r}")
        names.add(name)

        def vec(key, n):
            v = o.get(key)
            if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
                raise SceneError(f"objects[{i}] ({name}): '{key}' must be {n} finite numbers")
            return [float(x) for x in v]

        def num(key, lo, hi, default=None):
            v = o.get(key, default)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi):
                raise SceneError(f"objects[{i}] ({name}): '{key}' must be a number in [{lo}, {hi}]")
            return float(v)

        cls = o.get("class")
        if cls is not None and not isinstance(cls, str):
            raise SceneError(f"objects[{i}] ({name}): 'class' must be a string or null")
        n = {"name": name, "kind": kind, "class": cls or "", "pos": vec("pos", 3),
             "yaw": num("yaw", -100.0, 100.0, 0.0), "rgb": vec("rgb", 3)}
        if any(not 0 <= c <= 1 for c in n["rgb"]):
            raise SceneError(f"objects[{i}] ({name}): 'rgb' must be floats in 0..1")
        if kind == "cube":
            he = vec("half_extents", 3)
            if any(not 0.005 <= h <= 0.1 for h in he):
                raise SceneError(f"objects[{i}] ({name}): half_extents must be 0.005..0.1 m")
            n["half_extents"] = he
            n["mass"] = num("mass", 0.001, 5.0, 0.06)
        else:
            n["radius"] = num("radius", 0.01, 0.2)
            n["half_height"] = num("half_height", 0.001, 0.05)
            n["mass"] = num("mass", 0.001, 5.0, 0.1)
        x, y, z = n["pos"]
        if not (-0.3 <= x <= 1.0 and -0.75 <= y <= 0.75 and -0.01 <= z <= 0.6):
            raise SceneError(f"objects[{i}] ({name}): pos {n['pos']} is off the table")
        out.append(n)
    if counts["cube"] > S.MAX_CUBES or counts["plate"] > S.MAX_PLATES:
        raise SceneError(f"too many objects: {counts['cube']} cubes and {counts['plate']} plates "
                         f"(at most {S.MAX_CUBES} cubes and {S.MAX_PLATES} plates)")
    target = req.get("target")
    if target is not None and target not in names:
        raise SceneError(f"target {target!r} is not one of the objects")
    for key in ("lift_height_m", "displace_tol_m"):
        v = req.get(key, 0.05)
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < 1):
            raise SceneError(f"'{key}' must be a number in (0, 1) m")
    return out
