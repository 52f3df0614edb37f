"""docir-mask's groupings from Python, checked against a numpy statement of the paper's
definition, and the GIF recorder."""

import gymnasium as gym
import numpy as np
import pytest

import docir


def reference(rgb, seg, id_map, interest, grouping):
    """The groupings as the paper defines them, written with numpy: each group is the RGB
    where the group's pixels are (white elsewhere) plus the binary mask."""
    robot = np.isin(seg, id_map["robot"])
    objects = id_map["objects"]
    chosen = np.isin(seg, [objects[i] for i in interest])
    others = np.isin(seg, [o for i, o in enumerate(objects) if i not in interest])
    groups = {
        "docir": [robot, chosen, others],
        "ablation-a": [robot | chosen, others],
        "ablation-b": [robot | others, chosen],
        "ablation-c": [robot, chosen | others],
    }[grouping]
    out = []
    for m in groups:
        img = np.where(m[..., None], rgb / 255.0, 1.0).astype(np.float32)
        out.append(np.concatenate([np.transpose(img, (2, 0, 1)), m[None].astype(np.float32)]))
    return np.stack(out)


@pytest.fixture(scope="module")
def scene():
    env = gym.make("docir/Place-v0", cubes=3, plates=2)
    obs, info = env.reset(seed=4)
    return obs, info


@pytest.mark.parametrize("grouping", ["docir", "ablation-a", "ablation-b", "ablation-c"])
def test_groupings_match_the_numpy_definition(scene, grouping):
    obs, info = scene
    for view in ("base", "wrist"):
        got = docir.mask(obs[f"{view}_rgb"], obs[f"{view}_seg"], info["id_map"], info["interest"], grouping)
        want = reference(obs[f"{view}_rgb"], obs[f"{view}_seg"], info["id_map"], info["interest"], grouping)
        assert got.shape == want.shape and got.dtype == np.float32
        np.testing.assert_allclose(got, want, atol=1e-6)
        u8 = docir.mask(obs[f"{view}_rgb"], obs[f"{view}_seg"], info["id_map"], info["interest"], grouping,
                        dtype="uint8")
        assert np.array_equal(u8, np.round(want * 255).astype(np.uint8))


def test_ocr_gives_one_slot_per_object_and_flat_the_image(scene):
    obs, info = scene
    rgb, seg, ids = obs["base_rgb"], obs["base_seg"], info["id_map"]
    ocr = docir.mask(rgb, seg, ids, [], "ocr", slots=6)
    assert ocr.shape == (7, 4, 64, 64)
    for k, oid in enumerate(ids["objects"]):
        assert np.array_equal(ocr[1 + k, 3] > 0, seg == oid)
    assert not ocr[6].any()  # the slot beyond the five objects is zero-filled
    flat = docir.mask(rgb, seg, ids, [], "flat")
    np.testing.assert_allclose(flat[0], np.transpose(rgb, (2, 0, 1)) / 255.0, atol=1e-6)


def test_a_batch_is_the_stack_of_its_rows():
    envs = docir.DocirVectorEnv(num_envs=3, cubes=3, plates=2)
    obs, infos = envs.reset(seed=2)
    interest = infos["interest"].tolist()
    assert infos["interest"].shape == (3, 1)
    batch = docir.mask(obs["wrist_rgb"], obs["wrist_seg"], envs.id_map, interest)
    assert batch.shape == (3, 3, 4, 64, 64)
    for i in range(3):
        one = docir.mask(obs["wrist_rgb"][i], obs["wrist_seg"][i], envs.id_map, interest[i])
        assert np.array_equal(batch[i], one)


@pytest.mark.parametrize("args,message", [
    (dict(grouping="ocr"), "needs slots"),
    (dict(grouping="nope"), "unknown grouping"),
    (dict(interest=[9]), "9"),
    (dict(dtype="float64"), "dtype"),
    (dict(id_map={"robots": [2]}), "unknown id_map key"),
    (dict(id_map={"robot": [5000]}), "5000"),
    (dict(seg=np.zeros((4, 5), np.uint16)), "same leading shape"),
    (dict(seg=np.full((4, 4), 77, np.uint16)), "77"),
    (dict(interest=[[0], [1]]), "rows"),
    (dict(rgb=np.zeros((0, 4, 3), np.uint8), seg=np.zeros((0, 4), np.uint16)), "empty"),
])
def test_bad_mask_arguments_raise_value_error(args, message):
    call = dict(rgb=np.zeros((4, 4, 3), np.uint8), seg=np.zeros((4, 4), np.uint16),
                id_map={"background": [0], "robot": [2], "objects": [10, 11]}, interest=[0])
    call.update(args)
    with pytest.raises(ValueError, match=message):
        docir.mask(call["rgb"], call["seg"], call["id_map"], call["interest"],
                   call.get("grouping", "docir"), call.get("slots"), call.get("dtype", "float32"))


def test_wrapper_observations_lie_in_its_space():
    env = docir.DocirObservation(gym.make("docir/Pick-v0", cubes=3, plates=2), grouping="ocr")
    obs, _ = env.reset(seed=1)
    assert obs["base"].shape == (6, 4, 64, 64) and env.observation_space.contains(obs)
    obs, *_ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)


def test_episode_recorder_writes_one_gif_frame_per_step(tmp_path):
    env = docir.EpisodeRecorder(gym.make("docir/Pick-v0", max_steps=5), tmp_path / "ep{episode}.gif")
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([0.5, -0.5, 0.2, 1.0], np.float32))
    data = (tmp_path / "ep0.gif").read_bytes()
    assert data[:6] == b"GIF89a"
    width, height = int.from_bytes(data[6:8], "little"), int.from_bytes(data[8:10], "little")
    assert (width, height) == (4 * 64 + 6, 2 * 64 + 8)
    # One graphic control extension (the frame delay) per frame: the reset and five steps.
    assert data.count(b"\x21\xf9\x04") == 6


def test_write_gif_refuses_bad_frames(tmp_path):
    with pytest.raises(ValueError, match="at least one frame"):
        docir.write_gif(str(tmp_path / "a.gif"), [])
    with pytest.raises(ValueError, match="frame 1"):
        docir.write_gif(str(tmp_path / "a.gif"), [np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8)])
    with pytest.raises(RuntimeError, match="No such file"):
        docir.write_gif(str(tmp_path / "missing" / "a.gif"), [np.zeros((4, 4, 3), np.uint8)])
