"""DAgger collection (training/dagger.py): who drives, what is recorded, resume and refusals (~20 s)."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

pytest.importorskip("robosuite")

from training.dagger import dagger, drive_episode, relabel
from suites.demos import load_demos
from suites.libero_long import make_suite

SUITE = make_suite()
TASK = "open_drawer_and_put_cube_in"


class Scripted:
    """A policy returning a fixed chunk of actions, counting its calls."""
    chunk = 4

    def __init__(self, action):
        self.action, self.calls = np.asarray(action, np.float32), 0

    def reset(self, task, seed=0):
        pass

    def act(self, obs):
        self.calls += 1
        return np.repeat(self.action[None], self.chunk, 0)


@pytest.fixture(scope="module")
def env():
    e = SUITE.task(TASK).make_env(use_image=False)
    yield e
    e.close()


def test_beta_one_is_the_expert_and_beta_zero_the_policy(env):
    task = SUITE.task(TASK)
    seed = SUITE.seed(TASK, "demo", 0)
    pol = Scripted(np.zeros(7))
    obs_l, lab_l, _, st = drive_episode(env, task.make_expert(), pol, task, seed, 1.0, np.random.default_rng(0))
    assert pol.calls == 0 and st["policy_share"] == 0.0 and st["success"]     # the expert alone solves it
    # with beta = 1 the labels were executed, so replaying them reproduces the observations
    env.reset(seed=seed)
    for o, a in zip(obs_l[1:], lab_l[:-1]):
        o2, *_ = env.step(a)
        np.testing.assert_allclose(o2["state"], o["state"], atol=1e-6)

    pol = Scripted([0, 0, 1.0, 0, 0, 0, -1])          # the policy only rises: never succeeds, expert still labels
    obs_l, lab_l, _, st = drive_episode(env, task.make_expert(), pol, task, seed, 0.0, np.random.default_rng(0))
    assert st["policy_share"] == 1.0 and not st["success"] and len(lab_l) == task.max_steps
    assert pol.calls == task.max_steps // pol.chunk
    ex = task.make_expert()
    for t in (0, 100, 519):                              # labels are the (Markov) expert's action on that observation
        np.testing.assert_allclose(lab_l[t], ex.act(obs_l[t]), atol=1e-6)
    assert st["expert_disagreement"] > 0.5


def test_file_loads_as_demos_resumes_and_refuses_another_run(tmp_path):
    out = tmp_path / "dg.hdf5"
    s = dagger("libero_long", "teacher", 1, 0.5, str(out), 2000, [TASK], progress=False)
    assert s["tasks"][TASK]["episodes"] == 1
    demos = load_demos(out)
    assert len(demos) == 1 and demos[0]["task"] == TASK and demos[0]["seed"] == SUITE.seed(TASK, "demo", 2000)
    assert len(demos[0]["actions"]) == len(demos[0]["obs"]["state"])
    again = dagger("libero_long", "teacher", 1, 0.5, str(out), 2000, [TASK], progress=False)
    assert again["tasks"][TASK]["episodes"] == 1                 # nothing collected twice
    # the expert is Markov, so relabelling a file it labelled changes nothing, and the source stays as it was
    r = relabel("libero_long", str(out), str(tmp_path / "re.hdf5"), progress=False)
    assert r["steps"] == len(demos[0]["actions"]) and r["changed_share"] == 0.0
    np.testing.assert_array_equal(load_demos(tmp_path / "re.hdf5")[0]["actions"], demos[0]["actions"])
    with pytest.raises(ValueError, match="other than the source"):
        relabel("libero_long", str(out), str(out), progress=False)
    with pytest.raises(FileNotFoundError):
        relabel("libero_long", str(tmp_path / "none.hdf5"), str(tmp_path / "z.hdf5"), progress=False)
    with pytest.raises(ValueError, match="another DAgger run"):
        dagger("libero_long", "teacher", 1, 0.25, str(out), 2000, [TASK], progress=False)
    with pytest.raises(ValueError, match="beta"):
        dagger("libero_long", "teacher", 1, 1.5, str(tmp_path / "x.hdf5"), 2000, [TASK], progress=False)
    with pytest.raises(KeyError):
        dagger("libero_long", "teacher", 1, 0.5, str(tmp_path / "y.hdf5"), 2000, ["no_such_task"],
               progress=False)


def test_runs_on_a_suite_without_images(tmp_path):
    """Meta-World's envs take no camera option (training.dagger once passed LIBERO's use_image to every suite)."""
    out = tmp_path / "mw.hdf5"
    s = dagger("metaworld", "teacher", 1, 0.0, str(out), 2000, ["reach"], progress=False)
    d = load_demos(out)
    assert s["tasks"]["reach"]["episodes"] == 1 and len(d) == 1 and d[0]["task"] == "reach"
    assert len(d[0]["actions"]) == len(d[0]["obs"]["state"]) > 0
