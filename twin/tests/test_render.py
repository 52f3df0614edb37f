"""Offscreen rendering of a laid-out scene: RGB views of the configured size, segmentation
labels of the scene's objects (10 + their index in the request), encoded frames decode."""

import io

import numpy as np
import pytest
import scenes
from PIL import Image

from twin import config
from twin import scene_params as S
from twin.render import Frame, FrameStore, Renderer


@pytest.fixture
def rendered(sim, cfg):
    sim.submit_scene(scenes.three_cubes_two_plates())
    sim.run_twin_steps(100)
    r = Renderer(sim.model, cfg)
    try:
        sim.snapshot_into(r.data)
        r.sync(sim.appearance)
        yield r.render(want_seg=True)
    finally:
        r.close()


def test_views_are_64x64_rgb_with_labels(rendered):
    for view in ("base", "wrist"):
        rgb, seg = rendered[view]
        assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
        assert seg.shape == (64, 64) and seg.dtype == np.uint16
        assert rgb.std() > 5, f"{view} is flat"
    base = set(np.unique(rendered["base"][1]).tolist())
    wrist = set(np.unique(rendered["wrist"][1]).tolist())
    assert {S.LABEL_TABLE, S.LABEL_ROBOT} <= base
    objects = {S.LABEL_OBJECT_BASE + i for i in range(5)}
    assert objects <= base | wrist, (base, wrist)
    assert len(objects & base) >= 3
    assert base | wrist <= objects | {0, 1, 2, S.LABEL_OTHER}


def test_the_red_cube_looks_red(rendered):
    rgb, seg = rendered["wrist"]
    px = rgb[seg == S.LABEL_OBJECT_BASE].astype(float)
    assert len(px) >= 4
    r, g, b = px.mean(0)
    assert r > g + 30 and r > b + 30, (r, g, b)


def test_frames_encode_and_decode(rendered):
    rgb, seg = rendered["base"]
    f = Frame("base", 5, 123, rgb, seg, 90)
    jpg = Image.open(io.BytesIO(f.encoded("jpg")))
    assert jpg.format == "JPEG" and jpg.size == (64, 64) and jpg.mode == "RGB"
    png = Image.open(io.BytesIO(f.encoded("png")))
    assert np.array_equal(np.asarray(png), rgb)
    labels = Image.open(io.BytesIO(f.encoded("seg")))
    assert labels.mode.startswith("I;16")
    assert np.array_equal(np.asarray(labels).astype(np.uint16), seg)


def test_camera_sizes_follow_the_config(sim):
    cfg = config.from_dict({"cameras": {"base": {"width": 48, "height": 32}}})
    r = Renderer(sim.model, cfg)
    try:
        sim.snapshot_into(r.data)
        r.sync(sim.appearance)
        out = r.render(want_seg=False)
    finally:
        r.close()
    assert out["base"][0].shape == (32, 48, 3) and out["base"][1] is None
    assert out["wrist"][0].shape == (64, 64, 3)


def test_a_frozen_store_serves_the_same_frame():
    store = FrameStore()
    one = {"base": Frame("base", 1, 10, None, None, 90)}
    two = {"base": Frame("base", 2, 20, None, None, 90)}
    store.publish(one)
    store.freeze(200)
    store.publish(two)
    assert store.latest("base").seq == 1
    assert store.wait_newer("base", 1, 0.05).seq == 1  # nothing newer while frozen
    assert store.frozen_ms_left() > 0
    store.freeze(0)
    assert store.latest("base").seq == 2
    assert store.wait_newer("base", 1, 0.05).seq == 2
