"""The CLI end to end on Meta-World with a tiny checkpoint trained here (CI needs no dataset and no shipped model)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from bench import run as bench_run
from bench.execution.trace import entity_paths

ROOT = Path(__file__).resolve().parents[2]


def run(args, **kw):
    return bench_run.main(["--suite", "metaworld", "--workers", "1", "--no-plots", *args], **kw)


def test_cli_two_tasks_two_episodes_with_trace_and_check_ar(tiny_ckpt, tmp_path):
    out = tmp_path / "run"
    rc = run(["--decoder", "jacobi", "--model", str(tiny_ckpt), "--tasks", "reach,push", "--episodes", "2",
              "--out", str(out), "--trace", "--check-ar"])
    assert rc == 0
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    assert sorted(zip(eps.task, eps.episode)) == [("push", 0), ("push", 1), ("reach", 0), ("reach", 1)]
    for col in ("suite", "task", "episode", "seed", "decoder", "sigma", "model", "success", "subgoals", "steps",
                "wall_s", "error"):
        assert col in eps
    for col in ("task", "episode", "step", "latency_s", "prefill_s", "tokens", "iterations", "fixed_tokens", "fixed_by_input",
                "fast_forward", "agreement_ar", "action_l1_ar"):
        assert col in decs
    assert (decs["agreement_ar"] == 1.0).all()          # Jacobi reproduces AR on every prefix of the run
    assert (decs["action_l1_ar"] == 0.0).all()
    assert (decs["iterations"] <= 16).all() and (decs["tokens"] == 16).all()
    calls = decs.groupby(["task", "episode"]).size()
    steps = eps.set_index(["task", "episode"])["steps"].loc[calls.index]
    assert ((steps <= 4 * calls) & (steps > 4 * (calls - 1))).all()   # one call per 4-action chunk
    meta = json.loads((out / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["environment"]["git_revision"]
    from bench.report.summary import DEFINITIONS                     # docs/metrics.md's list, verbatim under the table
    assert DEFINITIONS in (out / "summary.md").read_text()
    assert len(pd.read_csv(out / "summary.csv")) == 1
    rrd = sorted((out / "traces").rglob("*.rrd"))
    assert len(rrd) == 4
    paths = entity_paths(rrd[0])
    for p in ("/instruction", "/action", "/world/eef", "/world/eef_path", "/decode/iterations",
              "/decode/latency_ms", "/decode/fixed_tokens", "/decode/fixed_by_input", "/decode/jacobi_trajectory"):
        assert p in paths, (p, paths)


def test_metaworld_env_ids_are_task_aliases(tiny_ckpt, tmp_path):
    out = tmp_path / "run"
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--tasks", "push-v3", "--episodes", "1",
                "--out", str(out)]) == 0
    assert pd.read_parquet(out / "episodes.parquet").task.tolist() == ["push"]   # rows use the task's own name


def test_every_run_measures_the_ceiling_and_draws_the_frontier(tiny_ckpt, tmp_path):
    out = tmp_path / "ceiling"
    methods = [f"ar@{tiny_ckpt}", f"early_exit(sigma=1)@{tiny_ckpt}", f"one_forward@{tiny_ckpt}"]
    assert bench_run.main(["--suite", "metaworld", "--workers", "1", "--tasks", "reach", "--episodes", "1",
                           "--out", str(out), "--methods", *methods]) == 0
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    for col in ("calib_prefill_s", "calib_step_s", "calib_block_s"):
        assert (eps[col] > 0).all(), col                      # timed in the worker, every episode
    assert (decs["decode_s"] > 0).all() and (decs["latency_s"] > decs["prefill_s"] + decs["decode_s"]).all()
    models = json.loads((out / "meta.json").read_text())["ceiling"]["models"]
    assert list(models) == [str(tiny_ckpt)]                    # one model, one ceiling
    model = models[str(tiny_ckpt)]
    assert model["ceiling"] > 1 and model["one_pass_ms"] == pytest.approx(
        model["prefill_ms"] + model["block_ms"] + model["overhead_ms"])
    csv = pd.read_csv(out / "summary.csv").set_index("method")
    assert csv["ceiling_share"].notna().all() and csv.loc["ar@tiny", "ceiling_share"] == pytest.approx(
        1 / model["ceiling"])
    assert csv.loc["one_forward@tiny", "iterations"] == 1.0 and csv.loc["one_forward@tiny", "sigma"] == 1
    text = (out / "summary.md").read_text()
    assert "One-pass ceiling per model" in text and "tok/s decode-only" in text and "chunk Hz" in text
    assert (out / "frontier.png").stat().st_size > 0 and (out / "speedup_success_vs_sigma.png").is_file()


def test_same_episodes_for_every_method(tiny_ckpt, tmp_path):
    for dec, workers in (("ar", "1"), ("jacobi", "2")):           # also exercises the process pool
        assert bench_run.main(["--suite", "metaworld", "--no-plots", "--decoder", dec, "--model", str(tiny_ckpt),
                               "--tasks", "reach", "--episodes", "2", "--workers", workers,
                               "--out", str(tmp_path / dec)]) == 0
    a, j = (pd.read_parquet(tmp_path / d / "episodes.parquet").sort_values("episode") for d in ("ar", "jacobi"))
    assert a["seed"].tolist() == j["seed"].tolist()
    assert a["steps"].tolist() == j["steps"].tolist()    # Jacobi == AR, so the very same rollouts


def test_resume_after_interrupt_gives_same_episode_set(tiny_ckpt, tmp_path):
    out = tmp_path / "resumed"
    # SIGINT back to Python's KeyboardInterrupt handler in the child: a shell's background job (`cmd &`) ignores it,
    # and Python keeps an inherited SIG_IGN, so without this the run would never see the interrupt when the tests are
    # launched that way. Done in the child's own code, not with Popen(preexec_fn=...): that forces a full fork() of
    # this test process (large by now: MuJoCo renderers, torch), which failed with ENOMEM on a clean-clone CI run.
    start = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
             "sys.argv[0] = 'bench.run'; runpy.run_module('bench.run', run_name='__main__', alter_sys=True)")
    args = [sys.executable, "-c", start, "--suite", "metaworld", "--decoder", "ar", "--model", str(tiny_ckpt),
            "--tasks", "reach,push", "--episodes", "3", "--workers", "1", "--no-plots", "--out", str(out)]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = out / "episodes.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and (not journal.exists() or len(journal.read_text().splitlines()) < 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    partial = pd.read_parquet(out / "episodes.parquet")      # a valid partial run
    assert 2 <= len(partial) < 6
    assert json.loads((out / "meta.json").read_text())["status"] == "interrupted"
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--tasks", "reach,push", "--episodes", "3",
                "--out", str(out)]) == 2                       # refuses to overwrite without --resume
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--tasks", "reach,push", "--episodes", "3",
                "--out", str(out), "--resume"]) == 0
    full = pd.read_parquet(out / "episodes.parquet")
    ref = tmp_path / "straight"
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--tasks", "reach,push", "--episodes", "3",
                "--out", str(ref)]) == 0
    straight = pd.read_parquet(ref / "episodes.parquet")
    key = ["task", "episode", "seed", "steps", "success"]
    assert full[key].sort_values(key).values.tolist() == straight[key].sort_values(key).values.tolist()
    decs = pd.read_parquet(out / "decodes.parquet")
    assert not decs.duplicated(["task", "episode", "step"]).any()
    assert len(decs) == len(pd.read_parquet(ref / "decodes.parquet"))


def test_execute_k_steps_k_actions_per_call_and_is_recorded(tiny_ckpt, tmp_path):
    out = tmp_path / "exec1"
    assert run(["--decoder", "jacobi", "--model", str(tiny_ckpt), "--tasks", "reach", "--episodes", "1",
                "--execute", "1", "--check-ar", "--out", str(out)]) == 0
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    assert len(decs) == eps["steps"].iloc[0]                    # one decode per environment step
    assert (decs["actions"] == 1).all() and (decs["tokens"] == 16).all()   # the whole chunk is still decoded
    assert decs["step"].tolist() == list(range(len(decs)))
    assert (decs["action_l1_ar"] == 0.0).all()
    assert json.loads((out / "meta.json").read_text())["config"]["execute"] == 1
    assert "executing the first 1 action(s) of each chunk" in (out / "summary.md").read_text()
    assert run(["--decoder", "jacobi", "--model", str(tiny_ckpt), "--tasks", "reach", "--episodes", "1",
                "--execute", "2", "--out", str(out), "--resume"]) == 2      # another horizon is another run


def test_failed_episode_is_recorded_and_run_goes_on(tiny_ckpt, tmp_path, monkeypatch):
    from bench.execution import policy as policy_mod
    real_act = policy_mod.TokenPolicy.act
    calls = {"n": 0}

    def flaky(self, obs):
        calls["n"] += 1
        if calls["n"] == 5:                 # after the 3 warm-up calls: the first episode fails
            raise RuntimeError("simulated policy crash")
        return real_act(self, obs)

    monkeypatch.setattr(policy_mod.TokenPolicy, "act", flaky)
    out = tmp_path / "flaky"
    assert run(["--decoder", "ar", "--model", str(tiny_ckpt), "--tasks", "reach", "--episodes", "2",
                "--out", str(out)]) == 0
    eps = pd.read_parquet(out / "episodes.parquet")
    assert len(eps) == 2
    bad = eps[eps["error"].notna()]
    assert len(bad) == 1 and "simulated policy crash" in bad["error"].iloc[0] and not bad["success"].iloc[0]


@pytest.mark.parametrize("args,needle", [
    (["--suite", "atari"], "unknown suite 'atari' — valid: metaworld"),
    (["--tasks", "fly"], "unknown task 'fly' in suite 'metaworld' — valid: reach"),
    (["--decoder", "beam"], "unknown decoder 'beam' — valid: ar, block_diffusion, ceed, consistency"),
    (["--decoder", "early_exit", "--sigma", "0", "--model", "teacher"], "positive integer"),
    (["--decoder", "ar", "--sigma", "8"], "no option(s) ['sigma']"),
    (["--methods", "jacobi(init=zeros"], "bad method 'jacobi(init=zeros'"),
    (["--methods", "early_exit(sigma)@teacher"], "bad option 'sigma'"),
    (["--methods", "early_exit(sigma=0)@teacher"], "positive integer"),
    (["--methods", "ar@teacher", "ar@teacher"], "names a method twice"),
    (["--methods", "ar@teacher", "--preset", "bench"], "not both"),
    (["--decoder", "ar", "--execute", "5"], "decodes 4-step chunks — valid: 1..4"),
    (["--decoder", "ar", "--execute", "0"], "--execute 0 is out of range — valid: an integer >= 1"),
])
def test_clear_errors(args, needle, capsys):
    rc = bench_run.main(["--workers", "1", *args])
    assert rc == 2
    assert needle in capsys.readouterr().err


def test_list_names_suites_tasks_and_decoders(capsys):
    assert bench_run.main(["--list"]) == 0
    text = capsys.readouterr().out
    for s in ("metaworld", "pick-place", "jacobi", "early_exit", "sigma", "fastv", "ratio", "consistency"):
        assert s in text
    # the shipped checkpoints, each with how it was made (a named student's recipe, an interpolation's ends)
    assert "  metaworld/teacher: teacher, behaviour cloning on state+proprio, 5000 steps, 500 demonstrations" in text
    assert "  metaworld/student_interp: student, of teacher, interpolated 0.7 student_onpolicy + 0.3 student_states" \
        in text
    # a renamed teacher is named as it is now, with the name the student's record gave it
    assert "  libero_long/student_states: student, of teacher (then named teacher_objects), labels mixed, w 0.03, 3000 steps" \
        in text
    for suite in ("metaworld", "libero_long"):          # the defaults, and why, per suite
        assert f"  {suite} default teacher: " in text and f"  {suite} default student: " in text
        assert f"  {suite} ceed exit point: sigma=" in text


def test_former_checkpoint_names_resolve():
    from bench.methods import checkpoint_path
    assert checkpoint_path("libero_long", "teacher_objects") == checkpoint_path("libero_long", "teacher")
    assert checkpoint_path("libero_long", "student_objects_states").name == "student_states"
    assert checkpoint_path("libero_long", "student_seed") == checkpoint_path("libero_long", "student")
    assert checkpoint_path("metaworld", "student_seed") == checkpoint_path("metaworld", "student")


def test_every_table_label_parses_back_to_its_method():
    from bench.methods import parse_method, preset
    for m in preset("bench", "metaworld") + preset("table7", "metaworld"):
        again = parse_method("metaworld", m.label)
        assert again.label == m.label and again.decoder == m.decoder and again.opts == m.opts
    # an alias's initial guess is part of its label unless it is the default one
    assert parse_method("metaworld", "ceed(sigma=2,init=prev)").label == "ceed(init=prev,sigma=2)@student"
    assert parse_method("metaworld", "ceed(sigma=2,init=random)").label == "ceed(sigma=2)@student"
    p = parse_method("metaworld", "fastv(k=2,ratio=0.25)@/some/where/ckpt")
    assert p.opts == {"k": 2, "ratio": 0.25} and p.model == "/some/where/ckpt" and p.label == "fastv(k=2,ratio=0.25)@ckpt"


def test_student_rows_sit_beside_the_teacher_the_student_came_from(tmp_path, monkeypatch):
    import json
    import bench.methods as methods
    import models.checkpoint
    for name in ("teacher", "teacher_state", "student"):
        (tmp_path / "suiteX" / name).mkdir(parents=True)
    (tmp_path / "suiteX" / "student" / "config.json").write_text(
        json.dumps({"record": {"teacher": "models/checkpoints/suiteX/teacher_state"}}))
    monkeypatch.setattr(models.checkpoint, "SHIPPED", tmp_path)
    assert methods.student_teacher("suiteX") == "teacher_state"
    t7 = methods.preset("table7", "suiteX")
    assert [m.model for m in t7] == ["teacher_state"] * 9 + ["student"] * 8 and t7[0].decoder == "ar"
    assert [m.opts.get("sigma") for m in t7[1:9]] == [None, 16, 12, 8, 4, 3, 2, 1]
    bench_default = methods.preset("bench", "suiteX")        # the camera teacher: no student rows beside it
    assert {m.model for m in bench_default} == {"teacher"}
    bench_state = methods.preset("bench", "suiteX", "teacher_state")
    assert [m.label for m in bench_state][-7:] == ["consistency@student"] + [
        f"ceed(sigma={s})@student" for s in (16, 12, 8, 4, 2, 1)]


def test_exit_point_grid_needs_every_cell():
    from bench.report.summary import exit_point_markdown
    rows = [{"model": m, "decoder": d, "sigma": s, "tok_s_mean": 100.0, "speedup": 1.0, "iterations": 5.0,
             "success": 0.9, "success_lo": 0.8, "success_hi": 0.95}
            for m, dj, de in (("teacher", "jacobi", "early_exit"), ("student", "consistency", "ceed"))
            for d, s in [(dj, float("nan"))] + [(de, s) for s in (16, 12, 8, 4)]]
    md = exit_point_markdown(pd.DataFrame(rows))
    assert md is not None and md.count("\n") == 8 and "| none |" in md and "| 4 |" in md
    assert md.startswith("teacher = teacher, student = student\n")
    assert exit_point_markdown(pd.DataFrame(rows[:-1])) is None        # student sigma=4 missing
    renamed = pd.DataFrame(rows).replace({"model": {"teacher": "teacher_state"}})   # the student's own teacher
    assert exit_point_markdown(renamed) == md.replace("teacher = teacher,", "teacher = teacher_state,")
    # a named student beside an AR row: the AR row's model is the teacher, the other model the student
    named = pd.DataFrame(rows + [{**rows[0], "decoder": "ar", "sigma": float("nan")}]).replace(
        {"model": {"student": "student_states"}})
    assert exit_point_markdown(named) == md.replace("student = student", "student = student_states")
    assert exit_point_markdown(pd.concat([named, named.assign(model="third")])) is None   # which student?


def test_resume_of_a_committed_run_keeps_its_episodes(tiny_ckpt, tmp_path):
    """A clone holds a run's Parquet files but not its journals (*.jsonl is ignored by git): --resume must start from
    the Parquet rows, not run everything again and overwrite them."""
    out = tmp_path / "committed"
    args = ["--decoder", "ar", "--model", str(tiny_ckpt), "--tasks", "reach", "--episodes", "3", "--out", str(out)]
    assert run(args) == 0
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    eps[eps["episode"] < 2].to_parquet(out / "episodes.parquet", index=False)    # as if it stopped after two
    decs[decs["episode"] < 2].to_parquet(out / "decodes.parquet", index=False)
    for p in out.glob("*.jsonl"):
        p.unlink()
    assert run([*args, "--resume"]) == 0
    full, full_decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    assert sorted(full["episode"]) == [0, 1, 2]
    kept = full[full["episode"] < 2].sort_values("episode")
    was = eps[eps["episode"] < 2].sort_values("episode")
    assert kept["wall_s"].tolist() == was["wall_s"].tolist()                    # kept, not run again
    assert len(full_decs) == len(decs) and not full_decs.duplicated(["task", "episode", "step"]).any()
