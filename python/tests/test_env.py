"""The Gymnasium contract of the docir envs, checked against Gymnasium's own checker and
against the Rust simulator's episode numbering."""

import json

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import docir


def rollout(env, seed, steps, action_seed=0):
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        out.append((obs, reward))
        if terminated or truncated:
            break
    return out


def same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return np.array_equal(a, b)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("task", ["Pick", "Place"])
@pytest.mark.parametrize("target,cubes,plates", [("varying", 2, 1), ("fixed", 3, 2), ("varying", 5, 4)])
def test_gymnasium_env_checker_passes(task, target, cubes, plates):
    env = gym.make(f"docir/{task}-v0", target=target, cubes=cubes, plates=plates, render_mode="rgb_array")
    check_env(env.unwrapped)
    frame = env.unwrapped.render()
    assert frame.shape == (64, 128, 3) and frame.dtype == np.uint8 and frame.any()


def test_observations_lie_in_their_spaces_and_name_the_scene():
    env = gym.make("docir/Place-v0", cubes=3, plates=2)
    obs, info = env.reset(seed=7)
    assert env.observation_space.contains(obs)
    ids = info["id_map"]
    assert len(ids["objects"]) == 5
    # Place: the objects of interest are the target and the held cube.
    assert len(info["interest"]) == 2 and obs["target"] == info["interest"][0]
    seen = set(np.unique(obs["base_seg"])) | set(np.unique(obs["wrist_seg"]))
    assert seen <= set(sum(ids.values(), []))
    assert set(ids["robot"]) & seen


def test_a_seed_reproduces_the_trajectory_and_another_seed_does_not():
    a = rollout(gym.make("docir/Pick-v0"), seed=11, steps=30)
    b = rollout(gym.make("docir/Pick-v0"), seed=11, steps=30)
    c = rollout(gym.make("docir/Pick-v0"), seed=12, steps=30)
    assert same(a, b)
    assert not same(a[0], c[0])


def test_unseeded_resets_continue_the_seeded_sequence():
    env = gym.make("docir/Pick-v0")
    env.reset(seed=3)
    first = [env.reset()[1]["episode_seed"] for _ in range(3)]
    env.reset(seed=3)
    again = [env.reset()[1]["episode_seed"] for _ in range(3)]
    assert first == again and len(set(first)) == 3


def test_config_from_a_toml_file_a_dict_and_keywords_agree(tmp_path):
    path = tmp_path / "env.toml"
    path.write_text('task = "place"\ncubes = 3\nplates = 2\nwidth = 48\nheight = 40\n')
    from_file = gym.make("docir/Place-v0", config=path)
    from_dict = gym.make("docir/Place-v0", config={"cubes": 3, "plates": 2, "width": 48, "height": 40})
    from_kwargs = gym.make("docir/Place-v0", cubes=3, plates=2, width=48, height=40)
    assert from_file.unwrapped.config == from_dict.unwrapped.config == from_kwargs.unwrapped.config
    obs, _ = from_file.reset(seed=0)
    assert obs["base_rgb"].shape == (40, 48, 3)
    assert same(obs, from_kwargs.reset(seed=0)[0])


@pytest.mark.parametrize("kwargs,message", [
    ({"cubes": 0}, "at least one cube"),
    ({"config": {"cubes": 2, "bogus": 1}}, "unknown field `bogus`"),
    ({"config": {"cubes": "two"}}, "invalid type"),
    ({"target": "sometimes"}, "unknown variant `sometimes`"),
    ({"width": 0}, "image size 0x64"),
    ({"config": "/nonexistent/env.toml"}, "/nonexistent/env.toml"),
    ({"colour": "red"}, "unknown argument 'colour'"),
    ({"config": 3}, "config must be a path"),
])
def test_bad_configs_raise_value_error_with_the_rust_message(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        docir.DocirEnv(task="pick", **kwargs)


def test_bad_actions_raise_value_error_and_change_nothing():
    env = docir.DocirEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="4 components"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="non-finite action component 2"):
        env.step(np.array([0, 0, np.nan, 0], np.float32))
    # The refused actions did not advance the episode.
    _, _, _, _, info = env.step(np.zeros(4, np.float32))
    assert info["elapsed_steps"] == 1


def test_stepping_before_reset_or_after_the_end_raises():
    env = docir.DocirEnv(max_steps=3)
    with pytest.raises(RuntimeError, match="call reset first"):
        env.step(np.zeros(4, np.float32))
    env.reset(seed=0)
    for _ in range(3):
        *_, truncated, _ = env.step(np.zeros(4, np.float32))
    assert truncated
    with pytest.raises(RuntimeError, match="call reset first"):
        env.step(np.zeros(4, np.float32))


def test_vector_env_plays_the_single_envs_episodes_numbered_as_in_rust():
    n, base = 3, 40
    envs = gym.make_vec("docir/Pick-v0", num_envs=n, vectorization_mode="vector_entry_point", max_steps=4)
    single = docir.DocirEnv(max_steps=4)
    obs, infos = envs.reset(seed=base)
    assert list(infos["episode_seed"]) == [base + i for i in range(n)]
    for i in range(n):
        one, _ = single.reset(seed=base + i)
        assert np.array_equal(obs["base_rgb"][i], one["base_rgb"])
        assert np.array_equal(obs["state"][i], one["state"])
    zero = np.zeros((n, 4), np.float32)
    for _ in range(4):
        obs, rewards, term, trunc, infos = envs.step(zero)
    assert trunc.all()
    # NEXT_STEP: this step resets (episode 1 of env i = base + n + i), reward 0, no end.
    obs, rewards, term, trunc, infos = envs.step(np.ones((n, 4), np.float32))
    assert not term.any() and not trunc.any() and (rewards == 0).all()
    assert list(infos["episode_seed"]) == [base + n + i for i in range(n)]
    for i in range(n):
        one, _ = single.reset(seed=base + n + i)
        assert np.array_equal(obs["wrist_rgb"][i], one["wrist_rgb"])


def test_same_step_autoreset_returns_the_final_observation():
    n = 2
    envs = docir.DocirVectorEnv(num_envs=n, max_steps=2, autoreset_mode=AutoresetMode.SAME_STEP)
    single = docir.DocirEnv(max_steps=2)
    envs.reset(seed=0)
    zero = np.zeros((n, 4), np.float32)
    envs.step(zero)
    obs, _, _, trunc, infos = envs.step(zero)
    assert trunc.all() and infos["_final_obs"].all()
    for i in range(n):
        single.reset(seed=i)
        single.step(zero[i])
        last, *_ = single.step(zero[i])
        assert np.array_equal(infos["final_obs"][i]["base_rgb"], last["base_rgb"])
        assert infos["final_info"][i]["interest"] == [last["target"]]
        first, _ = single.reset(seed=n + i)
        assert np.array_equal(obs["base_rgb"][i], first["base_rgb"])


def test_vector_env_results_do_not_depend_on_the_thread_count():
    runs = []
    for threads in (1, 2):
        envs = docir.DocirVectorEnv(num_envs=4, threads=threads, max_steps=5)
        rng = np.random.default_rng(1)
        obs, _ = envs.reset(seed=9)
        trace = [obs]
        for _ in range(8):
            trace.append(envs.step(rng.uniform(-1, 1, (4, 4)).astype(np.float32))[:4])
        runs.append(trace)
    assert same(runs[0], runs[1])


def test_vector_env_spaces_and_bad_input():
    envs = docir.DocirVectorEnv(num_envs=2, cubes=3, plates=2)
    obs, _ = envs.reset(seed=0)
    assert envs.observation_space.contains(obs)
    assert envs.action_space.shape == (2, 4)
    with pytest.raises(ValueError, match=r"shape \(2, 4\)"):
        envs.step(np.zeros((3, 4), np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        envs.step(np.array([[0, 0, 0, 0], [np.inf, 0, 0, 0]], np.float32))
    with pytest.raises(ValueError, match="consecutive"):
        envs.reset(seed=[0, 5])
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        docir.DocirVectorEnv(num_envs=0)
    with pytest.raises(ValueError, match="autoreset"):
        docir.DocirVectorEnv(num_envs=1, autoreset_mode=AutoresetMode.DISABLED)
    shown = docir.DocirVectorEnv(num_envs=2, render_mode="rgb_array")
    shown.reset(seed=0)
    assert [f.shape for f in shown.render()] == [(64, 128, 3)] * 2


def test_config_json_round_trips_every_default():
    env = docir.DocirEnv(task="place", cubes=4, plates=3)
    cfg = env.config
    again = docir.DocirEnv(config=cfg)
    assert again.config == cfg
    assert json.loads(json.dumps(cfg)) == cfg


def test_random_bad_configs_raise_value_error_never_a_panic():
    """A Rust panic would arrive as pyo3's PanicException (a BaseException), which neither
    the except clause nor pytest.raises(ValueError) would catch."""
    rng = np.random.default_rng(0)
    keys = ["cubes", "plates", "width", "height", "max_steps", "fixed_target", "task", "target",
            "ood", "objects", "robot", "cameras", "palette", "task_params", "randomisation"]
    values = [-1, 0, 1, 2, 7, 40, 10**9, 2**70, 0.5, -3.0, float("nan"), "", "pick", "place", "fixed",
              "x", [], [1, 2], {}, {"a": 1}, None, True]
    built = refused = 0
    for _ in range(400):
        cfg = {str(rng.choice(keys)): values[rng.integers(len(values))] for _ in range(rng.integers(1, 4))}
        cfg = {k: v for k, v in cfg.items() if v is not None}
        try:
            env = docir.DocirEnv(config=cfg)
            env.reset(seed=int(rng.integers(1000)))
            env.step(np.zeros(4, np.float32))
            built += 1
        except ValueError as e:
            assert str(e)
            refused += 1
    assert built > 0 and refused > 0
