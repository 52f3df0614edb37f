"""The twin as one process: franka-sim's FCI server driving :class:`TwinSim` (its physics
loop in a thread of its own), the Robotiq Modbus responder, the render thread, the control
HTTP server (scene, judge, faults) and the camera HTTP server.

The camera server can be killed and brought back (``POST /fault``) while everything else
runs, as a camera that drops off the network would; a frozen camera keeps answering with
its last frame, capture time and counter unchanged, so its age grows.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

from franka_sim.franka_protocol import COMMAND_PORT
from franka_sim.franka_sim_server import FrankaSimServer

from .render import VIEWS, FrameStore, RenderThread
from .robotiq import SLAVE, ModbusServer
from .sim import SceneError, TwinSim

log = logging.getLogger("twin.server")

#: Longest wait of ``?after=SEQ`` for a newer frame.
AFTER_WAIT_S = 0.5
#: Largest request body the control server reads.
MAX_BODY = 1 << 20
#: How often the servers' accept loops look at their shutdown flag.
POLL_S = 0.1


class TrackingHTTPServer(ThreadingHTTPServer):
    """A threaded HTTP server that knows its open connections, so that closing it closes
    them too (clients see their connections reset, then connection refused)."""

    daemon_threads = True
    block_on_close = False
    allow_reuse_address = True

    def __init__(self, addr, handler, twin):
        self.twin = twin
        self.conns = set()
        self.conns_lock = threading.Lock()
        self.closing = False
        super().__init__(addr, handler)

    def process_request(self, request, client_address):
        with self.conns_lock:
            self.conns.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request):
        with self.conns_lock:
            self.conns.discard(request)
        super().shutdown_request(request)

    def close_all(self):
        """Stops accepting, closes the listening socket and every open connection."""
        self.closing = True
        self.shutdown()
        self.server_close()
        with self.conns_lock:
            conns = list(self.conns)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "docir-twin/1"
    # Keep-alive clients (ureq pools connections) would otherwise wait out Nagle's algorithm
    # against their delayed ACK: the headers and the body go in two writes, ~44 ms a request.
    disable_nagle_algorithm = True

    def log_message(self, fmt, *args):
        log.debug("%s %s", self.address_string(), fmt % args)

    def log_error(self, fmt, *args):
        log.info("%s %s", self.address_string(), fmt % args)

    def send_body(self, status, body: bytes, ctype: str, headers=None):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (headers or {}).items():
            self.send_header(k, str(v))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def send_json(self, status, obj):
        self.send_body(status, json.dumps(obj).encode() + b"\n", "application/json")

    def send_text(self, status, text):
        self.send_body(status, text.encode() + b"\n", "text/plain; charset=utf-8")


class ControlHandler(_Handler):
    """``GET /health``, ``POST /scene``, ``GET /judge``, ``GET /poses``, ``POST /fault``."""

    def do_GET(self):
        twin = self.server.twin
        path = urlsplit(self.path).path
        if path == "/health":
            self.send_json(200, twin.health())
        elif path == "/judge":
            self.send_json(200, twin.sim.judge())
        elif path == "/poses":
            self.send_json(200, {"objects": twin.sim.object_poses(),
                                 "scene_version": twin.sim.scene_version})
        else:
            self.send_json(404, {"error": f"no such path {path!r} (GET /health, /judge, /poses; "
                                          "POST /scene, /fault)"})

    def _body(self):
        n = int(self.headers.get("Content-Length") or 0)
        if n > MAX_BODY:
            raise ValueError(f"body too large ({n} bytes)")
        raw = self.rfile.read(n) if n else b""
        try:
            return json.loads(raw or b"null")
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"body is not JSON: {e}") from e

    def do_POST(self):
        twin = self.server.twin
        path = urlsplit(self.path).path
        if path not in ("/scene", "/fault"):
            self.send_json(404, {"error": f"no such path {path!r} (POST /scene, /fault)"})
            return
        try:
            body = self._body()
        except ValueError as e:
            self.send_json(400, {"error": str(e)})
            return
        if path == "/scene":
            try:
                result = twin.sim.submit_scene(body)
            except SceneError as e:
                self.send_json(400, {"error": str(e)})
            except TimeoutError as e:
                self.send_json(503, {"error": str(e)})
            else:
                log.info("scene laid out: seed %s, target %s, %d objects", body.get("seed"),
                         body.get("target"), result["objects"])
                self.send_json(200, result)
        else:
            try:
                self.send_json(200, twin.fault(body))
            except ValueError as e:
                self.send_json(400, {"error": str(e)})


class CameraHandler(_Handler):
    """``GET /camera/{view}/snapshot.jpg|snapshot.png|seg.png|stream.mjpg``."""

    KINDS = {"snapshot.jpg": ("jpg", "image/jpeg"), "snapshot.png": ("png", "image/png"),
             "seg.png": ("seg", "image/png")}

    def do_GET(self):
        twin = self.server.twin
        url = urlsplit(self.path)
        parts = url.path.strip("/").split("/")
        if len(parts) != 3 or parts[0] != "camera":
            self.send_text(404, f"no such path {url.path!r}: /camera/{{{'|'.join(VIEWS)}}}/"
                                "{snapshot.jpg|snapshot.png|seg.png|stream.mjpg}")
            return
        _, view, name = parts
        if view not in VIEWS:
            self.send_text(404, f"no camera view {view!r} (views: {', '.join(VIEWS)})")
            return
        if name == "stream.mjpg":
            self._stream(view)
            return
        if name not in self.KINDS:
            self.send_text(404, f"no such image {name!r} (snapshot.jpg, snapshot.png, "
                                "seg.png, stream.mjpg)")
            return
        kind, ctype = self.KINDS[name]
        if kind == "seg" and not twin.cfg["render"]["segmentation"]:
            self.send_text(404, "segmentation is off (render.segmentation = false)")
            return
        after = parse_qs(url.query).get("after")
        seq = None
        if after:
            try:
                seq = int(after[0])
            except ValueError:
                self.send_text(400, f"after={after[0]!r} is not an integer")
                return
        if kind == "seg":
            # Segmentation is rendered while it is read: the first read waits a frame.
            twin.store.want_seg()
            frame = twin.store.wait_newer(view, -1 if seq is None else seq,
                                          AFTER_WAIT_S + twin.render.period, need_seg=True)
        elif seq is not None:
            frame = twin.store.wait_newer(view, seq, AFTER_WAIT_S)
        else:
            frame = twin.store.latest(view)
        if frame is None:
            self.send_text(503, "no frame rendered yet")
            return
        if kind == "seg" and frame.seg is None:
            self.send_text(503, "no segmentation of the current frame (frames frozen?)")
            return
        self.send_body(200, frame.encoded(kind), ctype, {
            "X-Capture-Time-Us": frame.time_us, "X-Frame-Seq": frame.seq})

    def _stream(self, view):
        twin = self.server.twin
        self.close_connection = True
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        seq = -1
        try:
            while not self.server.closing:
                frame = twin.store.wait_newer(view, seq, AFTER_WAIT_S)
                if frame is None or frame.seq <= seq:
                    continue
                seq = frame.seq
                data = frame.encoded("jpg")
                self.wfile.write(
                    b"--frame\r\nContent-Type: image/jpeg\r\n"
                    + f"Content-Length: {len(data)}\r\nX-Capture-Time-Us: {frame.time_us}\r\n"
                      f"X-Frame-Seq: {frame.seq}\r\n\r\n".encode()
                    + data + b"\r\n")
                self.wfile.flush()
        except OSError:
            pass


class Twin:
    """All the twin's servers around one :class:`TwinSim`."""

    def __init__(self, cfg: dict, http_port: int, camera_port: int, modbus_port: int,
                 fci_host: str = "127.0.0.1", fci_port: int = COMMAND_PORT,
                 host: str = "127.0.0.1"):
        self.cfg = cfg
        self.host = host
        self.ports = {"http": http_port, "camera": camera_port, "modbus": modbus_port,
                      "fci": fci_port}
        self.fci_host = fci_host
        self.sim = TwinSim(cfg)
        self.store = FrameStore()
        self.fci = None
        self.physics = None
        self.render = None
        self.modbus = None
        self.control = None
        self.camera = None
        self.camera_lock = threading.Lock()
        self.threads = []
        self.error = None

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self, timeout: float = 30.0) -> None:
        """Starts everything; returns once every server listens (raises otherwise)."""
        t0 = time.monotonic()
        self.fci = FrankaSimServer(host=self.fci_host, port=self.ports["fci"],
                                   physics_sim=self.sim, enable_gripper=False)
        self.physics = threading.Thread(target=self._run_physics, name="twin-physics",
                                        daemon=True)
        self.physics.start()
        while not (self.sim.running and self.sim.ready.is_set()):
            if self.error is not None or not self.physics.is_alive():
                raise RuntimeError(f"the FCI server / physics did not start: {self.error}")
            if time.monotonic() - t0 > timeout:
                raise TimeoutError("the physics loop did not start in time")
            time.sleep(0.01)
        listener = self.fci.server_socket
        if listener is not None:
            self.ports["fci"] = listener.getsockname()[1]
        self.modbus = ModbusServer(self.sim.gripper, self.host, self.ports["modbus"], SLAVE)
        self.ports["modbus"] = self.modbus.port
        self.render = RenderThread(self.sim, self.cfg, self.store)
        self.render.start()
        if not self.render.started_ok.wait(max(1.0, timeout - (time.monotonic() - t0))):
            raise TimeoutError("the render thread did not render its first frame in time")
        if self.render.error is not None:
            raise RuntimeError(f"rendering failed: {self.render.error}")
        self.control = self._serve(self.ports["http"], ControlHandler, "twin-control")
        self.ports["http"] = self.control.server_address[1]
        self.start_camera()
        # Timing statistics from here on describe serving, not start-up.
        self.sim.periods.clear()
        log.info("twin started in %.2f s", time.monotonic() - t0)

    def _run_physics(self):
        try:
            self.fci.start()
        except Exception as e:  # reported by start() and by /health
            self.error = e
            log.exception("FCI server / physics loop failed")

    def _serve(self, port, handler, name):
        srv = TrackingHTTPServer((self.host, port), handler, self)
        t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": POLL_S},
                             name=name, daemon=True)
        t.start()
        self.threads.append(t)
        return srv

    def start_camera(self) -> None:
        with self.camera_lock:
            if self.camera is None:
                self.camera = self._serve(self.ports["camera"], CameraHandler, "twin-camera")
                self.ports["camera"] = self.camera.server_address[1]

    def kill_camera(self) -> None:
        with self.camera_lock:
            srv, self.camera = self.camera, None
        if srv is not None:
            srv.close_all()

    def fault(self, body) -> dict:
        if not isinstance(body, dict) or not body:
            raise ValueError('body must be a JSON object: {"camera_server": "kill"|"restart"} '
                             'and/or {"freeze_frames_ms": N}')
        unknown = set(body) - {"camera_server", "freeze_frames_ms"}
        if unknown:
            raise ValueError(f"unknown fault(s) {sorted(unknown)} (camera_server, freeze_frames_ms)")
        action = body.get("camera_server")
        if action not in (None, "kill", "restart"):
            raise ValueError(f"camera_server: {action!r} is not 'kill' or 'restart'")
        ms = body.get("freeze_frames_ms")
        if ms is not None and (isinstance(ms, bool) or not isinstance(ms, (int, float))
                               or not 0 <= ms <= 600_000):
            raise ValueError("freeze_frames_ms must be a number of ms in 0..600000")
        if action == "kill":
            self.kill_camera()
            log.info("fault: camera server killed")
        elif action == "restart":
            self.start_camera()
            log.info("fault: camera server (re)started on port %d", self.ports["camera"])
        if ms is not None:
            self.store.freeze(ms)
            log.info("fault: camera frames frozen for %s ms", ms)
        return {"ok": True, "camera_server": "up" if self.camera is not None else "down",
                "frozen_ms_left": self.store.frozen_ms_left()}

    def health(self) -> dict:
        out = {"ok": self.error is None and self.render is not None and self.render.error is None,
               "timing": self.sim.timing(), "render": self.render.stats() if self.render else {},
               "gripper": self.sim.gripper.snapshot(), "scene_version": self.sim.scene_version,
               "camera_server": "up" if self.camera is not None else "down",
               "frozen_ms_left": self.store.frozen_ms_left(),
               "fci_client": self.fci is not None and self.fci.client_socket is not None,
               "gl": os.environ.get("MUJOCO_GL", "")}
        if self.error is not None:
            out["error"] = str(self.error)
        if self.render is not None and self.render.error is not None:
            out["error"] = f"render: {self.render.error}"
        return out

    def ready_line(self) -> str:
        p = self.ports
        return (f"twin: ready fci={self.fci_host}:{p['fci']} http={p['http']} "
                f"camera={p['camera']} modbus={p['modbus']}")

    def stop(self) -> None:
        """Stops every server and the physics loop (each step bounded)."""
        t0 = time.monotonic()
        self.kill_camera()
        if self.control is not None:
            self.control.close_all()
            self.control = None
        if self.modbus is not None:
            self.modbus.close()
            self.modbus = None
        if self.render is not None:
            self.render.stop()
        if self.fci is not None:
            self.fci.stop()
        if self.physics is not None:
            self.physics.join(timeout=2.0)
        for t in self.threads:
            t.join(timeout=0.5)
        log.info("twin stopped in %.2f s", time.monotonic() - t0)
