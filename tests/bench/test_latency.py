"""Issue 46, latency in the loop: the control clock (bench/execution/latency.py) in the plain runner, the lockstep
loop and the pool. A fake slow policy whose delay is known gives the stale / hold / replaced counts worked out by
hand; async at zero latency is sync episode for episode; a profile gives the same episodes run to run, at --workers
1 and 2 and at --batch-envs 2; every bad input is refused in one line. Counts and correctness only, no timing."""
import json
import math
import re
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from bench import run as bench_run
from bench.execution.latency import PROFILES_FILE, Clock, check_clock, load_profiles, make_clock
from bench.execution.rollout import run_episode
from bench.report import latency as latency_report
from bench.tools import latency_sweep
from suites import get_suite
from suites.base import Suite

LINE = re.compile(r"^error: \S.* — valid: \S.*$")
H100 = "openvla-7b-h100"
EPISODE = ["method", "task", "episode"]
CLOCK_COLUMNS = ["delay_steps", "hold_steps", "stale_dropped", "superseded", "executed"]


# --- a fake world and a fake slow policy -------------------------------------------------------------------------

class Recorder:
    """An environment that records the actions it is given and never ends an episode by itself."""

    def reset(self, seed=None, **kw):
        self.actions = []
        return {"state": np.zeros(2, np.float32)}, {}

    def step(self, a):
        self.actions.append(np.asarray(a, dtype=np.float32).copy())
        return {"state": np.zeros(2, np.float32)}, 0.0, False, False, {"success": False, "subgoals": 0}


class Slow:
    """Chunks of `length` actions (call c, position i) = (c + 1, i, 0, gripper 1); call c "takes" latencies[c % k]
    seconds, as its record says: the measured latency model reads exactly that."""
    name, needs_image = "slow", False

    def __init__(self, length: int, latencies):
        self.length, self.latencies, self.last, self.calls = length, list(latencies), None, 0

    def reset(self, task, episode_seed=0):
        self.calls = 0

    def act(self, obs):
        c = self.calls
        self.calls += 1
        self.last = {"latency_s": self.latencies[c % len(self.latencies)], "tokens": 4, "actions": self.length,
                     "iterations": 3}
        return np.array([[c + 1, i, 0, 1.0] for i in range(self.length)], dtype=np.float32)


FAKE_SUITE = Suite(name="fake", action_dim=4, tasks={}, control_hz=10.0, hold_dims=(3,), rest=(-1.0,))
TASK = SimpleNamespace(name="t", instruction="do it", max_steps=20, n_subgoals=1)


def clock(execution="async", align="start", scale=1.0) -> Clock:
    return make_clock({"latency": "measured", "scale": scale, "execution": execution, "align": align,
                       "control_hz": 10.0, "profile": None}, FAKE_SUITE)


def roll(length, latencies, max_steps, **kw):
    env, policy = Recorder(), Slow(length, latencies)
    ep, decs = run_episode(env, policy, TASK, seed=0, max_steps=max_steps, clock=clock(**kw))
    assert ep["error"] is None, ep["error"]
    return ep, decs, env.actions


def col(decs, key):
    return [d[key] for d in decs]


def kinds(actions):
    """'h' for a hold (zero motion), else (call, position) of the chunk action executed."""
    return ["h" if a[0] == 0 else (int(a[0]) - 1, int(a[1])) for a in actions]


def test_async_start_waits_once_then_overlaps():
    """d = ceil(0.25 s x 10 Hz) = 3 < chunk 4: after the first call's 3 hold steps each next call is issued with 3
    actions left, so its chunk arrives as they run out: every chunk whole, no hold, nothing dropped or replaced."""
    ep, decs, actions = roll(4, [0.25], 20, align="start")
    assert col(decs, "step") == [0, 4, 8, 12, 16]
    assert col(decs, "delay_steps") == [3] * 5
    assert col(decs, "hold_steps") == [3, 0, 0, 0, 0]
    assert col(decs, "stale_dropped") == [0] * 5 and col(decs, "superseded") == [0] * 5
    assert col(decs, "executed") == [4, 4, 4, 4, 1]
    assert kinds(actions) == ["h"] * 3 + [(c, i) for c in range(4) for i in range(4)] + [(4, 0)]
    assert all(a[3] == -1.0 for a in actions[:3])          # before any action the gripper is at rest (open)
    assert (ep["hold_steps"], ep["stale_dropped"], ep["control_hz"]) == (3, 0, 10.0)
    assert ep["task_time_s"] == pytest.approx(20 / 10) and ep["inference_s"] == pytest.approx(5 * 0.25)


def test_async_time_aligned_drops_the_stale_actions():
    """--align time: each chunk's first d = 3 actions are dropped; one action left, so the next call goes out at
    once and the arm holds d - 1 = 2 steps per call, keeping the gripper as last commanded."""
    ep, decs, actions = roll(4, [0.25], 20, align="time")
    assert col(decs, "step") == [0, 3, 6, 9, 12, 15, 18]
    assert col(decs, "stale_dropped") == [3, 3, 3, 3, 3, 3, 0]          # the last call's chunk never arrived
    assert col(decs, "hold_steps") == [3, 2, 2, 2, 2, 2, 1]
    assert col(decs, "executed") == [1, 1, 1, 1, 1, 1, 0]
    assert kinds(actions) == ["h"] * 3 + [k for c in range(6) for k in ((c, 3), "h", "h")][:17]
    assert actions[4][3] == 1.0                        # a hold after an executed action keeps its gripper
    assert (ep["hold_steps"], ep["stale_dropped"]) == (14, 18)


def test_a_delay_longer_than_the_chunk_leaves_the_arm_holding():
    _, decs, actions = roll(2, [0.25], 12, align="time")
    assert col(decs, "step") == [0, 3, 6, 9] and col(decs, "stale_dropped") == [2, 2, 2, 0]
    assert col(decs, "executed") == [0] * 4 and kinds(actions) == ["h"] * 12
    assert all(a.tolist() == [0, 0, 0, -1.0] for a in actions)


def test_an_early_chunk_replaces_the_rest_of_the_previous_one():
    """Delays 3, 1, 3 steps: the second call is issued with 3 actions left (the first's delay) and is back after 1,
    so 2 actions of the first chunk are replaced; the third, issued with 1 left, keeps the arm waiting 2 steps."""
    _, decs, actions = roll(4, [0.25, 0.05], 12, align="start")
    assert col(decs, "delay_steps") == [3, 1, 3]
    assert col(decs, "superseded") == [0, 2, 0]
    assert col(decs, "hold_steps") == [3, 0, 2]
    assert col(decs, "executed") == [2, 4, 1]
    assert kinds(actions) == ["h"] * 3 + [(0, 0), (0, 1)] + [(1, i) for i in range(4)] + ["h", "h", (2, 0)]


def test_sync_with_a_clock_waits_and_adds_the_calls_to_the_task_time():
    ep, decs, actions = roll(4, [0.25], 10, execution="sync")
    _, _, plain = run_and_actions(4, 10)
    assert [a.tolist() for a in actions] == [a.tolist() for a in plain]      # the same episode as without a clock
    assert col(decs, "delay_steps") == [3, 3, 3] and col(decs, "hold_steps") == [0, 0, 0]
    assert ep["task_time_s"] == pytest.approx(10 / 10 + 3 * 0.25) and ep["hold_steps"] == 0


def run_and_actions(length, max_steps):
    env, policy = Recorder(), Slow(length, [0.25])
    ep, decs = run_episode(env, policy, TASK, seed=0, max_steps=max_steps)
    return ep, decs, env.actions


@pytest.mark.parametrize("align", ["start", "time"])
def test_async_at_zero_latency_is_the_plain_episode(align):
    _, decs, actions = roll(4, [0.25], 18, align=align, scale=0.0)
    plain_ep, plain_decs, plain = run_and_actions(4, 18)
    assert [a.tolist() for a in actions] == [a.tolist() for a in plain]
    assert col(decs, "step") == col(plain_decs, "step") and col(decs, "delay_steps") == [0] * len(decs)
    assert "delay_steps" not in plain_decs[0] and "task_time_s" not in plain_ep     # no clock: today's rows


def test_the_rounding_counts_an_exact_product_as_that_integer():
    c = clock()
    assert [c.steps(s) for s in (0.0, 1e-6, 0.1, 0.1000001, 0.3)] == [0, 1, 1, 2, 3]   # 0.1 x 10 is 1, not 2
    assert make_clock(None, FAKE_SUITE) is None


# --- profiles ----------------------------------------------------------------------------------------------------

def test_profiles_cost_what_each_decoder_ran():
    p = load_profiles()[H100]
    pre, step, block, fused = p.prefill_s, p.step_s, p.block_s, p.fused_s
    assert p.call_s("ar", {"tokens": 16, "iterations": 15}) == pytest.approx(pre + 15 * step)
    assert p.call_s("jacobi", {"tokens": 16, "iterations": 5}) == pytest.approx(pre + 5 * block)
    assert p.call_s("early_exit", {"tokens": 16, "iterations": 1}) == pytest.approx(pre + block)
    assert p.call_s("one_forward", {"tokens": 16, "iterations": 1}) == pytest.approx(pre + fused)
    assert p.call_s("one_forward", {"tokens": 16, "iterations": 3}) == pytest.approx(pre + fused + 2 * block)
    spec = {"tokens": 16, "iterations": 2, "extra": {"draft_passes": 2}}
    assert p.call_s("speculative", spec) == pytest.approx(pre + fused + block + (pre + fused + block))
    assert p.call_s(None, {"tokens": 0}) == 0.0 and p.call_s("ar", {"tokens": 0}) == 0.0     # expert, random


def test_the_h100_profile_reproduces_the_published_ar_calls():
    """CEED-VLA's README: OpenVLA AR at 51.0 tok/s for 7 tokens and 54.3 tok/s for 21 (prefill included)."""
    p = load_profiles()[H100]
    assert 7 / p.call_s("ar", {"tokens": 7, "iterations": 6}) == pytest.approx(51.0, rel=1e-4)
    assert 21 / p.call_s("ar", {"tokens": 21, "iterations": 20}) == pytest.approx(54.3, rel=1e-4)
    rtx = load_profiles()["openvla-7b-rtx4090"]
    assert 1 / rtx.call_s("ar", {"tokens": 7, "iterations": 6}) == pytest.approx(6.0, rel=1e-4)   # OpenVLA's 6 Hz


def test_every_shipped_profile_says_where_it_comes_from():
    table = json.loads(PROFILES_FILE.read_text())
    assert {H100, "openvla-7b-rtx4090", "openvla-7b-rtx4090-users"} <= set(table)
    assert any(e.get("suite") == "metaworld" for e in table.values())          # one calibrated on this machine
    for name, p in load_profiles().items():
        assert len(p.source) > 80, name
        assert min(p.prefill_s, p.step_s, p.block_s, p.fused_s, p.overhead_s) >= 0 and p.draft_scale > 0, name


def test_suites_carry_their_control_rate_and_hold():
    mw = get_suite("metaworld")
    env = mw.task("reach").make_env()
    assert mw.control_hz == pytest.approx(1 / env._env.dt) == 80.0       # frame skip 5 x 2.5 ms
    assert mw.hold_action(None).tolist() == [0, 0, 0, -1] and mw.hold_action([0.3, 0.1, -0.2, 1]).tolist()[3] == 1
    from suites.libero_long.scene import CONTROL_HZ  # robosuite: about 1 s, only for this check
    lib = get_suite("libero_long")
    assert lib.control_hz == CONTROL_HZ == 20 and lib.hold_action(None).tolist() == [0] * 6 + [-1]


# --- through the runner: plain, batched, pool ----------------------------------------------------------------------

def run(out, *args, methods=None, tiny=None):
    return bench_run.main(["--suite", "metaworld", "--no-plots", "--tasks", "reach", "--episodes", "2",
                           "--out", str(out), "--methods", *(methods or [f"jacobi(init=prev)@{tiny}"]), *args])


def outcomes(folder) -> list:
    eps = pd.read_parquet(folder / "episodes.parquet")
    assert eps["error"].isna().all()
    return eps[[*EPISODE, "seed", "steps", "success", "decode_rows"]].sort_values(EPISODE).values.tolist()


def calls(folder, extra=()) -> list:
    decs = pd.read_parquet(folder / "decodes.parquet").sort_values([*EPISODE, "step"])
    return [tuple(r[:-1]) + (tuple(r[-1]),) for r in decs[[*EPISODE, "step", "iterations", *extra,
                                                            "token_ids"]].itertuples(index=False)]


@pytest.mark.parametrize("align", ["start", "time"])
def test_cli_async_at_zero_latency_equals_sync(tiny_ckpt, tmp_path, align):
    assert run(tmp_path / "sync", "--workers", "1", tiny=tiny_ckpt) == 0
    assert run(tmp_path / "async", "--workers", "1", "--latency", "measured", "--latency-scale", "0",
               "--execution", "async", "--align", align, tiny=tiny_ckpt) == 0
    assert outcomes(tmp_path / "async") == outcomes(tmp_path / "sync")
    assert calls(tmp_path / "async") == calls(tmp_path / "sync")
    decs = pd.read_parquet(tmp_path / "async" / "decodes.parquet")
    assert (decs["delay_steps"] == 0).all() and (decs["hold_steps"] == 0).all()


@pytest.fixture(scope="module")
def profiled(tiny_ckpt, tmp_path_factory):
    """One profile run (async, time-aligned, three decoders of other pass counts) at --workers 1."""
    out = tmp_path_factory.mktemp("profiled") / "first"
    methods = [f"ar@{tiny_ckpt}", f"jacobi@{tiny_ckpt}", f"one_forward@{tiny_ckpt}"]
    assert run(out, "--workers", "1", "--latency", f"profile:{H100}", "--execution", "async", "--align", "time",
               methods=methods) == 0
    return out, methods


def test_profile_delays_follow_the_passes(profiled):
    out, _ = profiled
    decs = pd.read_parquet(out / "decodes.parquet")
    p = load_profiles()[H100]
    for method, dec in (("ar@tiny", "ar"), ("jacobi@tiny", "jacobi"), ("one_forward@tiny", "one_forward")):
        d = decs[decs["method"] == method]
        want = [math.ceil(round(80 * p.call_s(dec, {"tokens": 16, "iterations": it}), 9)) for it in d["iterations"]]
        assert d["delay_steps"].tolist() == want, method
    assert decs.loc[decs["method"] == "ar@tiny", "delay_steps"].eq(24).all()     # 30.3 + 15 x 17.8 ms at 80 Hz
    eps = pd.read_parquet(out / "episodes.parquet")
    assert (eps["task_time_s"] == eps["steps"] / 80).all() and (eps["hold_steps"] > 0).all()
    text = (out / "summary.md").read_text()
    assert "In the loop: latency profile:openvla-7b-h100, control 80 Hz" in text and "hold steps / episode" in text
    assert "delay_steps" in pd.read_csv(out / "summary.csv")


@pytest.mark.parametrize("setting", [["--workers", "1"], ["--workers", "2"], ["--workers", "1", "--batch-envs", "2"]],
                         ids=["again", "workers2", "batch2"])
def test_a_profile_gives_the_same_episodes(profiled, tmp_path, setting):
    first, methods = profiled
    out = tmp_path / "run"
    assert run(out, *setting, "--latency", f"profile:{H100}", "--execution", "async", "--align", "time",
               methods=methods) == 0
    assert outcomes(out) == outcomes(first)
    assert calls(out, CLOCK_COLUMNS) == calls(first, CLOCK_COLUMNS)


# --- bad input -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("args,needle", [
    (["--latency", "fast"], "--latency fast is unknown — valid: none, measured, profile:NAME"),
    (["--latency", "profile:nope"], "--latency profile:nope: no such profile — valid: profile:openvla-7b-h100"),
    (["--latency", "profile"], "--latency profile is unknown"),
    (["--latency", "measured", "--latency-scale", "-1"], "--latency-scale -1 is out of range — valid: a number >= 0"),
    (["--latency", "measured", "--latency-scale", "nan"], "--latency-scale 'nan' is not a number"),
    (["--execution", "async"], "--execution async with --latency none"),
    (["--execution", "later"], "--execution 'later' is not a choice — valid: sync, async"),
    (["--latency", "measured", "--align", "time"], "--align time with --execution sync would be ignored"),
    (["--latency", "measured", "--execution", "async", "--align", "late"], "--align 'late' is not a choice"),
    (["--align", "time"], "--align without --execution async would be ignored"),
    (["--latency-scale", "2"], "--latency-scale without --latency would be ignored"),
    (["--control-hz", "50"], "--control-hz without --latency would be ignored"),
    (["--latency", "measured", "--control-hz", "0"], "--control-hz 0 is out of range — valid: a number > 0"),
    (["--latency", "profile:cpu-epyc2-libero_long"], "was calibrated on suite libero_long's models, not metaworld's"),
])
def test_bad_latency_input_is_refused_in_one_line(tiny_ckpt, tmp_path, capsys, args, needle):
    out = tmp_path / "run"
    assert run(out, "--workers", "1", *args, tiny=tiny_ckpt) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and LINE.match(err) and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_resume_under_another_clock_is_refused(profiled, tmp_path, capsys):
    first, methods = profiled
    before = (first / "episodes.jsonl").read_bytes()
    assert run(first, "--workers", "1", "--resume", "--latency", "measured", "--execution", "async",
               methods=methods) == 2
    err = capsys.readouterr().err.strip()
    assert "--resume with another latency model or execution" in err and f"--latency profile:{H100}" in err
    assert LINE.match(err) and (first / "episodes.jsonl").read_bytes() == before


def test_check_clock_without_a_suite_rate_asks_for_one():
    bare = Suite(name="bare", action_dim=2, tasks={})
    with pytest.raises(ValueError, match="suite bare has no control rate of its own; valid: --control-hz F"):
        check_clock("measured", None, "sync", None, None, bare)
    assert check_clock("measured", None, "sync", None, 25.0, bare)["control_hz"] == 25.0


# --- the sweep and its report --------------------------------------------------------------------------------------

def test_sweep_writes_points_table_and_plot(tiny_ckpt, tmp_path):
    out = tmp_path / "sweep"
    methods = [f"ar@{tiny_ckpt}", f"one_forward@{tiny_ckpt}"]
    args = ["--suite", "metaworld", "--methods", *methods, "--profiles", H100, "--scales", "0", "1",
            "--tasks", "reach", "--episodes", "1", "--workers", "1", "--out", str(out)]
    assert latency_sweep.main(args) == 0
    assert json.loads((out / "sweep.json").read_text())["points"] == [f"{H100}_x0", f"{H100}_x1"]
    t = pd.read_csv(out / "latency.csv")
    assert t[["point", "method"]].values.tolist() == [[f"{H100}_x{s}", m] for s in (0, 1)
                                                      for m in ("ar@tiny", "one_forward@tiny")]
    assert t.loc[t["point"] == f"{H100}_x0", "delay_steps"].eq(0).all()
    assert (t.loc[t["point"] == f"{H100}_x1", "delay_steps"] > 0).all()
    assert t.loc[t["method"] == "one_forward@tiny", "vs_ref_pairs"].eq(1).all()    # paired on the same episode
    text = (out / "latency.md").read_text()
    assert "vs ar@tiny" in text and "Source: OpenVLA-7B on one H100" in text
    assert (out / "latency.png").stat().st_size > 0
    assert latency_sweep.main(args) == 0              # again: every point complete, kept; the report rewritten


@pytest.mark.parametrize("args,needle", [
    (["--profiles", "nope"], "--latency profile:nope: no such profile"),
    (["--scales", "-0.5"], "--scales -0.5 is out of range — valid: a number >= 0"),
    (["--scales", "1", "1"], "repeats a value"),
    (["--execution", "async", "--align", "sideways"], "--align 'sideways' is not a choice"),
    (["--reference", "jacobi@teacher"], "--reference jacobi@teacher is not among the methods"),
    (["--methods", "nosuch@teacher"], "nosuch"),
])
def test_bad_sweep_input_is_refused_in_one_line(tmp_path, capsys, args, needle):
    out = tmp_path / "sweep"
    assert latency_sweep.main(["--suite", "metaworld", "--tasks", "reach", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and LINE.match(err) and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_bad_report_and_calibration_input_is_refused(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert latency_report.main([str(tmp_path / "empty")]) == 2
    assert "holds no run folders" in capsys.readouterr().err
    assert latency_sweep.main(["--calibrate", str(tmp_path / "empty")]) == 2
    assert "no episodes.parquet there" in capsys.readouterr().err


def test_the_zero_latency_point_runs_once_for_several_profiles():
    a = latency_sweep.parse_args(["--profiles", H100, "openvla-7b-rtx4090", "measured", "--scales", "0", "1"])
    names = [(name, lat, s) for name, lat, s in latency_sweep.plan(a, get_suite("metaworld"))]
    assert names == [(f"{H100}_x0", f"profile:{H100}", 0.0), (f"{H100}_x1", f"profile:{H100}", 1.0),
                     ("openvla-7b-rtx4090_x1", "profile:openvla-7b-rtx4090", 1.0), ("measured_x1", "measured", 1.0)]
