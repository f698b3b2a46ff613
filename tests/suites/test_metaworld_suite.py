"""Meta-World suite contract + demo collection. A few seconds on the 2-core machine."""
from __future__ import annotations

import json
import pickle

import h5py
import numpy as np
import pytest

pytest.importorskip("metaworld")

from suites import get_suite  # noqa: E402
from suites.collect import collect, stats_path  # noqa: E402
from suites.demos import load_demos  # noqa: E402

MT10 = ["reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close", "button-press-topdown",
        "peg-insert-side", "window-open", "window-close"]


@pytest.fixture(scope="module")
def suite():
    return get_suite("metaworld")


def test_suite_shape(suite):
    assert suite.name == "metaworld" and suite.action_dim == 4
    assert suite.binary_action_dims == () and not suite.has_image
    assert list(suite.tasks) == MT10
    for t in suite.tasks.values():
        assert t.max_steps == 500 and t.n_subgoals >= 1 and t.instruction
        pickle.dumps(t.make_env), pickle.dumps(t.make_expert)   # worker processes rebuild envs from these


def test_unknown_task_lists_valid_names(suite):
    with pytest.raises(KeyError, match="pick-place"):
        suite.task("pick-place-v2")
    assert suite.task("pick-place-v3").name == "pick-place"      # Meta-World's own name is an alias
    with pytest.raises(KeyError, match="valid"):
        suite.seed("nope", "eval", 0)


def test_same_seed_same_observation(suite):
    task = suite.task("pick-place")
    env_a, env_b = task.make_env(), task.make_env()
    seed = suite.seed("pick-place", "eval", 3)
    o1, _ = env_a.reset(seed=seed)
    env_a.step(np.ones(4, np.float32))              # dirty the sim state between resets
    env_a.reset(seed=seed + 1)
    o2, _ = env_a.reset(seed=seed)
    o3, _ = env_b.reset(seed=seed)                  # a fresh env agrees too
    for k in ("state", "proprio", "eef_pos"):
        np.testing.assert_array_equal(o1[k], o2[k])
        np.testing.assert_array_equal(o1[k], o3[k])
    assert o1["state"].shape == (39,) and o1["state"].dtype == np.float32
    assert o1["proprio"].shape == (4,) and o1["eef_pos"].shape == (3,)
    np.testing.assert_array_equal(o1["proprio"][:3], o1["eef_pos"])
    assert np.abs(o1["state"][36:]).sum() > 0       # the goal is observable (not zeroed)
    assert env_a.observation_space.contains(o1)
    # different seeds give different variations (object and goal positions)
    other, _ = env_a.reset(seed=suite.seed("pick-place", "eval", 4))
    assert not np.allclose(other["state"][4:7], o1["state"][4:7])
    assert not np.allclose(other["state"][36:], o1["state"][36:])


def test_demo_and_eval_seeds_disjoint(suite):
    for name in MT10:
        ev = {suite.seed(name, "eval", i) for i in range(1000)}
        de = {suite.seed(name, "demo", i) for i in range(1000)}
        assert len(ev) == len(de) == 1000 and not ev & de


@pytest.mark.parametrize("name", ["reach", "push", "drawer-close"])
def test_expert_succeeds(suite, name):
    task = suite.task(name)
    env, expert = task.make_env(), task.make_expert()
    for ep in range(2):
        obs, info = env.reset(seed=suite.seed(name, "eval", ep))
        expert.reset()
        assert info["success"] is False and info["subgoals"] == 0
        for _ in range(task.max_steps):
            a = expert.act(obs)
            assert a.shape == (4,) and np.all(np.abs(a) <= 1)
            obs, _, _, truncated, info = env.step(a)
            if info["success"] or truncated:
                break
        assert info["success"] is True and info["subgoals"] == 1


def test_collect_and_load(tmp_path):
    out = tmp_path / "mw.hdf5"
    summary = collect("metaworld", ["reach"], 2, out, progress=False)
    assert summary["reach"]["successes"] == 2 and summary["reach"]["attempts"] >= 2
    report = json.loads(stats_path(out).read_text())
    assert report["tasks"]["reach"]["successes"] == 2
    with h5py.File(out, "r") as f:
        assert f.attrs["suite"] == "metaworld" and "date" in f.attrs and "env_info" in f.attrs
        data = f["data"]
        assert sorted(data.keys()) == ["demo_0", "demo_1"]
        g = data["demo_0"]
        T = g["actions"].shape[0]
        assert g["actions"].shape == (T, 4) and g["actions"].dtype == np.float32
        assert g["obs/state"].shape == (T, 39) and g["obs/proprio"].shape == (T, 4) and g["obs/eef_pos"].shape == (T, 3)
        assert g.attrs["task"] == "reach" and g.attrs["success"] and g.attrs["instruction"]
        assert g.attrs["success_step"] == T                 # truncated at the first success
        assert data.attrs["total"] == sum(data[k]["actions"].shape[0] for k in data)
    demos = load_demos(out)
    assert len(demos) == 2 and demos[0]["task"] == "reach" and demos[0]["obs"]["state"].shape[1] == 39
    assert {d["seed"] for d in demos} == {get_suite("metaworld").seed("reach", "demo", i) for i in range(2)}

    # resuming adds demos rather than starting over, without repeating a seed
    collect("metaworld", ["reach"], 3, out, progress=False)
    demos = load_demos(out)
    assert len(demos) == 3 and len({d["seed"] for d in demos}) == 3


def test_load_demos_reads_foreign_files(tmp_path):
    # the shape of a LIBERO file: no per-demo task/instruction, language in data.attrs["problem_info"]
    path = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"
    with h5py.File(path, "w") as f:
        d = f.create_group("data")
        d.attrs["problem_info"] = json.dumps({"language_instruction": "turn on the stove"})
        for i in (0, 1, 10):
            g = d.create_group(f"demo_{i}")
            g.create_dataset("actions", data=np.zeros((5, 7)))
            g.create_dataset("obs/agentview_rgb", data=np.zeros((5, 8, 8, 3), np.uint8))
    demos = load_demos(path)
    assert [d["name"] for d in demos] == ["demo_0", "demo_1", "demo_10"]
    assert demos[0]["task"] == "KITCHEN_SCENE3_turn_on_the_stove" and demos[0]["instruction"] == "turn on the stove"
    assert demos[0]["seed"] is None and demos[0]["obs"]["agentview_rgb"].shape == (5, 8, 8, 3)


def test_noise_injection_perturbs_states_but_records_expert_actions(tmp_path):
    suite = get_suite("metaworld")
    collect("metaworld", ["reach"], 1, tmp_path / "clean.hdf5", progress=False)
    noise = [0.3, 0.3, 0.3, 0.0]
    collect("metaworld", ["reach"], 1, tmp_path / "dart.hdf5", progress=False, noise=noise)
    clean, dart = load_demos(tmp_path / "clean.hdf5")[0], load_demos(tmp_path / "dart.hdf5")[0]
    assert clean["seed"] == dart["seed"]
    n = min(len(clean["actions"]), len(dart["actions"]))
    assert not np.allclose(clean["obs"]["state"][1:n], dart["obs"]["state"][1:n])      # the noise was executed
    expert = suite.task("reach").make_expert()        # Meta-World experts are Markov: a function of the observation
    expert.reset()
    relabel = np.array([expert.act({k: v[t] for k, v in dart["obs"].items()}) for t in range(len(dart["actions"]))])
    assert np.allclose(relabel, dart["actions"], atol=1e-6)                                # labels are clean
    with h5py.File(tmp_path / "dart.hdf5", "r") as f:
        assert json.loads(f["data"].attrs["action_noise"]) == noise
    with pytest.raises(ValueError, match="collected with action noise"):
        collect("metaworld", ["reach"], 2, tmp_path / "dart.hdf5", progress=False)
    with pytest.raises(ValueError, match="4 non-negative stds"):
        collect("metaworld", ["reach"], 1, tmp_path / "bad.hdf5", progress=False, noise=[0.1, 0.1])
    with pytest.raises(ValueError, match="no camera images"):
        collect("metaworld", ["reach"], 1, tmp_path / "bad.hdf5", progress=False, images=False)
