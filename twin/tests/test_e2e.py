"""``python -m twin`` as scripts/twin-run.sh runs it, on free ports: the ready line, the
control server, both cameras (headers, decoding, age, seg.png, MJPEG), Robotiq activation
over TCP, an FCI handshake, the camera faults, and a clean SIGTERM."""

import io
import json
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import scenes
from conftest import REPO
from PIL import Image

from twin import robotiq as R

READY = re.compile(r"^twin: ready fci=(\S+):(\d+) http=(\d+) camera=(\d+) modbus=(\d+)$")


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    log = tmp_path_factory.mktemp("twin") / "twin.log"
    env = dict(os.environ)
    with open(log, "wb") as err:
        p = subprocess.Popen(
            [sys.executable, "-m", "twin", "--config", "twin/lab.toml", "--http-port", "0",
             "--camera-port", "0", "--modbus-port", "0", "--fci-port", "0"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=err, env=env)
    ports = None
    deadline = time.monotonic() + 60
    lines = []
    while time.monotonic() < deadline and p.poll() is None:
        r, _, _ = select.select([p.stdout], [], [], 0.5)
        if r:
            line = p.stdout.readline().decode()
            lines.append(line)
            m = READY.match(line.rstrip("\n"))
            if m:
                ports = {"fci_host": m[1], "fci": int(m[2]), "http": int(m[3]),
                         "camera": int(m[4]), "modbus": int(m[5])}
                break
    if ports is None:
        p.kill()
        pytest.fail(f"no ready line: stdout {lines!r}, log:\n{log.read_text()[-3000:]}")
    ports["proc"], ports["log"] = p, log
    yield ports
    if p.poll() is None:
        p.kill()
        p.wait()


def url(twin, server, path):
    return f"http://127.0.0.1:{twin[server]}{path}"


def get(twin, server, path, timeout=5):
    try:
        with urllib.request.urlopen(url(twin, server, path), timeout=timeout) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def post(twin, path, body, timeout=10):
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    req = urllib.request.Request(url(twin, "http", path), data=data, method="POST",
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def now_us():
    return time.time_ns() // 1000


def test_stdout_is_the_ready_line_only_and_health_is_ok(twin):
    status, _, body = get(twin, "http", "/health")
    h = json.loads(body)
    assert status == 200 and h["ok"] is True, h
    assert h["timing"]["steps"] > 0 and h["render"]["frames"] > 0


def test_a_bad_scene_is_400(twin):
    status, body = post(twin, "/scene", b"{not json")
    assert status == 400 and "JSON" in body["error"]
    req = scenes.three_cubes_two_plates()
    req["objects"][0]["kind"] = "sphere"
    status, body = post(twin, "/scene", req)
    assert status == 400 and "unknown kind" in body["error"]
    assert get(twin, "http", "/nowhere")[0] == 404


def test_a_scene_is_laid_out_and_judged(twin):
    status, body = post(twin, "/scene", scenes.three_cubes_two_plates())
    assert status == 200 and body["ok"] and body["objects"] == 5, body
    time.sleep(0.1)
    status, _, raw = get(twin, "http", "/judge")
    j = json.loads(raw)
    assert status == 200 and j["outcome"] == "running", j
    assert {"why", "grasped", "target_lift_m", "displaced"} <= set(j)
    poses = json.loads(get(twin, "http", "/poses")[2])["objects"]
    assert len(poses) == 5


@pytest.mark.parametrize("view", ["base", "wrist"])
def test_snapshots_carry_capture_time_and_seq(twin, view):
    ages = []
    for _ in range(10):
        status, h, body = get(twin, "camera", f"/camera/{view}/snapshot.jpg")
        ages.append((now_us() - int(h["X-Capture-Time-Us"])) / 1000)
        time.sleep(0.037)
    assert status == 200 and h["Content-Type"] == "image/jpeg"
    assert h["Cache-Control"] == "no-store"
    print(f"\n{view} frame age on arrival: median {np.median(ages):.0f} ms, max {max(ages):.0f} ms")
    # The Rust client refuses frames older than 150 ms; a busy test machine may exceed it
    # now and then, not typically.
    assert min(ages) >= 0 and np.median(ages) < 150 and max(ages) < 1000, ages
    img = Image.open(io.BytesIO(body))
    assert img.size == (64, 64) and img.mode == "RGB"
    seq = int(h["X-Frame-Seq"])
    status, h2, body = get(twin, "camera", f"/camera/{view}/snapshot.png?after={seq}")
    assert status == 200 and h2["Content-Type"] == "image/png"
    assert int(h2["X-Frame-Seq"]) > seq
    assert int(h2["X-Capture-Time-Us"]) > int(h["X-Capture-Time-Us"])
    assert Image.open(io.BytesIO(body)).size == (64, 64)


def test_seg_png_has_the_object_labels(twin):
    status, h, body = get(twin, "camera", "/camera/base/seg.png")
    assert status == 200 and "X-Capture-Time-Us" in h and "X-Frame-Seq" in h
    seg = np.asarray(Image.open(io.BytesIO(body))).astype(np.uint16)
    assert seg.shape == (64, 64)
    labels = set(np.unique(seg).tolist())
    assert {1, 2} <= labels and len(labels & {10, 11, 12, 13, 14}) >= 3, labels


def test_unknown_views_and_paths_are_404(twin):
    status, _, body = get(twin, "camera", "/camera/side/snapshot.jpg")
    assert status == 404 and b"side" in body
    assert get(twin, "camera", "/camera/base/thumbnail.gif")[0] == 404
    assert get(twin, "camera", "/")[0] == 404


def test_mjpeg_stream(twin):
    with socket.create_connection(("127.0.0.1", twin["camera"]), timeout=5) as s:
        s.sendall(b"GET /camera/wrist/stream.mjpg HTTP/1.1\r\nHost: x\r\n\r\n")
        data = b""
        while data.count(b"--frame") < 2:
            chunk = s.recv(65536)
            assert chunk, data[:300]
            data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    assert b"multipart/x-mixed-replace; boundary=frame" in head
    part = rest.split(b"--frame")[1]
    assert b"Content-Type: image/jpeg" in part and b"X-Frame-Seq: " in part


def modbus(sock, frame):
    sock.sendall(frame)
    want = 8 if frame[1] == 0x10 else 11
    data = b""
    while len(data) < want:
        chunk = sock.recv(want - len(data))
        assert chunk
        data += chunk
    assert R.crc_ok(data), data
    return data


def test_robotiq_activation_and_close_over_tcp(twin):
    status_req = R.with_crc(bytes([9, 0x04, 0x07, 0xD0, 0, 3]))

    def write(action, pos=0, speed=0, force=0):
        frame = R.with_crc(bytes([9, 0x10, 0x03, 0xE8, 0, 3, 6, action, 0, 0, pos, speed, force]))
        assert modbus(s, frame) == R.with_crc(frame[:6])

    def poll(pred, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            b = modbus(s, status_req)[3:9]
            if pred(b):
                return b
            time.sleep(0.02)
        pytest.fail(f"status {b.hex()} after {timeout} s")

    with socket.create_connection(("127.0.0.1", twin["modbus"]), timeout=2) as s:
        write(0x00)
        write(0x01)
        b = poll(lambda b: (b[0] >> 4) & 3 == 3, 5.0)  # gSTA: activation complete
        assert b[0] & 1 and b[2] == 0
        write(0x09, 255, 255, 100)  # close on nothing
        b = poll(lambda b: (b[0] >> 6) & 3 != 0, 3.0)
        assert (b[0] >> 6) & 3 == 3 and b[4] >= 250, b.hex()  # at the requested position
        write(0x09, 0, 255, 100)
        poll(lambda b: (b[0] >> 6) & 3 == 3 and b[4] <= 5, 3.0)


def test_fci_handshake_and_state(twin):
    from franka_sim.health_check import check_server

    report = check_server(twin["fci_host"], twin["fci"], timeout=10)
    assert report.server_version == 10 and report.state_bytes > 0


def test_camera_server_kill_and_restart(twin):
    status, body = post(twin, "/fault", {"camera_server": "kill"})
    assert status == 200 and body["camera_server"] == "down"
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", twin["camera"]), timeout=2).close()
    assert get(twin, "http", "/health")[0] == 200  # the rest keeps running
    status, body = post(twin, "/fault", {"camera_server": "restart"})
    assert status == 200 and body["camera_server"] == "up"
    assert get(twin, "camera", "/camera/base/snapshot.jpg")[0] == 200
    assert post(twin, "/fault", {"camera_server": "explode"})[0] == 400
    assert post(twin, "/fault", {"lightning": 1})[0] == 400


def test_frozen_frames_keep_their_seq_and_age(twin):
    status, body = post(twin, "/fault", {"freeze_frames_ms": 700})
    assert status == 200 and body["frozen_ms_left"] > 0
    _, h1, _ = get(twin, "camera", "/camera/wrist/snapshot.jpg")
    age1 = now_us() - int(h1["X-Capture-Time-Us"])
    time.sleep(0.3)
    _, h2, _ = get(twin, "camera", "/camera/wrist/snapshot.jpg")
    age2 = now_us() - int(h2["X-Capture-Time-Us"])
    assert h2["X-Frame-Seq"] == h1["X-Frame-Seq"]
    assert h2["X-Capture-Time-Us"] == h1["X-Capture-Time-Us"]
    assert age2 - age1 > 250_000 and age2 > 300_000
    time.sleep(0.5)
    _, h3, _ = get(twin, "camera", "/camera/wrist/snapshot.jpg")
    assert int(h3["X-Frame-Seq"]) > int(h1["X-Frame-Seq"])
    assert now_us() - int(h3["X-Capture-Time-Us"]) < 150_000


def test_render_and_physics_keep_up(twin):
    time.sleep(1.0)
    h = json.loads(get(twin, "http", "/health")[2])
    print("\ntwin timing:", json.dumps({"timing": h["timing"], "render": h["render"]}))
    assert h["render"]["measured_hz"] >= 10, h["render"]  # loose: CI machines are busy
    assert h["timing"]["rtf"] > 0.5, h["timing"]


def test_sigterm_exits_cleanly(twin):
    p = twin["proc"]
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    rc = p.wait(timeout=10)
    took = time.monotonic() - t0
    log = twin["log"].read_text()
    assert rc == 0, log[-3000:]
    assert took < 3.0, took
    assert "Traceback" not in log, log[-3000:]
    assert p.stdout.read() == b""  # nothing on stdout but the ready line
