"""Scene validation, layout and the judge, on a TwinSim stepped by the test (no FCI server):
a layout settles where it was asked, a displaced non-target object fails the episode, and a
pick made through the arm's position servo and the Robotiq register model succeeds."""

import copy
import math

import mujoco
import numpy as np
import pytest
import scenes

from twin.sim import SceneError, validate_scene


def bad(mutate):
    req = scenes.three_cubes_two_plates()
    mutate(req)
    return req


def _set(path, value):
    def f(req):
        obj = req
        for k in path[:-1]:
            obj = obj[k]
        obj[path[-1]] = value
    return f


@pytest.mark.parametrize("mutate, words", [
    (_set(["objects"], "none"), "'objects' must be a list"),
    (_set(["task"], "stack"), "unknown task"),
    (_set(["objects", 1, "kind"], "sphere"), "objects[1]: unknown kind"),
    (_set(["objects", 1, "name"], "object0"), "duplicate name 'object0'"),
    (_set(["objects", 2, "pos"], [0.4, 0.1]), "objects[2] (object2): 'pos'"),
    (_set(["objects", 2, "pos"], [3.0, 0.1, 0.02]), "off the table"),
    (_set(["objects", 0, "rgb"], [1.5, 0.0, 0.0]), "'rgb'"),
    (_set(["objects", 0, "half_extents"], [0.02, 0.02, 0.5]), "half_extents"),
    (_set(["objects", 3, "radius"], None), "objects[3] (object3): 'radius'"),
    (_set(["objects", 0, "class"], 3), "'class' must be a string or null"),
    (_set(["target"], "object9"), "target 'object9'"),
    (_set(["lift_height_m"], -0.1), "lift_height_m"),
    (_set(["displace_tol_m"], "far"), "displace_tol_m"),
    (lambda r: r["objects"].extend(scenes.cube(f"extra{i}", "red", 0.3, 0.0) for i in range(3)),
     "too many objects"),
])
def test_validation_names_the_problem(cfg, mutate, words):
    with pytest.raises(SceneError) as e:
        validate_scene(bad(mutate), cfg)
    assert words in str(e.value)


def test_validation_accepts_what_the_client_sends(cfg):
    req = scenes.three_cubes_two_plates()
    req["objects"][1]["class"] = None  # an object without a class
    objs = validate_scene(req, cfg)
    assert [o["kind"] for o in objs] == ["cube"] * 3 + ["plate"] * 2
    assert objs[1]["class"] == ""


def test_overlapping_objects_are_refused(sim):
    req = scenes.scene([scenes.cube("object0", "red", 0.45, 0.0),
                        scenes.cube("object1", "green", 0.47, 0.0)])
    with pytest.raises(SceneError, match="object0 and object1 overlap"):
        sim.submit_scene(req)
    assert sim.judge()["outcome"] == "idle"
    req = scenes.scene([scenes.cube("object0", "red", 0.45, 0.0, z=0.0)])
    with pytest.raises(SceneError, match="below the table"):
        sim.submit_scene(req)


def qpos_of(sim, name):
    qa = sim.slots[sim.scene["slots"][name]]["qpos"]
    return sim.data.qpos[qa:qa + 3]


def test_a_layout_settles_where_asked_and_runs(sim):
    req = scenes.three_cubes_two_plates()
    res = sim.submit_scene(req)
    assert res["ok"] and res["objects"] == 5
    sim.run_twin_steps(500)
    j = sim.judge()
    assert j["outcome"] == "running", j
    assert not j["grasped"] and abs(j["target_lift_m"]) < 1e-3 and j["displaced"] == []
    for o in req["objects"]:
        assert np.linalg.norm(qpos_of(sim, o["name"]) - o["pos"]) < 2e-3, o["name"]
    poses = sim.object_poses()
    assert set(poses) == {o["name"] for o in req["objects"]}


def test_a_displaced_non_target_fails_the_episode(sim):
    sim.submit_scene(scenes.three_cubes_two_plates())
    sim.run_twin_steps(50)
    qpos_of(sim, "object0")[0] += 0.05  # the target may move
    sim.run_twin_steps(50)
    assert sim.judge()["outcome"] == "running"
    qpos_of(sim, "object2")[1] += 0.03  # more than the 2 cm tolerance
    sim.run_twin_steps(50)
    j = sim.judge()
    assert j["outcome"] == "failed" and j["displaced"] == ["object2"], j
    assert "object2" in j["why"]
    qpos_of(sim, "object2")[1] -= 0.03  # a verdict stands
    sim.run_twin_steps(20)
    assert sim.judge()["outcome"] == "failed"


def test_a_new_layout_resets_the_judge(sim):
    sim.submit_scene(scenes.three_cubes_two_plates())
    sim.run_twin_steps(20)
    qpos_of(sim, "object1")[0] += 0.1
    sim.run_twin_steps(20)
    assert sim.judge()["outcome"] == "failed"
    req = scenes.scene([scenes.cube("object0", "blue", 0.4, -0.1)])
    sim.submit_scene(req)
    sim.run_twin_steps(20)
    assert sim.judge()["outcome"] == "running"
    assert set(sim.object_poses()) == {"object0"}


# ---- a pick through the arm's servo and the gripper's registers ---------------------------

def ik(sim, target, R, q0):
    m = sim.model
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    d = mujoco.MjData(m)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    q = q0.copy()
    for _ in range(100):
        d.qpos[sim.arm_qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        Rc = d.site_xmat[site].reshape(3, 3)
        e = np.r_[target - d.site_xpos[site], 0.5 * sum(np.cross(Rc[:, i], R[:, i]) for i in range(3))]
        if np.linalg.norm(e) < 1e-7:
            break
        mujoco.mj_jacSite(m, d, jp, jr, site)
        J = np.r_[jp, jr][:, sim.arm_dofs_idx]
        q = q + J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
    return q


def move(sim, q_from, q_to, seconds):
    n = int(seconds * 1000)
    for k in range(n):
        a = 0.5 - 0.5 * math.cos(math.pi * min(1.0, (k + 1) / (0.8 * n)))
        sim.latest_joint_positions = q_from + a * (q_to - q_from)
        sim.run_twin_steps(1)


def test_a_pick_succeeds_and_a_new_layout_can_follow(sim):
    m, d = sim.model, sim.data
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    R0 = d.site_xmat[site].reshape(3, 3).copy()
    x, y = (float(v) for v in d.site_xpos[site][:2])
    req = scenes.scene([scenes.cube("object0", "red", x, y), scenes.cube("object1", "green", x, y + 0.15),
                        scenes.plate("object2", "white", x - 0.12, y - 0.1)])
    sim.submit_scene(req)
    g = sim.gripper
    g.write(bytes([0x01, 0, 0, 0, 0, 0]))
    sim.run_twin_steps(int(g.activation_s * 1000) + 50)
    assert g.snapshot()["gSTA"] == 3

    q0 = np.array(d.qpos[sim.arm_qpos_adr])
    qg = ik(sim, np.array([x, y, 0.035]), R0, q0)
    move(sim, q0, qg, 1.0)
    g.write(bytes([0x09, 0, 0, 255, 255, 150]))
    sim.run_twin_steps(600)
    s = g.snapshot()
    assert s["gOBJ"] == 2, s  # stopped on the cube while closing
    assert abs(s["opening_m"] - 0.04) < 1.5e-3, s  # ... at its width
    assert sim.judge()["grasped"]

    ql = ik(sim, np.array([x, y, 0.15]), R0, qg)
    move(sim, qg, ql, 0.8)
    sim.run_twin_steps(100)
    j = sim.judge()
    assert j["outcome"] == "success", j
    assert j["target_lift_m"] > 0.05 and j["displaced"] == []

    # A new layout with the cube still held: it goes, the fingers close on nothing.
    req2 = copy.deepcopy(scenes.three_cubes_two_plates())
    sim.submit_scene(req2)
    sim.run_twin_steps(500)
    j = sim.judge()
    assert j["outcome"] == "running" and not j["grasped"], j
    assert g.snapshot()["gOBJ"] == 3
