"""LIBERO-Long-like suite: contract, determinism, predicates, lazy images, one expert episode per task (checked
Markov on the way), re-grasp after a drop (~1.5 min)."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

pytest.importorskip("robosuite")

from suites.libero_long import make_suite
from suites.libero_long import objects as O
from suites.libero_long.predicates import Closed, In, On, Open, Stacked, evaluate

SUITE = make_suite()
NAMES = list(SUITE.tasks)
_ENVS: dict = {}


def env_for(name):
    """One env per task for the whole module: creation costs ~2 s and reset is cheap (hard_reset=False)."""
    if name not in _ENVS:
        _ENVS[name] = SUITE.task(name).make_env()
    return _ENVS[name]


def teardown_module():
    for env in _ENVS.values():
        env.close()


def test_suite_contract():
    assert SUITE.name == "libero_long" and SUITE.action_dim == 7 and SUITE.binary_action_dims == (6,)
    assert SUITE.has_image and SUITE.n_init_states == 50 and len(NAMES) == 10
    for t in SUITE.tasks.values():
        assert t.max_steps == 520 and t.n_subgoals == 2 == len(t.meta["predicates"])
        assert len(t.meta["distractors"]) >= 2
        assert not set(t.meta["distractors"]) & set(" ".join(t.meta["predicates"]).replace("(", " ").replace(",", " ").replace(")", " ").split())
    kinds = " ".join(" ".join(t.meta["predicates"]) for t in SUITE.tasks.values())
    for p in ("In(", "On(", "Stacked(", "Open(", "Closed("):
        assert p in kinds


def test_bad_names_and_indices():
    with pytest.raises(KeyError, match="unknown task"):
        SUITE.task("no_such_task")
    with pytest.raises(ValueError, match="out of range"):
        SUITE.seed(NAMES[0], "eval", 50)
    with pytest.raises(ValueError, match="unknown split"):
        SUITE.seed(NAMES[0], "train", 0)
    env = env_for(NAMES[0])
    with pytest.raises(ValueError, match="out of range"):
        env.reset(options={"init_state": 50})
    with pytest.raises(ValueError, match="out of range"):
        env.reset(options={"init_state": -1})


@pytest.mark.parametrize("name", NAMES)
def test_reset_is_deterministic(name):
    env = env_for(name)
    seed = SUITE.seed(name, "eval", 3)
    o1, i1 = env.reset(seed=seed)
    img1, s1, p1 = o1["image"], o1["state"].copy(), o1["proprio"].copy()
    env.step(np.r_[np.ones(3), np.zeros(3), 1.0])           # disturb, then come back
    o2, i2 = env.reset(seed=seed)
    np.testing.assert_array_equal(s1, o2["state"])
    np.testing.assert_array_equal(p1, o2["proprio"])
    np.testing.assert_array_equal(img1, o2["image"])
    o3, _ = env.reset(options={"init_state": 3})
    np.testing.assert_array_equal(s1, o3["state"])
    o4, _ = env.reset(seed=SUITE.seed(name, "eval", 4))
    assert not np.allclose(s1, o4["state"])
    assert i1["subgoals"] == 0 and not i1["success"]
    assert img1.shape == (64, 64, 3) and img1.dtype == np.uint8
    assert o1["state"].dtype == np.float32 and o1["proprio"].shape == (9,) and o1["eef_pos"].shape == (3,)


def test_lazy_image():
    env = env_for(NAMES[0])
    obs, _ = env.reset(seed=1)
    assert "image" in obs and not dict.__contains__(obs, "image")       # not rendered yet
    assert obs["state"].shape[0] > 0 and not dict.__contains__(obs, "image")
    copy = dict(obs)                                                     # copying renders it
    assert copy["image"].shape == (64, 64, 3)
    import pickle
    plain = pickle.loads(pickle.dumps(obs))                              # pickles as a plain dict
    assert type(plain) is dict and set(plain) == {"state", "objects", "proprio", "eef_pos", "image"}
    obs2, _, _, _, info = env.step(np.zeros(7))
    assert {"success", "subgoals"} <= set(info)
    ref2 = env.render_obs_image()                                        # obs2's state, rendered eagerly
    for _ in range(5):
        env.step(np.r_[np.ones(3), np.zeros(3), 1.0])
    env.reset(seed=2)                                                    # new episode: fixtures move too
    np.testing.assert_array_equal(obs2["image"], ref2)                   # a stored obs still shows its own state
    assert not np.array_equal(env.render_obs_image(), ref2)
    assert env.render_obs_image().shape == (64, 64, 3)


class FakeView:
    """Hand-set scene for predicate tests: items with positions and AABBs, cavities, joints, gripper contacts."""

    def __init__(self, pos, ext, interiors=(), joints=(), held=()):
        self.pos, self.ext, self.interiors, self.joints, self.held = pos, ext, dict(interiors), dict(joints), set(held)

    def body_pos(self, n):
        return np.asarray(self.pos[n], float)

    def extent(self, n):
        lo, hi = self.ext[n]
        return np.asarray(lo, float), np.asarray(hi, float)

    def joint(self, n):
        return self.joints[n]

    def interior(self, n):
        c, half = self.interiors[n]
        return np.asarray(c, float), np.eye(3), np.asarray(half, float)

    def touching_gripper(self, n):
        return n in self.held


CUBE = ((-0.02, -0.02, -0.02), (0.02, 0.02, 0.02))


def test_predicates_on_hand_set_states():
    v = FakeView(pos={"a": (0, 0, 0.02), "b": (0, 0, 0.061), "c": (0.3, 0, 0.02), "plate": (0.5, 0, 0.005),
                      "d": (0.51, 0.01, 0.03)},
                 ext={"a": CUBE, "b": CUBE, "c": CUBE, "d": CUBE, "plate": ((-0.07, -0.07, -0.005), (0.07, 0.07, 0.005))},
                 interiors={"bin": ((0.3, 0, 0.04), (0.08, 0.08, 0.03))}, joints={"drawer": 0.12, "lid": 0.0})
    assert Stacked("b", "a")(v) and not Stacked("a", "b")(v) and not Stacked("c", "a")(v)
    assert In("c", "bin")(v) and not In("a", "bin")(v)
    assert On("d", "plate")(v) and not On("a", "plate")(v)
    assert Open("drawer")(v) and not Closed("drawer")(v) and Closed("lid")(v) and not Open("lid")(v)
    assert evaluate((Stacked("b", "a"), In("a", "bin")), v) == (1, False)
    assert evaluate((Stacked("b", "a"), In("c", "bin")), v) == (2, True)
    v.held = {"b", "c", "d"}                                     # held objects are not placed yet
    assert not Stacked("b", "a")(v) and not In("c", "bin")(v) and not On("d", "plate")(v)
    v.held = set()
    v.pos["b"] = (0.0, 0.0, 0.09)                                # hovering 3 cm above: not stacked
    assert not Stacked("b", "a")(v)
    v.pos["c"] = (0.3, 0.09, 0.02)                               # outside the cavity in y
    assert not In("c", "bin")(v)


def _set_free(env, name, pos):
    a = env.scene.free_qpos[name]
    env.scene.sim.data._data.qpos[a:a + 7] = np.r_[pos, 1, 0, 0, 0]


def test_predicates_on_simulator_state():
    import mujoco
    name = "stack_red_on_green_and_bread_in_bin"
    env = env_for(name)
    env.reset(seed=SUITE.seed(name, "eval", 0))
    sc, (m, d) = env.scene, (env._m, env._d)
    g = sc.body_pos("green_cube")
    _set_free(env, "red_cube", g + [0, 0, 2 * O.CUBE_HALF + 0.001])
    _set_free(env, "bread", sc.body_pos("bin") + [0, 0, 0.0])
    mujoco.mj_forward(m, d)
    assert evaluate(env.goal, sc) == (2, True)
    _set_free(env, "bread", sc.body_pos("bin") + [0.2, 0, 0.0])
    mujoco.mj_forward(m, d)
    assert evaluate(env.goal, sc) == (1, False)

    name = "open_drawer_and_put_cube_in"
    env = env_for(name)
    env.reset(seed=SUITE.seed(name, "eval", 0))
    sc, (m, d) = env.scene, (env._m, env._d)
    assert not Open("cabinet")(sc) and Closed("cabinet")(sc)
    d.qpos[sc.art_qpos["cabinet"]] = 0.13
    mujoco.mj_forward(m, d)
    assert Open("cabinet")(sc) and not Closed("cabinet")(sc)
    c, R, half = sc.interior("cabinet")
    _set_free(env, "yellow_cube", c + [-0.03, 0, 0.0])
    mujoco.mj_forward(m, d)
    assert In("yellow_cube", "cabinet")(sc) and not In("red_cube", "cabinet")(sc)


def test_expert_geometry_matches_model():
    env = env_for("can_and_milk_in_bin")
    for it in env.items:
        k = "cube" if it.kind.startswith("cube:") else it.kind
        if k in O.KIND_EXTENT:
            lo, hi = env.scene.extent(it.name)
            assert abs(lo[2] - O.KIND_EXTENT[k][0]) < 2e-3 and abs(hi[2] - O.KIND_EXTENT[k][1]) < 2e-3, it.name


@pytest.mark.parametrize("name", NAMES)
def test_expert_solves_one_initial_state(name):
    task, env = SUITE.task(name), env_for(name)
    expert = task.make_expert()
    obs, info = env.reset(options={"init_state": 0})
    expert.reset()
    fresh = task.make_expert()
    for t in range(task.max_steps):
        a = expert.act(obs)
        if t % 7 == 0:      # Markov: an expert that has seen nothing before acts the same on this observation
            fresh.reset()
            np.testing.assert_allclose(fresh.act(obs), a, atol=1e-9, err_msg=f"step {t}")
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break
    assert info["success"] and info["subgoals"] == task.n_subgoals, info


def test_expert_regrasps_a_dropped_object():
    """Knock the expert off its path (open the gripper mid-carry): being Markov, it picks the object up again."""
    name = "cube_and_lemon_on_plate"
    task, env = SUITE.task(name), env_for(name)
    expert = task.make_expert()
    obs, info = env.reset(options={"init_state": 1})
    expert.reset()
    dropped = 0
    for _ in range(task.max_steps):
        a = expert.act(obs)
        if expert.phase == "carry:travel" and dropped < 10:
            a = np.r_[np.zeros(6), -1.0]            # let go for 10 steps
            dropped += 1
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break
    assert dropped == 10 and info["success"], (dropped, info)


def test_reach_action_is_continuous_in_the_hand_position():
    """The grasp approach is a funnel (expert.funnel): sweeping the hand 0.5 mm at a time from beside the object and
    low, up over it and back down, the expert's action never jumps -- unlike a travel / descend / rise switch, whose
    sideways action went from 0 to full speed at the switch (what behaviour cloning could not follow)."""
    name = "cube_and_lemon_on_plate"
    task, env = SUITE.task(name), env_for(name)
    obs, _ = env.reset(options={"init_state": 0})
    ex = task.make_expert()
    ex.act(obs)
    assert ex.phase.startswith("reach")
    from scipy.spatial.transform import Rotation
    from suites.libero_long.expert import DOWN
    g = ex.pos("red_cube") + [0, 0, ex.grasp_offset("red_cube")]
    quat = (Rotation.from_euler("z", ex.grasp_yaw("red_cube")) * DOWN).as_quat()     # hand at the grasp yaw (xyzw)
    path = [g + [0.08 - 0.0005 * i, 0.0, 0.01 + 0.00075 * i] for i in range(160)]    # from beside-and-low to above
    top = path[-1]
    path += [top + [0.0, 0.0, -0.0005 * i] for i in range(1, 200)]                   # then down to 2 cm above
    acts, phases = [], set()
    for p in path:
        o = {"state": obs["state"], "proprio": np.r_[p, quat, 0.04, -0.04].astype(np.float32)}   # fingers open
        acts.append(ex.act(o))
        phases.add(ex.phase)
    jumps = np.abs(np.diff(np.array(acts), axis=0)).max()
    assert {"reach:rise", "reach:descend"} <= phases, phases
    assert jumps < 0.1, jumps


def test_grasp_rotation_does_not_depend_on_the_object_yaw():
    """The grasp yaw is one constant (expert.GRASP_YAW): turning the object to grasp, or a neighbour, to either end of
    the placement range leaves the reach's rotation action as it was; it used to follow the object's yaw through a
    discrete choice among its symmetric grasp yaws, which behaviour cloning got wrong (README)."""
    from scipy.spatial.transform import Rotation
    name = "cube_and_lemon_on_plate"
    task, env = SUITE.task(name), env_for(name)
    obs, _ = env.reset(options={"init_state": 0})
    ex = task.make_expert()
    base = ex.act(obs)
    assert ex.phase.startswith("reach")
    rots = []
    for who in ("red_cube", "blue_cube"):
        for yaw in (-0.25, 0.25):
            st = obs["state"].copy()
            i = 7 * ex.index[who] + 3
            x, y, z, w = Rotation.from_euler("z", yaw).as_quat()
            st[i:i + 4] = (w, x, y, z)
            a = ex.act({**obs, "state": st})
            assert ex.phase.startswith("reach")
            rots.append(a[3:6])
    assert len(rots) == 4 and np.abs(np.array(rots) - base[3:6]).max() < 1e-9


def test_hand_room_keeps_tall_neighbours_out_of_the_hand_footprint():
    """Items marked hand_room (bread and milk in bread_on_plate_and_milk_in_bin) get no item taller than scene.TALL
    inside the hand's footprint at the grasp yaw, on every evaluation initial state. Before the rule (and with a tall
    can among the distractors) the expert's hand came down on the can or the bin in 5 of the first 12 states."""
    from suites.libero_long.scene import HAND_HALF_XY, ROOM_MARGIN, TALL
    name = "bread_on_plate_and_milk_in_bin"
    env = env_for(name)
    scene = env.scene
    roomy = [it.name for it in scene.items if it.hand_room]
    assert roomy == ["bread", "milk"]
    checked = 0
    for i in range(50):
        env.reset(options={"init_state": i})
        for a in roomy:
            pa = scene.body_pos(a)[:2]
            for it in scene.items:
                lo, hi = scene.extent(it.name)
                if it.name == a or hi[2] - lo[2] <= TALL:
                    continue
                r = float(np.linalg.norm(np.maximum(-lo[:2], hi[:2])))
                d = np.abs(scene.body_pos(it.name)[:2] - pa)
                assert np.any(d >= np.array(HAND_HALF_XY) + r + ROOM_MARGIN - 2e-3), (i, a, it.name, d)
                checked += 1
    assert checked >= 50


def test_state_layout_ends_with_object_to_eef_and_old_files_upgrade(tmp_path):
    import h5py
    from suites.libero_long.env import upgrade_demo_file
    name = "open_drawer_and_put_cube_in"
    env = env_for(name)
    obs, _ = env.reset(seed=SUITE.seed(name, "eval", 0))
    layout = SUITE.task(name).meta["state_layout"]
    n = len(SUITE.task(name).meta["objects"])
    st = obs["state"]
    joints = len(layout) - 2 * n                  # layout: n "pos,quat" entries, the joints, n "pos_minus_eef"
    assert joints == 1 and st.shape == (10 * n + joints,)
    pos = st[:7 * n].reshape(n, 7)[:, :3]
    np.testing.assert_allclose(st[-3 * n:].reshape(n, 3), pos - obs["eef_pos"], atol=1e-6)
    # a file written with the old layout (no eef-relative block) is upgraded in place to exactly what the env gives
    path = tmp_path / "old.hdf5"
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        g.attrs["task"] = name
        g.create_dataset("obs/state", data=st[None, :-3 * n])
        g.create_dataset("obs/eef_pos", data=obs["eef_pos"][None])
    assert upgrade_demo_file(path) == 1 and upgrade_demo_file(path) == 0
    with h5py.File(path) as f:
        np.testing.assert_allclose(f["data/demo_0/obs/state"][0], st, atol=1e-6)


def test_object_rows_regroup_the_state_per_object():
    from suites.libero_long.env import OBJECT_COLS
    from suites.libero_long.tasks import KINDS, MAX_ITEMS, TASKS_BY_NAME
    name = "put_cube_in_drawer_and_close"
    env = env_for(name)
    obs, _ = env.reset(seed=SUITE.seed(name, "eval", 3))
    items = TASKS_BY_NAME[name].items
    n, rows, st = len(items), obs["objects"], obs["state"]
    assert rows.shape == (MAX_ITEMS, OBJECT_COLS) and n < MAX_ITEMS and (rows[n:] == 0).all()
    assert [KINDS[int(k)] for k in rows[:n, 0]] == [it.kind for it in items]
    np.testing.assert_allclose(rows[:n, 1:8], st[:7 * n].reshape(n, 7), atol=1e-6)
    np.testing.assert_allclose(rows[:n, 8:11], st[-3 * n:].reshape(n, 3), atol=1e-6)
    joint = [i for i, it in enumerate(items) if it.kind == "cabinet"]
    assert rows[:n, 12].tolist() == [1.0 if i in joint else 0.0 for i in range(n)]
    np.testing.assert_allclose(rows[joint, 11], st[7 * n:7 * n + 1], atol=1e-6)
    assert env.observation_space["objects"].contains(rows)


def test_collect_without_images_records_low_dim_only(tmp_path):
    import h5py
    from suites.collect import collect
    from suites.demos import load_demos
    name, out = "put_cube_in_drawer_and_close", tmp_path / "d.hdf5"
    summary = collect("libero_long", [name], 1, out, progress=False, images=False)
    assert summary[name]["successes"] == 1
    demo = load_demos(out)[0]
    assert "image" not in demo["obs"] and {"state", "objects", "proprio"} <= set(demo["obs"])
    with h5py.File(out, "r") as f:
        assert not f["data"].attrs["images"]
    # the per-object config trains on such a file (a few steps: the pipeline, not the policy)
    import json
    from training import train
    from suites.libero_long.env import OBJECT_COLS
    from suites.libero_long.tasks import MAX_ITEMS
    ck = tmp_path / "obj"
    train.main(["--suite", "libero_long", "--config", "objects", "--data", str(out), "--out", str(ck), "--d-model",
                "32", "--layers", "1", "--heads", "2", "--batch", "8", "--steps", "3", "--eval-every", "3",
                "--save-every", "0", "--threads", "1", "--val-share", "0"])
    cfg = json.loads((ck / "config.json").read_text())["model"]
    assert (cfg["object_slots"], cfg["object_cols"], cfg["state_dim"]) == (MAX_ITEMS, OBJECT_COLS - 1, 0)
    with pytest.raises(ValueError, match="without camera images"):
        collect("libero_long", [name], 2, out, progress=False)


@pytest.mark.parametrize("verbose", ["0", "1"])
def test_robosuite_import_chatter_is_dropped_but_real_warnings_pass(verbose):
    """A fresh interpreter importing the suite's scene prints none of robosuite's five setup warnings, even with
    --verbose (VLA_VERBOSE=1); robosuite's other warnings reach stderr with --verbose only, its errors always."""
    import os
    import subprocess
    import sys
    code = ("import suites.libero_long.scene\n"
            "from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER as L\n"
            "L.warning('a real warning')\n"
            "L.error('a real error')\n")
    err = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "VLA_VERBOSE": verbose}).stderr
    for chatter in ("macro file", "robosuite_models", "mink"):
        assert chatter not in err, err
    assert ("a real warning" in err) == (verbose == "1") and "a real error" in err


def test_camera_pipeline_at_another_frame_size(tmp_path, capsys):
    """issue 27's groundwork end to end: frames collected at --image-size, a conv-encoder camera policy trained with
    random shifts, and the policy asking the runner for environments that render its frame size."""
    import h5py
    import json
    from bench.execution.policy import TokenPolicy
    from bench.execution.worker import _env_kwargs
    from training import train
    from models.checkpoint import load_checkpoint
    from suites import get_suite
    from suites.collect import collect
    from suites.demos import load_demos
    name, out = "put_cube_in_drawer_and_close", tmp_path / "cam.hdf5"
    assert collect("libero_long", [name], 1, out, progress=False, image_size=32, wrist=True)[name]["successes"] == 1
    demo = load_demos(out)[0]["obs"]
    assert demo["image"].shape[1:] == demo["wrist_image"].shape[1:] == (32, 32, 3)
    assert not np.array_equal(demo["image"], demo["wrist_image"])
    with h5py.File(out, "r") as f:
        assert f["data"].attrs["image_size"] == 32 and f["data"].attrs["wrist"]
        render = json.loads(f["data"].attrs["render"])
        assert render["image_size"] == 32 and render["wrist_camera"] == "robot0_eye_in_hand"
        assert render["geom_groups"] == [0] and json.loads(f["data"].attrs["render_ms"])[name] > 0
    # training's loader reads frames straight into one array per key: the same samples as per-demo loading
    from training.data import build_samples, load_samples
    from models.tokenizers import InstructionTokenizer
    keys, itok = ("image", "wrist_image", "proprio"), InstructionTokenizer(max_len=16)
    direct, n = load_samples(f"{out},{out}", 4, itok, keys)
    per_demo = build_samples(load_demos(f"{out},{out}"), 4, itok, keys)
    assert n == 2 and direct.keys() == per_demo.keys()
    assert all(np.array_equal(direct[k], per_demo[k]) for k in direct)
    with pytest.raises(ValueError, match="holds 32 px frames; valid: --image-size 32"):
        collect("libero_long", [name], 2, out, progress=False, image_size=64, wrist=True)
    with pytest.raises(ValueError, match="with the wrist camera; valid: --wrist to resume"):
        collect("libero_long", [name], 2, out, progress=False, image_size=32)
    with pytest.raises(ValueError, match="renders no camera"):
        collect("libero_long", [name], 1, tmp_path / "x.hdf5", progress=False, images=False, image_size=32)
    ck = tmp_path / "cam"
    train.main(["--suite", "libero_long", "--data", str(out), "--out", str(ck), "--d-model", "32", "--layers", "1",
                "--heads", "2", "--batch", "8", "--steps", "3", "--eval-every", "3", "--save-every", "0",
                "--threads", "1", "--val-share", "0", "--image-encoder", "conv", "--aug-shift", "2", "--patch", "16",
                "--obs", "image,wrist_image,proprio", "--aux-objects", "0.5"])
    cfg = json.loads((ck / "config.json").read_text())
    # the perception stage trains on the same file's frames and object rows, and reads them back as the suite's rows
    import torch
    from models.perception import load_perception
    from training.perception import main as perception_main
    assert perception_main(["--data", str(out), "--out", str(tmp_path / "perc"), "--steps", "2", "--batch", "4",
                            "--every", "8", "--val-share", "0", "--threads", "1", "--keypoints", "4", "--width",
                            "8", "--hidden", "16", "--save-every", "0"]) == 0
    perc = load_perception(tmp_path / "perc")
    assert perc.cfg["instructions"] == [load_demos(out)[0]["instruction"]] and perc.cfg["image_size"] == 32
    # --slot-maps from it: the agent camera its image-plane targets were projected through is the suite's aimed one
    from suites.libero_long.camera import AGENTVIEW_FOVY, AGENTVIEW_LOOKAT, AGENTVIEW_POS
    assert perception_main(["--data", str(out), "--out", str(tmp_path / "slots"), "--steps", "2", "--batch", "4",
                            "--every", "8", "--val-share", "0", "--threads", "1", "--keypoints", "4", "--width",
                            "8", "--hidden", "16", "--save-every", "0", "--slot-maps", "--init",
                            str(tmp_path / "perc"), "--lr-new", "1e-3"]) == 0
    slots = load_perception(tmp_path / "slots")
    assert slots.cfg["agent_camera"] == {"pos": list(AGENTVIEW_POS), "lookat": list(AGENTVIEW_LOOKAT),
                                         "fovy": AGENTVIEW_FOVY}
    assert slots.agent.slot_maps is not None and slots.slot_maps
    kinds = load_demos(out)[0]["obs"]["objects"][0, :, 0]
    rows = perc.rows(*(torch.from_numpy(demo[k][:2]) for k in ("image", "wrist_image", "proprio")),
                     torch.zeros(2, dtype=torch.long))
    assert rows[:, :, 0].tolist() == [kinds.tolist()] * 2
    # a policy trained on the rows the stage perceives: the stage rides inside it, frozen
    train.main(["--suite", "libero_long", "--data", str(out), "--out", str(tmp_path / "seen"), "--d-model", "32",
                "--layers", "1", "--heads", "2", "--batch", "8", "--steps", "2", "--eval-every", "2",
                "--save-every", "0", "--threads", "1", "--val-share", "0", "--obs", "objects,proprio",
                "--perceive", str(tmp_path / "perc")])
    # image tokens added to it (--init of a policy without cameras): its weights carried over, the positions
    # after the new tokens moved with them, the camera encoders starting at zero
    train.main(["--suite", "libero_long", "--data", str(out), "--out", str(tmp_path / "seen_img"), "--d-model", "32",
                "--layers", "1", "--heads", "2", "--batch", "8", "--steps", "1", "--eval-every", "1", "--lr", "1e-12",
                "--save-every", "0", "--threads", "1", "--val-share", "0", "--obs", "objects,proprio,image,wrist_image",
                "--image-encoder", "conv", "--patch", "16", "--perceive", str(tmp_path / "perc"),
                "--init", str(tmp_path / "seen")])
    from safetensors.torch import load_file
    w0, w1 = load_file(str(tmp_path / "seen/model.safetensors")), load_file(str(tmp_path / "seen_img/model.safetensors"))
    at, n = load_checkpoint(tmp_path / "seen")[0].cfg.perception.stop, 2 * (32 // 16) ** 2
    assert all(torch.allclose(w0[k], w1[k], atol=1e-6) for k in w0 if k != "pos_emb.weight")
    assert torch.allclose(w0["pos_emb.weight"][:at], w1["pos_emb.weight"][:at], atol=1e-6)
    assert torch.allclose(w0["pos_emb.weight"][at:], w1["pos_emb.weight"][at + n:], atol=1e-6)
    assert w1["image_conv.proj.weight"].abs().max() < 1e-6 and w1["wrist_conv.proj.weight"].abs().max() < 1e-6
    img = json.loads((tmp_path / "seen_img/config.json").read_text())["record"]["init_from"]
    assert img["cameras_added"] == n and img["path"] == str(tmp_path / "seen")
    # it reads frames for both its image tokens and its stage; FastV prunes its pixels, not its object tokens
    from decoders import get_decoder
    m, atok, itok = load_checkpoint(tmp_path / "seen_img")[:3]
    assert m.visual == slice(at, at + n) and m.perception.stop == at + n
    pol = TokenPolicy(m, atok, itok, "ar")
    assert pol.keys == ["proprio", "image", "wrist_image"] and pol.env_kwargs == {"image_size": 32, "wrist": True}
    pre = {"instruction": torch.as_tensor(np.stack([itok.encode(load_demos(out)[0]["instruction"])])),
           **{k: torch.from_numpy(demo[k][:1]) for k in ("image", "wrist_image")},
           "proprio": torch.from_numpy(demo["proprio"][:1]).float()}
    assert get_decoder("ar").run(m, pre)[0].tokens.shape == (1, m.tokens_per_chunk)
    from decoders.fastv import prune_select
    keep = prune_select(m.visual, 0.5)(torch.rand(1, m.cfg.prefix_len))[0].tolist()
    assert len(keep) == m.cfg.prefix_len - n // 2 and set(range(at)) <= set(keep)     # every object token kept
    bad = ["--suite", "libero_long", "--data", str(out), "--out", str(tmp_path / "bad"), "--steps", "1"]
    capsys.readouterr()
    assert train.main([*bad, "--obs", "objects,proprio,image", "--val-share", "0", "--layers", "1", "--heads", "2",
                       "--d-model", "16", "--perceive", str(tmp_path / "perc"), "--init", str(tmp_path / "seen")]) == 2
    assert "d_model 32 there vs 16 here" in capsys.readouterr().err     # other changes than cameras are refused
    assert train.main([*bad, "--obs", "proprio", "--perceive", str(tmp_path / "perc")]) == 2
    assert "--perceive fills the object rows" in capsys.readouterr().err
    assert train.main([*bad, "--obs", "objects,proprio", "--perceive", str(tmp_path / "none")]) == 2
    assert "perception.json missing" in capsys.readouterr().err
    seen = load_checkpoint(tmp_path / "seen")[0]
    assert seen.cfg.perceive == perc.cfg and seen.cfg.frames == {"image": 32, "wrist_image": 32}
    assert all(torch.equal(v, perc.state_dict()[k]) for k, v in seen.perceive.state_dict().items())
    assert cfg["record"]["hyper"]["aux_objects"] == 0.5 and "aux_objects_loss" in cfg["record"]["history"][-1]
    assert cfg["model"]["object_slots"] == 0                  # the probe's target is not the policy's input
    # with the probe, an interrupted training resumes bit for bit too (its weights are in the training state)
    common = ["--suite", "libero_long", "--data", str(out), "--d-model", "32", "--layers", "1", "--heads", "2",
              "--batch", "8", "--steps", "4", "--eval-every", "2", "--save-every", "2", "--threads", "1",
              "--val-share", "0", "--obs", "image,proprio", "--aux-objects", "1", "--state", str(tmp_path / "s.pt")]
    train.main([*common, "--out", str(tmp_path / "full")])
    train.main([*common, "--out", str(tmp_path / "resumed"), "--resume"])
    a, b = load_file(str(tmp_path / "full/model.safetensors")), load_file(str(tmp_path / "resumed/model.safetensors"))
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a) and not any("probe" in k for k in a)
    assert (cfg["model"]["image_size"], cfg["model"]["wrist_size"], cfg["model"]["image_encoder"]) == (32, 32, "conv")
    assert cfg["model"]["patch"] == cfg["record"]["hyper"]["patch"] == 16
    assert cfg["record"]["render"][str(out)]["render"] == render          # the checkpoint says how its frames were made
    assert cfg["record"]["hyper"]["aug_shift"] == 2
    model, atok, itok, _ = load_checkpoint(ck)
    policy = TokenPolicy(model, atok, itok, "jacobi")
    task = get_suite("libero_long").task(name)
    env = task.make_env(**_env_kwargs(policy))
    try:
        obs, _ = env.reset(seed=0)
        policy.reset(task)
        assert policy.env_kwargs == {"image_size": 32, "wrist": True}
        assert obs["image"].shape == obs["wrist_image"].shape == (32, 32, 3) and policy.act(obs).shape[-1] == 7
        from bench.execution.rollout import run_episode
        row, decodes = run_episode(env, policy, task, seed=1, max_steps=6)
        # the run records the frames rendered and their median cost: two cameras at each of the 2 decodes
        assert row["frames"] == 2 * len(decodes) == 4 and row["render_ms"] > 0
    finally:
        env.close()
    assert train.main(["--suite", "libero_long", "--config", "objects", "--data", str(out), "--out",
                       str(tmp_path / "y"), "--aug-shift", "2"]) == 2
    assert "--aug-shift needs the camera" in capsys.readouterr().err
