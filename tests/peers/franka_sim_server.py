#!/usr/bin/env python3
"""franka-sim (FR3 FCI server on MuJoCo) on one loopback address, for `tests/franka_sim.rs`.

    python tests/peers/franka_sim_server.py --host 127.0.0.N --mjcf .venv-peers/fr3.xml \
        [--reported-offset DX DY DZ]

franka-sim's CLI always binds every interface; this binds `--host` only (libfranka's port is
fixed at 1337, so parallel tests each get their own 127.0.0.N). No gripper, headless,
communication constraints and motion limits enforced (a lost-cycle run or a limit violation
aborts the motion, as on the robot).

Prints `READY host:port` on stdout (flushed) once the listener is bound and the physics is
initialised, logs franka-sim's INFO log to stderr (with millisecond timestamps) and exits
cleanly (server stopped, exit status 0) on SIGTERM or SIGINT.

`--reported-offset DX DY DZ` (m) simulates a robot whose reported `O_T_EE` is not the frame
franka-rs's model computes: franka-sim reports `link7 · F_T_EE` where the model (from the
served URDF) has `link8 · F_T_EE = link7 · T_z(0.107) · F_T_EE`; with the option it reports
`link7 · T(DX, DY, DZ) · F_T_EE`, i.e. the reported frame is shifted by that much more, in the
flange frame (the gap to the model frame becomes |(DX, DY, DZ − 0.107)|). The Jacobian and
measured EE velocity the simulator uses follow the same frame.
"""

import argparse
import logging
import signal
import sys

import numpy as np
from franka_sim.franka_sim_server import FrankaSimServer
from franka_sim.mujoco_franka_sim import MujocoFrankaSim

PORT = 1337
READY_LOG = "Server ready for new client connection"


class OffsetSim(MujocoFrankaSim):
    """Reports `O_T_EE = link7 · extra · F_T_EE` instead of `link7 · F_T_EE`."""

    def __init__(self, extra, **kw):
        super().__init__(**kw)
        self._extra = np.asarray(extra, dtype=float)
        self._f_t_ee = self._extra.copy()

    def update_ee_transform(self, f_t_ee):
        super().update_ee_transform(f_t_ee)
        self._f_t_ee = self._extra @ self._f_t_ee


class ReadyOnce(logging.Handler):
    """Prints READY the first time the accept loop says it waits for a client."""

    def __init__(self, address: str):
        super().__init__(level=logging.INFO)
        self.address = address
        self.done = False

    def emit(self, record):
        if not self.done and record.getMessage().startswith(READY_LOG):
            self.done = True
            sys.stdout.write(f"READY {self.address}\n")
            sys.stdout.flush()


class Terminate(BaseException):
    """SIGTERM/SIGINT; a BaseException, so franka-sim's `except Exception` lets it through."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", required=True, help="loopback address to bind, e.g. 127.0.0.5")
    ap.add_argument("--mjcf", required=True, help="MJCF of the arm (scripts/franka_sim_mjcf.py)")
    ap.add_argument(
        "--reported-offset",
        nargs=3,
        type=float,
        metavar=("DX", "DY", "DZ"),
        help="shift the reported O_T_EE by this much (m, flange frame)",
    )
    args = ap.parse_args()

    logging.basicConfig(
        level=logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    logging.getLogger().addHandler(ReadyOnce(f"{args.host}:{PORT}"))

    def on_signal(signum, _frame):
        raise Terminate(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    sim_args = dict(enable_vis=False, model_path=args.mjcf, enable_hand=False)
    if args.reported_offset is not None:
        extra = np.eye(4)
        extra[:3, 3] = args.reported_offset
        sim = OffsetSim(extra, **sim_args)
        logging.info("reported O_T_EE shifted by %s m (flange frame)", args.reported_offset)
    else:
        sim = MujocoFrankaSim(**sim_args)
    server = FrankaSimServer(
        host=args.host,
        port=PORT,
        physics_sim=sim,
        enable_gripper=False,
        enforce_comm_constraints=True,
        enforce_motion_limits=True,
    )
    try:
        server.start()  # blocks: the physics loop runs in this thread
    except Terminate as why:
        logging.info("launcher: %s, stopping", why)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        server.stop()
    logging.info("launcher: stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
