"""Faults a long benchmark meets on a shared machine, each injected here, each checked for what it loses: compared
with a straight run of the same command, the episodes' outcomes and the decode rows (task, episode, step, iterations,
token ids) are the same, and no episode is counted twice. Meta-World reach, the tiny checkpoint, 1-4 episodes."""
import errno
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import tiny_model

from bench import run as bench_run
from bench.execution.journal import Journal
from models.checkpoint import save_checkpoint
from models.tokenizers import ActionTokenizer, InstructionTokenizer

ROOT = Path(__file__).resolve().parents[2]
EPISODE = ["method", "task", "episode"]
OUTCOME = [*EPISODE, "seed", "steps", "success", "subgoals"]
DECODE = [*EPISODE, "step", "iterations", "token_ids"]


def args(ckpt, episodes: int, out, *more) -> list[str]:
    return ["--suite", "metaworld", "--no-plots", "--decoder", "jacobi", "--model", str(ckpt), "--tasks", "reach",
            "--episodes", str(episodes), "--out", str(out), *more]


def run(ckpt, episodes: int, out, *more) -> int:
    return bench_run.main(args(ckpt, episodes, out, "--workers", "1", *more))


def outcomes(eps: pd.DataFrame) -> list:
    return eps[OUTCOME].sort_values(EPISODE).values.tolist()


def decode_rows(decs: pd.DataFrame) -> list:
    d = decs[DECODE].sort_values([*EPISODE, "step"])
    return [(*r[:-1], tuple(r[-1])) for r in d.itertuples(index=False)]


def assert_whole(folder: Path, ref: Path) -> None:
    """The run in `folder` is the straight run in `ref`: every episode once, each decode row once, the same."""
    eps, decs = pd.read_parquet(folder / "episodes.parquet"), pd.read_parquet(folder / "decodes.parquet")
    assert not eps.duplicated(EPISODE).any() and not decs.duplicated([*EPISODE, "step"]).any()
    ref_eps, ref_decs = pd.read_parquet(ref / "episodes.parquet"), pd.read_parquet(ref / "decodes.parquet")
    assert outcomes(eps) == outcomes(ref_eps)
    assert decode_rows(decs) == decode_rows(ref_decs)
    assert eps["error"].isna().all()
    assert json.loads((folder / "meta.json").read_text())["status"] == "complete"


@pytest.fixture(scope="module")
def straight(tiny_ckpt, tmp_path_factory):
    """The straight run of N episodes, made once per N."""
    runs = {}

    def get(n: int) -> Path:
        if n not in runs:
            out = tmp_path_factory.mktemp("straight") / f"run{n}"
            assert run(tiny_ckpt, n, out) == 0
            runs[n] = out
        return runs[n]
    return get


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    for f in ("episodes.parquet", "decodes.parquet"):     # the journal alone is the run, as after a crash
        (dst / f).unlink()
    return dst


def driver(argv: list[str], log: Path, **env) -> subprocess.Popen:
    """bench.run in its own process (a driver the test may kill), its stderr in `log`."""
    with open(log, "w") as err:
        return subprocess.Popen([sys.executable, "-m", "bench.run", *argv], cwd=ROOT, env={**os.environ, **env},
                                stdout=subprocess.DEVNULL, stderr=err)


def wait_for_lines(path: Path, n: int, proc: subprocess.Popen, log: Path, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while not (path.exists() and path.read_bytes().count(b"\n") >= n):
        assert proc.poll() is None, log.read_text()
        assert time.time() < deadline, f"no {n} line(s) in {path}"
        time.sleep(0.05)


def journalled(path: Path) -> pd.DataFrame:
    """The whole rows of a journal a kill may have cut mid-line."""
    rows = []
    for line in path.read_bytes().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            pass
    return pd.DataFrame(rows)


# a process-pool worker killed ----------------------------------------------------------------------------------


def test_killed_pool_worker_has_its_episodes_rerun(tiny_ckpt, straight, tmp_path, monkeypatch, capsys):
    marker = tmp_path / "killed"
    monkeypatch.setenv("VLA_TEST_CRASH", f"reach:1:{marker}")     # SIGKILL as episode 1 ends, before its rows go
    out = tmp_path / "run"
    assert bench_run.main(args(tiny_ckpt, 3, out, "--workers", "2")) == 0
    assert marker.exists() and int(marker.read_text()) != os.getpid()        # a worker did die
    assert "a worker process died" in capsys.readouterr().err
    assert_whole(out, straight(3))
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 3


def test_workers_that_keep_dying_stop_the_run_and_resume_completes(tiny_ckpt, straight, tmp_path, monkeypatch,
                                                                   capsys):
    monkeypatch.setenv("VLA_TEST_CRASH", "reach:1:always")
    out = tmp_path / "run"
    assert bench_run.main(args(tiny_ckpt, 3, out, "--workers", "2")) == 1
    err = capsys.readouterr().err
    line = [x for x in err.splitlines() if x.startswith("error:")]
    assert len(line) == 1 and line[0].startswith("error: worker processes died 3 times (") and "--resume" in line[0]
    assert json.loads((out / "meta.json").read_text())["status"] == "workers_lost"
    assert 1 not in set(Journal(out).frames()[0]["episode"])
    monkeypatch.delenv("VLA_TEST_CRASH")
    assert bench_run.main(args(tiny_ckpt, 3, out, "--workers", "2", "--resume")) == 0
    assert_whole(out, straight(3))


# the driver killed ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("when", ["episode", "compaction"])
def test_driver_killed_then_resume_gives_the_whole_run(tiny_ckpt, straight, tmp_path, when):
    out, log = tmp_path / "run", tmp_path / "stderr"
    if when == "episode":                             # a pool driver: its workers must not outlive it
        proc = driver(args(tiny_ckpt, 3, out, "--workers", "2"), log)
        wait_for_lines(out / "episodes.jsonl", 1, proc, log)
        time.sleep(0.2)                                        # into the next episodes (one takes ~0.5 s)
        proc.send_signal(signal.SIGKILL)
    else:
        proc = driver(args(tiny_ckpt, 3, out, "--workers", "1"), log, VLA_TEST_KILL="compaction")
    assert proc.wait(timeout=120) == -signal.SIGKILL, log.read_text()
    before = journalled(out / "episodes.jsonl")
    if when == "episode":
        assert len(before) < 3
        workers = set(before["worker_pid"])
        deadline = time.time() + 10
        while workers and time.time() < deadline:           # they notice their driver is gone within a second
            workers = {pid for pid in workers if Path(f"/proc/{pid}").exists()}
            time.sleep(0.2)
        assert not workers, f"pool workers {workers} outlived their driver"
    else:              # killed with episodes.parquet replaced and decodes.parquet not yet written
        assert len(pd.read_parquet(out / "episodes.parquet")) == 3 and not (out / "decodes.parquet").exists()
    assert run(tiny_ckpt, 3, out, "--resume") == 0
    assert_whole(out, straight(3))
    after = pd.read_parquet(out / "episodes.parquet").set_index("episode")
    for _, r in before.iterrows():                              # journalled episodes are kept, not run again
        assert after.loc[r["episode"], "wall_s"] == r["wall_s"]
    assert not (out / "run.lock").exists()


# a damaged journal ----------------------------------------------------------------------------------------------


def test_damaged_journal_lines_are_kept_named_and_their_episodes_rerun(tiny_ckpt, straight, tmp_path, capsys):
    out = copy_run(straight(3), tmp_path / "run")
    ep_path, dec_path = out / "episodes.jsonl", out / "decodes.jsonl"
    ep_lines = ep_path.read_bytes().split(b"\n")
    cut = ep_lines[1][: len(ep_lines[1]) // 2]                  # episode 1's row cut in half, mid-file
    ep_lines[1] = cut
    ep_path.write_bytes(b"\n".join(ep_lines))
    dec_lines = dec_path.read_bytes().split(b"\n")
    n = next(i for i, x in enumerate(dec_lines) if json.loads(x)["episode"] == 2) + 3   # a decode row of episode 2
    garbage = b'{"method": "jacobi@tiny", "ta\x00\xff garbage'
    dec_lines[n] = garbage
    dec_path.write_bytes(b"\n".join(dec_lines))
    kept = json.loads(ep_lines[0])
    assert run(tiny_ckpt, 3, out, "--resume") == 0
    cap = capsys.readouterr()
    assert f"warning: {ep_path} line 2 is damaged" in cap.err and f"warning: {dec_path} line {n + 1} is damaged" in cap.err
    assert "1 done, 2 to run" in cap.out                        # episode 0 kept; 1 and 2 run again
    assert (out / "episodes.jsonl.damaged").read_bytes() == cut + b"\n"
    assert (out / "decodes.jsonl.damaged").read_bytes() == garbage + b"\n"
    assert_whole(out, straight(3))
    assert pd.read_parquet(out / "episodes.parquet").set_index("episode").loc[0, "wall_s"] == kept["wall_s"]


def test_a_torn_last_line_is_dropped_silently(tiny_ckpt, straight, tmp_path, capsys):
    out = copy_run(straight(3), tmp_path / "run")
    text = (out / "episodes.jsonl").read_bytes()
    (out / "episodes.jsonl").write_bytes(text[: len(text) - 40])          # the last row cut short, no newline
    assert run(tiny_ckpt, 3, out, "--resume") == 0
    cap = capsys.readouterr()
    assert "warning" not in cap.err and "2 done, 1 to run" in cap.out
    assert not list(out.glob("*.damaged"))
    assert_whole(out, straight(3))


# a full disk ----------------------------------------------------------------------------------------------------


def test_disk_full_while_journalling_keeps_whole_episodes_and_resume_completes(tiny_ckpt, straight, tmp_path,
                                                                               monkeypatch, capsys):
    real = Journal._write
    episodes_written = []

    def full_at_the_third(path, data):
        real(path, data)                                       # the bytes land, then the disk is full
        if path.name == "episodes.jsonl":
            episodes_written.append(path)
            if len(episodes_written) == 3:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Journal, "_write", staticmethod(full_at_the_third))
    out = tmp_path / "run"
    assert run(tiny_ckpt, 4, out) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"error: cannot write in {out} (No space left on device); the run stops, its 2 finished "
                       "episode(s) are saved — valid: free space there (or copy the folder to a larger disk), then "
                       "--resume")
    assert_journal_whole(out, 2)
    assert json.loads((out / "meta.json").read_text())["status"] == "disk_full"
    monkeypatch.undo()
    assert run(tiny_ckpt, 4, out, "--resume") == 0
    assert_whole(out, straight(4))


def assert_journal_whole(out: Path, episodes: int | None = None) -> None:
    """Every journal line parses, and the decode lines are exactly those of the journalled episodes."""
    eps = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    decs = [json.loads(x) for x in (out / "decodes.jsonl").read_text().splitlines()]
    assert (out / "episodes.jsonl").read_bytes().endswith(b"\n") or not eps
    if episodes is not None:
        assert len(eps) == episodes
    assert len(decs) == sum(e["decode_rows"] for e in eps)
    assert {tuple(d[k] for k in EPISODE) for d in decs} == {tuple(e[k] for k in EPISODE) for e in eps}


def test_disk_full_on_a_real_small_filesystem(tiny_ckpt, straight, tmp_path):
    """A 160 kB tmpfs (in a user and mount namespace, where the kernel itself returns ENOSPC): about 2 episodes
    fit. The folder is copied out before the namespace ends, to a larger disk, and resumed there."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1) to mount a small tmpfs")
    mnt, copy = tmp_path / "small", tmp_path / "copied"
    mnt.mkdir()
    argv = " ".join(f"'{a}'" for a in args(tiny_ckpt, 4, mnt / "run", "--workers", "1"))
    script = (f"mount -t tmpfs -o size=160k none '{mnt}' || exit 77; '{sys.executable}' -m bench.run {argv} "
              f"2> '{tmp_path}/err'; echo $? > '{tmp_path}/rc'; cp -a '{mnt}/run' '{copy}'")
    done = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script], cwd=ROOT,
                          capture_output=True, text=True, timeout=300, check=False)
    if done.returncode == 77 or not (tmp_path / "rc").exists():
        pytest.skip(f"no rights to mount a tmpfs here: {done.stderr.strip()[:200]}")
    err = (tmp_path / "err").read_text()
    assert (tmp_path / "rc").read_text().strip() == "1", err
    assert f"error: cannot write in {mnt / 'run'} (No space left on device)" in err
    assert_journal_whole(copy)
    assert 0 < len((copy / "episodes.jsonl").read_text().splitlines()) < 4
    assert bench_run.main(args(tiny_ckpt, 4, copy, "--workers", "1", "--resume")) == 0
    assert_whole(copy, straight(4))


# two runs into one folder ---------------------------------------------------------------------------------------


def test_a_second_run_into_the_same_folder_is_refused_and_the_first_is_unharmed(tiny_ckpt, straight, tmp_path,
                                                                                capsys):
    out, log = tmp_path / "run", tmp_path / "stderr"
    first = driver(args(tiny_ckpt, 4, out, "--workers", "1"), log)
    wait_for_lines(out / "episodes.jsonl", 1, first, log)
    first.send_signal(signal.SIGSTOP)              # held mid-run, so the second run surely meets it running
    try:
        assert run(tiny_ckpt, 4, out, "--resume") == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: --out {out} is in use by another run (pid {first.pid}, "
                                                   "started ") and err[0].endswith("valid: wait until that run ends, or another --out")
        assert run(tiny_ckpt, 4, out) == 2         # without --resume: the folder holds a run already
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    finally:
        first.send_signal(signal.SIGCONT)
    assert first.wait(timeout=120) == 0, log.read_text()
    assert_whole(out, straight(4))


def test_the_lock_is_released_when_its_holder_dies(tiny_ckpt, straight, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    hold = ("import sys, time; from bench.execution.journal import hold_run_folder; hold_run_folder(sys.argv[1]); "
            "print('held', flush=True); time.sleep(300)")
    holder = subprocess.Popen([sys.executable, "-c", hold, str(out)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert run(tiny_ckpt, 1, out) == 2
        assert f"in use by another run (pid {holder.pid}, started " in capsys.readouterr().err
    finally:
        holder.kill()
    holder.wait(timeout=60)
    assert run(tiny_ckpt, 1, out) == 0
    assert_whole(out, straight(1))


# episodes that fail: an environment that raises or returns NaN, a model that returns NaN ---------------------------


def test_an_environment_that_raises_or_returns_nan_fails_that_episode_only(tiny_ckpt, straight, tmp_path,
                                                                           monkeypatch):
    from suites import get_suite
    from suites.metaworld import MetaWorldEnv
    seeds = {get_suite("metaworld").seed("reach", "eval", e): e for e in range(3)}
    real_reset, real_step = MetaWorldEnv.reset, MetaWorldEnv.step

    def reset(self, *, seed=None, options=None):
        self.test_episode = seeds.get(seed)
        return real_reset(self, seed=seed, options=options)

    def step(self, action):
        if self.test_episode == 1 and self._t == 6:
            raise RuntimeError("simulated simulator crash")               # at the 7th step
        obs, *rest = real_step(self, action)
        if self.test_episode == 2 and self._t == 9:
            obs = {**obs, "state": np.full_like(obs["state"], np.nan)}
        return (obs, *rest)

    monkeypatch.setattr(MetaWorldEnv, "reset", reset)
    monkeypatch.setattr(MetaWorldEnv, "step", step)
    out = tmp_path / "run"
    assert run(tiny_ckpt, 3, out) == 0
    eps = pd.read_parquet(out / "episodes.parquet").set_index("episode")
    assert "RuntimeError: simulated simulator crash" in eps.loc[1, "error"] and eps.loc[1, "steps"] == 6
    assert "non-finite (NaN/inf) observation 'state' at step 9" in eps.loc[2, "error"] and eps.loc[2, "steps"] == 9
    assert not eps.loc[[1, 2], "success"].any() and pd.isna(eps.loc[0, "error"])
    ref = straight(3)
    ref_eps, ref_decs = pd.read_parquet(ref / "episodes.parquet"), pd.read_parquet(ref / "decodes.parquet")
    decs = pd.read_parquet(out / "decodes.parquet")
    assert outcomes(eps.reset_index().query("episode == 0")) == outcomes(ref_eps.query("episode == 0"))
    assert decode_rows(decs.query("episode == 0")) == decode_rows(ref_decs.query("episode == 0"))
    assert pd.read_csv(out / "summary.csv")["errors"].tolist() == [2]
    assert "2 episode(s) ended by an error" in (out / "summary.md").read_text()


@pytest.fixture(scope="module")
def nan_ckpt(tmp_path_factory):
    """The tiny model with a NaN in its output head: every prefill's logits are NaN."""
    model = tiny_model().eval()
    with torch.no_grad():
        model.head.weight[0, 0] = math.nan
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "nanck", model, tok, InstructionTokenizer(max_len=12))


@pytest.mark.parametrize("batch", [1, 2])
def test_a_model_with_nan_logits_fails_its_episodes_with_the_reason(tiny_ckpt, nan_ckpt, straight, tmp_path, batch):
    out = tmp_path / "run"
    assert bench_run.main(["--suite", "metaworld", "--no-plots", "--workers", "1", "--tasks", "reach", "--episodes",
                           "2", "--batch-envs", str(batch), "--out", str(out),
                           "--methods", f"jacobi@{tiny_ckpt}", f"jacobi@{nan_ckpt}"]) == 0
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    bad = eps[eps["method"] == "jacobi@nanck"]
    assert len(bad) == 2 and not bad["success"].any()
    assert bad["error"].str.contains("the model returned non-finite (NaN/inf) logits at prefill", regex=False).all()
    good = eps[eps["method"] == "jacobi@tiny"]
    ref = straight(2)
    assert outcomes(good) == outcomes(pd.read_parquet(ref / "episodes.parquet")) and good["error"].isna().all()
    assert decode_rows(decs[decs["method"] == "jacobi@tiny"]) == decode_rows(pd.read_parquet(ref / "decodes.parquet"))
    errors = pd.read_csv(out / "summary.csv").set_index("method")["errors"]
    assert errors.to_dict() == {"jacobi@tiny": 0, "jacobi@nanck": 2}


# a checkpoint changed on disk -----------------------------------------------------------------------------------


def test_a_changed_checkpoint_is_refused_by_workers_and_by_resume(tiny_ckpt, straight, tmp_path, monkeypatch,
                                                                  capsys):
    ckpt = tmp_path / "models" / "tiny"               # a copy the test may change (its label stays jacobi@tiny)
    shutil.copytree(tiny_ckpt, ckpt)
    weights = next(ckpt.glob("*.safetensors"))
    original = weights.read_bytes()
    from bench.execution import executors
    real_init = executors.init_worker

    def change_then_init(cfg):                        # after the driver hashed it, before the worker loads it
        weights.write_bytes(original[:-1] + bytes([original[-1] ^ 1]))
        real_init(cfg)

    monkeypatch.setattr(executors, "init_worker", change_then_init)
    out = tmp_path / "run"
    assert run(ckpt, 2, out) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"error: the checkpoint of method jacobi@tiny ({ckpt}) changed on disk after the run "
                          "started (sha256 ") and "its 0 finished episode(s) are saved" in err
    meta = json.loads((out / "meta.json").read_text())
    assert meta["status"] == "checkpoint_changed" and meta["episodes_done"] == 0
    monkeypatch.undo()
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert run(ckpt, 2, out, "--resume") == 2            # still changed: refused, nothing written
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: --resume: the checkpoint of method jacobi@tiny ({ckpt}) "
                                               f"changed on disk since the run in {out} started (sha256 "
                                               f"{meta['checkpoint_sha256']['jacobi@tiny'][:12]} then, ")
    assert err[0].endswith("valid: the checkpoint the run started with, or another --out")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    weights.write_bytes(original)                          # the checkpoint the run started with
    assert run(ckpt, 2, out, "--resume") == 0
    assert_whole(out, straight(2))


def test_a_checkpoint_shared_by_methods_is_hashed_once_and_recorded_for_each(tiny_ckpt, tmp_path, monkeypatch):
    from bench import validate
    hashed = []
    real = validate.folder_sha256
    monkeypatch.setattr(validate, "folder_sha256", lambda folder: hashed.append(folder) or real(folder))
    out = tmp_path / "run"
    assert bench_run.main(["--suite", "metaworld", "--no-plots", "--workers", "1", "--tasks", "reach", "--episodes",
                           "1", "--out", str(out), "--methods", f"jacobi@{tiny_ckpt}", f"ar@{tiny_ckpt}"]) == 0
    assert hashed == [str(Path(tiny_ckpt).resolve())]
    recorded = json.loads((out / "meta.json").read_text())["checkpoint_sha256"]
    assert recorded == {"jacobi@tiny": real(tiny_ckpt), "ar@tiny": real(tiny_ckpt)}
