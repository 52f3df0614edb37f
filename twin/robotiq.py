"""Robotiq 2F-140 on Modbus RTU over TCP: the frame codec, the gripper's register model
(stepped by the physics loop with the fingers' real state) and the TCP responder.

Registers as crates/docir-robot/src/modbus.rs lays them out:

* output (FC 16 from 0x03E8, 3 registers = 6 bytes): ``[action, 0, 0, rPR, rSP, rFR]``,
  action = rACT bit 0 | rGTO bit 3 | rATR bit 4 | rARD bit 5;
* input (FC 4, or FC 3, from 0x07D0, up to 3 registers): ``[status, 0, fault, gPR, gPO, gCU]``,
  status = gACT bit 0 | gGTO bit 3 | gSTA bits 4-5 | gOBJ bits 6-7.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time

log = logging.getLogger("twin.robotiq")

SLAVE = 9
ACTION_REG = 0x03E8
STATUS_REG = 0x07D0
FC_READ_HOLDING = 0x03
FC_READ_INPUT = 0x04
FC_WRITE_MULTIPLE = 0x10

EX_ILLEGAL_FUNCTION = 1
EX_ILLEGAL_ADDRESS = 2
EX_ILLEGAL_VALUE = 3

FLT_ACTION_DELAYED = 0x05
FLT_NOT_ACTIVATED = 0x07
FLT_AUTO_RELEASE = 0x0B
FLT_AUTO_RELEASE_DONE = 0x0F


def crc16(data: bytes) -> int:
    """CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF); low byte first on the wire."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(body: bytes) -> bytes:
    c = crc16(body)
    return bytes(body) + bytes((c & 0xFF, c >> 8))


def crc_ok(frame: bytes) -> bool:
    return len(frame) >= 4 and crc16(frame[:-2]) == frame[-2] | (frame[-1] << 8)


def exception(slave: int, fc: int, code: int) -> bytes:
    return with_crc(bytes((slave, fc | 0x80, code)))


class Registers:
    """The gripper's controller: command registers, activation, motion, object detection.

    The physics loop calls :meth:`step` every physics step with the fingers' measured
    opening (m), opening speed (m/s) and the servo's force (N); it returns the servo target
    opening and force limit to apply. :meth:`write` and :meth:`status` are what the Modbus
    server calls. All under one lock (the physics side holds it for microseconds).
    """

    def __init__(self, cfg: dict, stroke: float = 0.140):
        g = cfg["gripper"]
        self.stroke = stroke
        self.fmin, self.fmax = g["force_min_n"], g["force_max_n"]
        self.vmin, self.vmax = g["speed_min_mps"], g["speed_max_mps"]
        self.activation_s = g["activation_s"]
        self.stall_speed = g["stall_speed_mps"]
        self.tol = g["position_tolerance"] / 255.0 * stroke
        self.kp = g["finger_kp"]
        self.lock = threading.Lock()
        # Command registers.
        self.r_act = self.r_gto = self.r_atr = self.r_ard = False
        self.r_pr = self.r_sp = self.r_fr = 0
        # Controller state.
        self.sta = 0  # gSTA
        self.activation_left = 0.0
        self.fault = 0
        self.obj = 0
        self.ctrl = stroke  # servo target opening (ramped), m
        self.opening = stroke
        self.force = 0.0
        self.stall_time = 0.0
        self.writes = 0

    # ---- mapping -----------------------------------------------------------------------
    def opening_of(self, pos: int) -> float:
        return self.stroke * (1.0 - pos / 255.0)

    def pos_of(self, opening: float) -> int:
        return int(round(min(max(255.0 * (1.0 - opening / self.stroke), 0), 255)))

    def speed_of(self, sp: int) -> float:
        return self.vmin + (self.vmax - self.vmin) * sp / 255.0

    def force_of(self, fr: int) -> float:
        return self.fmin + (self.fmax - self.fmin) * fr / 255.0

    # ---- Modbus side ---------------------------------------------------------------------
    def write(self, regs: bytes) -> None:
        """A write of the 6 command bytes (or a prefix of them)."""
        with self.lock:
            self.writes += 1
            act = bool(regs[0] & 0x01)
            if act and not self.r_act:
                self.sta = 1
                self.activation_left = self.activation_s
                self.fault = 0
            if not act:
                self.sta = 0
                self.fault = 0
                self.obj = 0
            self.r_act = act
            self.r_gto = bool(regs[0] & 0x08)
            self.r_atr = bool(regs[0] & 0x10)
            self.r_ard = bool(regs[0] & 0x20)
            if len(regs) >= 4:
                self.r_pr = regs[3]
            if len(regs) >= 5:
                self.r_sp = regs[4]
            if len(regs) >= 6:
                self.r_fr = regs[5]
            if self.r_gto and not self.r_act:
                self.fault = FLT_NOT_ACTIVATED
            elif self.r_gto and self.sta == 1:
                self.fault = FLT_ACTION_DELAYED
            elif self.fault in (FLT_NOT_ACTIVATED, FLT_ACTION_DELAYED):
                self.fault = 0
            self.stall_time = 0.0

    def command_bytes(self) -> bytes:
        a = self.r_act | (self.r_gto << 3) | (self.r_atr << 4) | (self.r_ard << 5)
        return bytes((a, 0, 0, self.r_pr, self.r_sp, self.r_fr))

    def status_bytes(self) -> bytes:
        with self.lock:
            gto = self.r_gto and self.r_act
            s = int(self.r_act) | (int(gto) << 3) | (self.sta << 4) | ((self.obj if gto else 0) << 6)
            cu = min(255, int(round(abs(self.force) / self.fmax * 60.0)) + (4 if self.obj == 0 and gto else 0))
            return bytes((s, 0, self.fault & 0x0F, self.r_pr, self.pos_of(self.opening), cu))

    # ---- physics side --------------------------------------------------------------------
    def step(self, dt: float, opening: float, speed: float, force: float):
        """One physics step: returns ``(servo target opening m, force limit N)``."""
        with self.lock:
            self.opening, self.force = opening, force
            if not self.r_act:
                # Reset: the motor holds where it is, at the lowest force.
                self.ctrl = opening if abs(self.ctrl - opening) > 0.01 else self.ctrl
                return self.ctrl, self.fmin
            if self.sta == 1:
                # Activation: the fingers run open (the real one sweeps its stroke to
                # calibrate); complete after activation_s.
                self.ctrl = min(self.stroke, self.ctrl + self.vmax * dt)
                self.activation_left -= dt
                if self.activation_left <= 0:
                    self.sta = 3
                    if self.fault == FLT_ACTION_DELAYED:
                        self.fault = 0
                return self.ctrl, self.fmax
            if self.r_atr:
                # Automatic release: slow motion to the release side, then a fault.
                goal = self.stroke if self.r_ard else 0.0
                if self.fault != FLT_AUTO_RELEASE_DONE:
                    self.fault = FLT_AUTO_RELEASE
                step = self.vmin * dt
                self.ctrl += max(-step, min(step, goal - self.ctrl))
                if abs(opening - goal) <= self.tol or abs(self.ctrl - goal) < 1e-9 and abs(speed) < self.stall_speed:
                    self.fault = FLT_AUTO_RELEASE_DONE
                return self.ctrl, self.fmin
            force_limit = self.force_of(self.r_fr)
            if not self.r_gto:
                self.obj = 0
                return self.ctrl, force_limit
            target = self.opening_of(self.r_pr)
            step = self.speed_of(self.r_sp) * dt
            self.ctrl += max(-step, min(step, target - self.ctrl))
            # Object detection: the servo pushes (error well past what its force limit
            # allows at rest) and the fingers do not move.
            err = self.ctrl - opening
            pushing = abs(err) > max(0.003, 1.2 * force_limit / self.kp)
            if abs(speed) < self.stall_speed and pushing:
                self.stall_time += dt
            else:
                self.stall_time = 0.0
            if abs(opening - target) <= self.tol and abs(self.ctrl - target) < 1e-9:
                self.obj = 3
            elif self.stall_time >= 0.03:
                self.obj = 2 if err < 0 else 1
            else:
                self.obj = 0
            return self.ctrl, force_limit

    # ---- RTU request handling ------------------------------------------------------------
    def respond(self, req: bytes, slave: int = SLAVE):
        """The response frame to one request, or ``None`` (no answer: bad CRC, another slave)."""
        if len(req) < 4 or not crc_ok(req):
            return None
        if req[0] != slave:
            return None
        fc = req[1]
        if fc == FC_WRITE_MULTIPLE:
            if len(req) < 9:
                return exception(slave, fc, EX_ILLEGAL_VALUE)
            addr = int.from_bytes(req[2:4], "big")
            count = int.from_bytes(req[4:6], "big")
            nbytes = req[6]
            if count < 1 or count > 123 or nbytes != 2 * count or len(req) != 9 + nbytes:
                return exception(slave, fc, EX_ILLEGAL_VALUE)
            if addr != ACTION_REG or count > 3:
                return exception(slave, fc, EX_ILLEGAL_ADDRESS)
            self.write(req[7:7 + nbytes])
            return with_crc(req[:6])
        if fc in (FC_READ_INPUT, FC_READ_HOLDING):
            if len(req) != 8:
                return exception(slave, fc, EX_ILLEGAL_VALUE)
            addr = int.from_bytes(req[2:4], "big")
            count = int.from_bytes(req[4:6], "big")
            if count < 1 or count > 125:
                return exception(slave, fc, EX_ILLEGAL_VALUE)
            if addr == STATUS_REG and count <= 3:
                data = self.status_bytes()[: 2 * count]
            elif fc == FC_READ_HOLDING and addr == ACTION_REG and count <= 3:
                with self.lock:
                    data = self.command_bytes()[: 2 * count]
            else:
                return exception(slave, fc, EX_ILLEGAL_ADDRESS)
            return with_crc(bytes((slave, fc, len(data))) + data)
        return exception(slave, fc, EX_ILLEGAL_FUNCTION)

    def snapshot(self) -> dict:
        with self.lock:
            return {
                "rACT": int(self.r_act), "rGTO": int(self.r_gto), "rATR": int(self.r_atr),
                "rPR": self.r_pr, "rSP": self.r_sp, "rFR": self.r_fr, "gSTA": self.sta,
                "gOBJ": self.obj, "gFLT": self.fault, "gPO": self.pos_of(self.opening),
                "opening_m": self.opening, "servo_target_m": self.ctrl, "force_n": self.force,
                "writes": self.writes,
            }


def _recv_exact(sock, n, buf: bytearray, deadline: float) -> bool:
    while len(buf) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        r, _, _ = select.select([sock], [], [], left)
        if not r:
            return False
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf.extend(chunk)
    return True


def read_frame(sock, idle_timeout=None):
    """One RTU request from a TCP stream (framed by function code; an unknown function is
    what arrives within a 20 ms inter-frame gap). ``None`` on EOF; ``b""`` on idle timeout
    or an incomplete frame (its bytes are dropped, as an RTU slave drops a broken frame)."""
    buf = bytearray()
    try:
        r, _, _ = select.select([sock], [], [], idle_timeout)
        if not r:
            return b""
        first = sock.recv(1)
        if not first:
            return None
        buf.extend(first)
        deadline = time.monotonic() + 0.1
        if not _recv_exact(sock, 2, buf, deadline):
            return b""
        fc = buf[1]
        if fc == FC_WRITE_MULTIPLE:
            if not _recv_exact(sock, 7, buf, deadline):
                return b""
            _recv_exact(sock, 9 + buf[6], buf, deadline)
        elif fc in (FC_READ_INPUT, FC_READ_HOLDING):
            _recv_exact(sock, 8, buf, deadline)
        else:
            while True:
                r, _, _ = select.select([sock], [], [], 0.02)
                if not r:
                    break
                chunk = sock.recv(256)
                if not chunk:
                    break
                buf.extend(chunk)
        return bytes(buf)
    except (ConnectionError, OSError):
        return None


class ModbusServer:
    """Serves :class:`Registers` on 127.0.0.1:port, one thread per connection."""

    def __init__(self, regs: Registers, host: str = "127.0.0.1", port: int = 63352,
                 slave: int = SLAVE):
        self.regs, self.slave = regs, slave
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(4)
        self.port = self.sock.getsockname()[1]
        self.running = True
        self.conns = set()
        self.thread = threading.Thread(target=self._accept, name="modbus-accept", daemon=True)
        self.thread.start()

    def _accept(self):
        while self.running:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                break
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.conns.add(conn)
            threading.Thread(target=self._serve, args=(conn,), name="modbus-conn",
                             daemon=True).start()

    def _serve(self, conn):
        try:
            while self.running:
                req = read_frame(conn, idle_timeout=0.5)
                if req is None:
                    break
                if not req:
                    continue
                resp = self.regs.respond(req, self.slave)
                if resp is not None:
                    conn.sendall(resp)
        except OSError:
            pass
        finally:
            self.conns.discard(conn)
            conn.close()

    def close(self):
        self.running = False
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        for c in list(self.conns):
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self.thread.join(timeout=2)
