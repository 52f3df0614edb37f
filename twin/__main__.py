"""``python -m twin``: runs the MuJoCo twin of the rig until SIGTERM/SIGINT.

    python -m twin --config twin/lab.toml --http-port 8780 --camera-port 8781 \\
        --modbus-port 63352 [--fci-host 127.0.0.1] [--fci-port 1337]

Logs go to stderr; stdout carries one line, ``twin: ready ...``, once every server listens
(scripts/twin-run.sh waits for it). A port of 0 picks a free one (the ready line names it).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import threading

#: GIL switch interval of the twin's process (s).
SWITCH_INTERVAL_S = 0.0002
#: The offscreen GL backends tried, in order, when MUJOCO_GL is not set.
GL_BACKENDS = ("egl", "osmesa")

_PROBE = """
import os, sys
try:
    import mujoco
    ctx = mujoco.GLContext(16, 16)
    ctx.make_current()
    ctx.free()
except Exception as e:
    print(f"{type(e).__name__}: {e}", file=sys.stderr, flush=True)
    os._exit(1)
"""


def choose_gl() -> str:
    """Sets MUJOCO_GL / PYOPENGL_PLATFORM before MuJoCo is imported: the caller's choice if
    MUJOCO_GL is set, otherwise the first backend in GL_BACKENDS that can make a context
    (probed in a child process: a failed EGL start can leave a process unable to use
    another backend)."""
    want = os.environ.get("MUJOCO_GL")
    if want:
        if want in GL_BACKENDS:
            os.environ.setdefault("PYOPENGL_PLATFORM", want)
        return want
    for backend in GL_BACKENDS:
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        try:
            r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                               timeout=30)
        except subprocess.TimeoutExpired:
            continue
        if r.returncode == 0:
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend
            return backend
        logging.getLogger("twin").warning("offscreen GL backend %s does not work: %s", backend,
                                          r.stderr.decode(errors="replace").strip()[:300])
    raise SystemExit("twin: no offscreen GL backend works (tried "
                     f"{', '.join(GL_BACKENDS)}); run scripts/twin-setup.sh")


class _DropMessages(logging.Filter):
    def __init__(self, *prefixes):
        super().__init__()
        self.prefixes = prefixes

    def filter(self, record):
        return not str(record.msg).startswith(self.prefixes)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m twin", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="lab TOML (default: built-in defaults)")
    ap.add_argument("--http-port", type=int, default=8780, help="control server port")
    ap.add_argument("--camera-port", type=int, default=8781, help="camera server port")
    ap.add_argument("--modbus-port", type=int, default=63352, help="Robotiq Modbus RTU/TCP port")
    ap.add_argument("--fci-host", default="127.0.0.1", help="address the FCI server binds")
    ap.add_argument("--fci-port", type=int, default=None,
                    help="FCI command port (default: franka-sim's, 1337)")
    ap.add_argument("--host", default="127.0.0.1",
                    help="address the HTTP and Modbus servers bind")
    ap.add_argument("--log-level", default=os.environ.get("TWIN_LOG", "INFO"))
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # franka-sim's accept loop wakes once a second and says so at INFO each time.
    quiet = _DropMessages("Server ready for new client connection", "Robot state initialized")
    for name in ("franka_sim.franka_sim_server", "franka_sim.robot_state"):
        logging.getLogger(name).addFilter(quiet)
    backend = choose_gl()
    # The 1 kHz physics thread shares the GIL with rendering and the servers: a short
    # switch interval bounds how long it waits for it (the default, 5 ms, is five steps).
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # llvmpipe rasterises the small views in the render thread itself: helper threads cost
    # more in hand-offs than they save, and take CPU from the physics.
    os.environ.setdefault("LP_NUM_THREADS", "0")

    from . import config

    try:
        cfg = config.load(args.config)
    except (config.ConfigError, OSError) as e:
        print(f"twin: config {args.config}: {e}", file=sys.stderr)
        return 2

    from franka_sim.franka_protocol import COMMAND_PORT

    from .server import Twin

    stop = threading.Event()

    def on_signal(signum, _frame):
        logging.getLogger("twin").info("signal %d: shutting down", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    twin = Twin(cfg, args.http_port, args.camera_port, args.modbus_port, fci_host=args.fci_host,
                fci_port=COMMAND_PORT if args.fci_port is None else args.fci_port,
                host=args.host)
    try:
        twin.start()
    except Exception as e:
        logging.getLogger("twin").error("twin did not start: %s", e)
        twin.stop()
        return 1
    logging.getLogger("twin").info("offscreen GL: %s", backend)
    print(twin.ready_line(), flush=True)
    while not stop.wait(0.2):
        if twin.error is not None or not twin.physics.is_alive():
            logging.getLogger("twin").error("the physics loop ended: %s", twin.error)
            twin.stop()
            return 1
    twin.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
