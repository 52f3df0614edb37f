"""The Robotiq 2F Modbus RTU codec and register model, against the frames the Rust driver
(crates/docir-robot/src/modbus.rs) sends and expects."""

import pytest

from twin import robotiq as R

#: modbus.rs's doc example: an all-zero write of the three command registers of slave 9.
RUST_WRITE_ZERO = bytes([0x09, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x06, 0, 0, 0, 0, 0, 0, 0x73, 0x30])


def write_frame(action, pos=0, speed=0, force=0, slave=R.SLAVE):
    return R.with_crc(bytes([slave, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x06,
                             action, 0, 0, pos, speed, force]))


def read_frame(fc=0x04, addr=0x07D0, count=3, slave=R.SLAVE):
    return R.with_crc(bytes([slave, fc, addr >> 8, addr & 0xFF, 0, count]))


def status(regs, fc=0x04):
    resp = regs.respond(read_frame(fc))
    assert R.crc_ok(resp) and resp[:3] == bytes([R.SLAVE, fc, 6])
    b = resp[3:9]
    return {"gACT": b[0] & 1, "gGTO": (b[0] >> 3) & 1, "gSTA": (b[0] >> 4) & 3,
            "gOBJ": (b[0] >> 6) & 3, "gFLT": b[2] & 0x0F, "gPR": b[3], "gPO": b[4], "gCU": b[5]}


class Plant:
    """Stand-in fingers: the opening follows the servo target at up to 0.2 m/s and stops at
    an object ``width`` wide, if any."""

    def __init__(self, regs, width=None, opening=0.14):
        self.regs, self.width, self.opening = regs, width, opening

    def run(self, seconds, dt=0.001):
        target, flim = self.regs.ctrl, self.regs.fmin
        for _ in range(int(round(seconds / dt))):
            step = max(-0.2 * dt, min(0.2 * dt, target - self.opening))
            new = self.opening + step
            if self.width is not None and new < self.width:
                new = self.width
            speed = (new - self.opening) / dt
            self.opening = new
            force = max(-flim, min(flim, self.regs.kp * (target - self.opening)))
            target, flim = self.regs.step(dt, self.opening, speed, force)


@pytest.fixture
def regs(cfg):
    return R.Registers(cfg)


def test_crc_matches_the_rust_codec():
    assert R.with_crc(RUST_WRITE_ZERO[:-2]) == RUST_WRITE_ZERO
    assert R.crc16(b"123456789") == 0x4B37  # CRC-16/MODBUS check value
    assert R.crc_ok(RUST_WRITE_ZERO)
    assert not R.crc_ok(RUST_WRITE_ZERO[:-1] + b"\x00")


def test_write_is_echoed(regs):
    req = write_frame(0x01)
    assert regs.respond(req) == R.with_crc(req[:6])


def test_bad_crc_and_other_slaves_get_no_answer(regs):
    req = bytearray(write_frame(0x01))
    req[-1] ^= 0xFF
    assert regs.respond(bytes(req)) is None
    assert regs.respond(write_frame(0x01, slave=3)) is None
    assert regs.writes == 0


@pytest.mark.parametrize("req, fc, code", [
    (R.with_crc(bytes([R.SLAVE, 0x05, 0x00, 0x01, 0xFF, 0x00])), 0x05, R.EX_ILLEGAL_FUNCTION),
    (read_frame(addr=0x0100), 0x04, R.EX_ILLEGAL_ADDRESS),
    (read_frame(count=0), 0x04, R.EX_ILLEGAL_VALUE),
    (R.with_crc(bytes([R.SLAVE, 0x10, 0x00, 0x10, 0x00, 0x01, 0x02, 0, 0])), 0x10,
     R.EX_ILLEGAL_ADDRESS),
    (R.with_crc(bytes([R.SLAVE, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x04, 0, 0, 0, 0])), 0x10,
     R.EX_ILLEGAL_VALUE),
])
def test_exceptions(regs, req, fc, code):
    resp = regs.respond(req)
    assert resp == R.with_crc(bytes([R.SLAVE, fc | 0x80, code]))
    assert R.crc_ok(resp)


def test_activation_close_on_object_then_open(regs):
    plant = Plant(regs, width=0.04)
    s = status(regs)
    assert (s["gACT"], s["gSTA"], s["gFLT"]) == (0, 0, 0)
    # rGTO before activation: fault 0x07, as the real gripper answers.
    regs.respond(write_frame(0x08, 255, 255, 100))
    assert status(regs)["gFLT"] == R.FLT_NOT_ACTIVATED
    regs.respond(write_frame(0x00))  # reset clears it
    assert status(regs)["gFLT"] == 0

    regs.respond(write_frame(0x01))
    plant.run(0.5)
    assert status(regs)["gSTA"] == 1  # in progress
    plant.run(regs.activation_s)
    s = status(regs)
    assert (s["gACT"], s["gSTA"], s["gFLT"]) == (1, 3, 0)
    assert s["gPO"] <= 3  # fully open

    regs.respond(write_frame(0x09, 255, 255, 150))
    s = status(regs)
    assert (s["gGTO"], s["gOBJ"], s["gPR"]) == (1, 0, 255)  # moving
    plant.run(1.0)
    s = status(regs)
    assert s["gOBJ"] == 2, s  # stopped on the object while closing
    assert s["gPO"] == regs.pos_of(0.04)
    assert s["gCU"] > 0
    assert status(regs, fc=0x03) == s  # FC 3 reads the same registers

    regs.respond(write_frame(0x09, 0, 255, 150))
    plant.width = None
    plant.run(1.0)
    s = status(regs)
    assert s["gOBJ"] == 3 and s["gPO"] <= 3  # at the requested (open) position


def test_close_on_nothing_reaches_the_target(regs):
    plant = Plant(regs)
    regs.respond(write_frame(0x01))
    plant.run(regs.activation_s + 0.1)
    regs.respond(write_frame(0x09, 200, 255, 50))
    plant.run(1.0)
    s = status(regs)
    assert s["gOBJ"] == 3 and abs(s["gPO"] - 200) <= 3


def test_read_frame_splits_a_stream():
    import socket

    a, b = socket.socketpair()
    try:
        a.sendall(write_frame(0x01) + read_frame())
        assert R.read_frame(b, 1.0) == write_frame(0x01)
        assert R.read_frame(b, 1.0) == read_frame()
        assert R.read_frame(b, 0.05) == b""  # idle
        a.close()
        assert R.read_frame(b, 1.0) is None  # EOF
    finally:
        b.close()
