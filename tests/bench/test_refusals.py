"""Issue 29: every bad input is refused before any work, by every command, in one line on stderr
(`error: <what> — valid: <what is valid>`), with exit status 2 and nothing written: no run folder or output, nothing
in the working directory, and an existing run, data file or checkpoint left byte for byte as it was."""
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from bench import run as bench_run
from bench.report import ablation, paired
from bench.tools import hf_check, micro, regress
from models.checkpoint import save_checkpoint
from models.tokenizers import ActionTokenizer, InstructionTokenizer
from models.transformer import ModelConfig, TokenModel
from suites import collect
from training import distill, interpolate, train

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "checkpoints"
LINE = re.compile(r"error: \S.* — valid: \S.*")
TEACHER_RECORD = {"kind": "teacher", "hyper": {"obs_keys": ["state", "proprio"]}, "val_demos": [0]}


def tiny(path: Path, record=None, d_model=32, seed=0) -> Path:
    """A random-weight Meta-World checkpoint: 2 layers, 4-step chunks (FastV's k may only be 1)."""
    torch.manual_seed(seed)
    cfg = ModelConfig(action_dim=4, chunk=4, d_model=d_model, n_layers=2, n_heads=2, instr_len=12, state_dim=39,
                      proprio_dim=4, suite="metaworld")
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    return save_checkpoint(path, TokenModel(cfg).eval(), tok, InstructionTokenizer(max_len=12), record)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Good and bad inputs, made once: checkpoints (sound, empty, cut short, damaged config, no training record,
    another shape, students of one teacher and of another), demonstration files, a plain file."""
    d = tmp_path_factory.mktemp("inputs")
    p = {"tiny": tiny(d / "tiny", TEACHER_RECORD), "bare": tiny(d / "bare"), "other_shape": tiny(d / "wide", d_model=16),
         "a": tiny(d / "a", {"kind": "student", "teacher": "/t/teacher"}, seed=1),
         "b": tiny(d / "b", {"kind": "student", "teacher": "/t/teacher"}, seed=2),
         "c": tiny(d / "c", {"kind": "student", "teacher": "/t/another"}, seed=3),
         "empty": d / "empty", "trunc": d / "trunc", "badcfg": d / "badcfg", "afile": d / "afile",
         "demos": d / "demos.hdf5", "one_demo": d / "one_demo.hdf5", "no_demos": d / "no_demos.hdf5",
         "notdemo": d / "notdemo.hdf5", "nope": d / "nope.hdf5",
         "libero_teacher": SHIPPED / "libero_long" / "teacher", "libero_student": SHIPPED / "libero_long" / "student",
         "teacher": SHIPPED / "metaworld" / "teacher"}
    p["empty"].mkdir()
    for name in ("trunc", "badcfg"):
        shutil.copytree(p["tiny"], p[name])
    weights = p["trunc"] / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:200])                       # a copy cut short
    (p["badcfg"] / "config.json").write_text('{"format": "vla-decode-bench/checkpoint/v1", "model": {')
    p["afile"].write_text("a file, not a folder\n")
    p["notdemo"].write_text("not HDF5\n")
    collect.collect("metaworld", ["reach"], 2, p["demos"], progress=False)
    shutil.copy(p["demos"], p["one_demo"])
    with h5py.File(p["one_demo"], "a") as f:
        del f["data"][collect.demo_names(f["data"])[-1]]
    with h5py.File(p["no_demos"], "w") as f:
        f.create_group("data")
    return {k: str(v) for k, v in p.items()}


def files(root: Path) -> dict:
    """Every file below root: size and modification time, and the bytes' hash of the small ones (journals, meta)."""
    out = {}
    for f in sorted(root.rglob("*")):
        st = f.stat()
        out[str(f)] = (f.is_dir(), st.st_size, st.st_mtime_ns,
                       hashlib.sha1(f.read_bytes()).hexdigest() if f.is_file() and st.st_size < 1 << 20 else None)
    return out


def refused(main, argv, inputs, tmp_path, monkeypatch, capsys, watch=()) -> str:
    """Run a command's main in an empty working directory; -> its one error line, after checking exit status 2 and
    that nothing was written anywhere it could write (cwd, the outputs named, the inputs, the shipped models)."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    paths = {**inputs, "out": str(tmp_path / "out"), "run": str(tmp_path / "run")}
    argv = [a.format(**paths) for a in argv]
    roots = [Path(inputs["tiny"]).parent, SHIPPED, *(Path(paths[w]) for w in watch)]
    before = [files(r) for r in roots]
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and LINE.fullmatch(lines[0]), err
    assert not lines[0].endswith("valid: see --help"), err          # every refusal says what is valid
    assert not os.listdir(cwd), os.listdir(cwd)
    assert not list(tmp_path.glob("out*"))                  # the output named, and --state / .hdf5 beside it
    assert [files(r) for r in roots] == before
    return lines[0]


RUN = ["--suite", "metaworld", "--workers", "1", "--episodes", "1", "--tasks", "reach", "--no-plots", "--out", "{out}"]
RUN_CASES = [
    # the list
    ("empty checkpoint", [*RUN, "--model", "{empty}"], "method ar@empty: checkpoint file missing:"),
    ("truncated weights", [*RUN, "--model", "{trunc}"], "model.safetensors: cannot read weights"),
    ("damaged config.json", [*RUN, "--methods", "ar@{badcfg}"], "config.json: corrupt or incomplete config"),
    ("other suite's checkpoint", [*RUN, "--model", "{libero_teacher}"],
     "trained for suite 'libero_long', not 'metaworld' — valid: a checkpoint of suite 'metaworld'"),
    ("jacobi@nosuchmodel", [*RUN, "--methods", "jacobi@nosuchmodel"],
     "model 'nosuchmodel' is neither a checkpoint shipped for suite 'metaworld' nor a folder — valid: diffusion, "
     "fast_student, fast_student_fused, fast_teacher, student,"),
    ("fastv k beyond the model's layers", [*RUN, "--decoder", "fastv", "--model", "{tiny}", "--fastv-k", "2"],
     "option k=2 is invalid — valid: an integer layer 1..n_layers-1 (layers >= k see pruned tokens); its model "),
    ("fastv k beyond the teacher's layers", [*RUN, "--decoder", "fastv", "--fastv-k", "9"], "has 4 layers"),
    ("--workers -1", [*RUN, "--workers", "-1"], "--workers -1 is out of range — valid: an integer >= 0"),
    ("--workers two", [*RUN, "--workers", "two"], "--workers 'two' is not an integer"),
    ("--threads 0", [*RUN, "--threads", "0"], "--threads 0 is out of range — valid: an integer >= 1"),
    ("--episodes 0", [*RUN, "--episodes", "0"], "--episodes 0 is out of range — valid: an integer >= 1"),
    ("--first-episode -1", [*RUN, "--first-episode", "-1"], "--first-episode -1 is out of range"),
    ("--execute 0", [*RUN, "--execute", "0"], "--execute 0 is out of range — valid: an integer >= 1"),
    ("--execute beyond the chunk", [*RUN, "--model", "{tiny}", "--execute", "5"],
     "--execute 5: method ar@tiny decodes 4-step chunks — valid: 1..4"),
    # refused cleanly before this issue: kept so
    ("unknown decoder", [*RUN, "--decoder", "beam"], "unknown decoder 'beam' — valid: ar, block_diffusion, ceed, consistency"),
    ("unknown suite", [*RUN, "--suite", "atari"], "unknown suite 'atari' — valid: metaworld, libero_long"),
    ("unknown task", [*RUN, "--tasks", "fly"], "unknown task 'fly' in suite 'metaworld' — valid: reach, push"),
    ("unknown preset", [*RUN, "--preset", "nope"], "unknown preset 'nope' — valid: bench, fast, frontier, table7"),
    ("sigma 0", [*RUN, "--decoder", "early_exit", "--sigma", "0"], "option sigma=0 is invalid — valid: a positive"),
    ("fastv ratio 1", [*RUN, "--decoder", "fastv", "--fastv-ratio", "1"], "ratio=1.0 is invalid — valid: a float in"),
    ("bad --init", [*RUN, "--decoder", "jacobi", "--init", "ones"], "init='ones' is invalid — valid: one of random"),
    # more
    ("a task twice", [*RUN, "--tasks", "reach,reach"], "--tasks reach,reach names a task twice"),
    ("episode index past the range", [*RUN, "--first-episode", "999999", "--episodes", "2"],
     "reaches episode 1000000, past the episode index range — valid: --first-episode + --episodes <= 1000000"),
    ("--out is a file", [*RUN, "--out", "{afile}"], "is a file — valid: a folder"),
    ("--out inside a file", [*RUN, "--out", "{afile}/run"], "is a file — valid: a path whose parents are folders"),
    ("--resume without --out", ["--suite", "metaworld", "--tasks", "reach", "--episodes", "1", "--resume"],
     "--resume without --out — valid: --out naming the folder"),
    ("bad method syntax", [*RUN, "--methods", "jacobi(init=zeros"], "bad method 'jacobi(init=zeros' — valid: decoder("),
    ("bad option syntax", [*RUN, "--methods", "early_exit(sigma)@teacher"], "bad option 'sigma' in method"),
    ("option of the wrong type", [*RUN, "--methods", "early_exit(sigma=abc)@teacher"], "sigma='abc' must be int"),
    ("a method twice", [*RUN, "--methods", "ar@teacher", "ar@teacher"], "names a method twice"),
    ("--preset with --methods", [*RUN, "--preset", "bench", "--methods", "ar@teacher"], "--preset with --methods"),
    ("--sigma with --preset", [*RUN, "--preset", "bench", "--sigma", "4"], "--sigma with --preset would be ignored"),
    ("--decoder with --methods", [*RUN, "--methods", "ar@teacher", "--decoder", "jacobi"],
     "--decoder with --methods would be ignored"),
    ("--model with --methods", [*RUN, "--methods", "ar@teacher", "--model", "student"], "--model with --methods"),
    ("preset on a missing teacher", [*RUN, "--preset", "table7", "--model", "nosuchmodel"], "'nosuchmodel' is neither"),
    ("an option the decoder lacks", [*RUN, "--decoder", "ar", "--sigma", "8"], "has no option(s) ['sigma']"),
    ("--sigma not a number", [*RUN, "--sigma", "x"], "--sigma 'x' is not an integer — valid: an integer"),
    ("unknown flag", [*RUN, "--frobnicate"], "unrecognized arguments: --frobnicate"),
]


def fake_run(folder: Path, methods=("ar@teacher",), execute=None, meta=None) -> None:
    """A run folder as an interrupted bench.run leaves it, its journal ending in a torn line (a new Journal would
    rewrite it, so a refusal that came after opening the journal would show)."""
    folder.mkdir()
    (folder / "meta.json").write_text(meta if meta is not None else json.dumps(
        {"config": {"suite": "metaworld", "methods": list(methods), "execute": execute}, "status": "interrupted"}))
    row = {"method": methods[0], "task": "reach", "episode": 0}
    (folder / "episodes.jsonl").write_text(json.dumps(row) + "\n" + '{"method": "ar@tea')


@pytest.mark.parametrize("argv,meta,needle", [
    (["--decoder", "jacobi", "--resume"], None, "--resume with another suite, method list or --execute than the run"),
    (["--execute", "2", "--resume"], None,
     "(was metaworld: ['ar@teacher'], execute None) — valid: --suite metaworld, the methods ar@teacher, no --execute"),
    (["--resume"], "{not json", "meta.json cannot be read (JSONDecodeError) — valid: a meta.json written by bench.run"),
    ([], None, "already holds a run — valid: --resume to complete it, or another --out"),
], ids=["another method list", "another --execute", "damaged meta.json", "a run there, no --resume"])
def test_bench_run_leaves_the_run_to_resume_as_it_was(argv, meta, needle, inputs, tmp_path, monkeypatch, capsys):
    fake_run(tmp_path / "run", meta=meta)
    argv = [*RUN[:-1], "{run}", *argv]
    assert needle in refused(bench_run.main, argv, inputs, tmp_path, monkeypatch, capsys, watch=["run"])


def test_bench_run_refuses_a_committed_run_without_resume(inputs, tmp_path, monkeypatch, capsys):
    """A clone's run folder has Parquet files and no journal (*.jsonl is ignored by git): still a run, kept as it is."""
    import pandas as pd
    fake_run(tmp_path / "run")
    (tmp_path / "run" / "episodes.jsonl").unlink()
    row = {"method": "ar@teacher", "task": "reach", "episode": 0}
    pd.DataFrame([row]).to_parquet(tmp_path / "run" / "episodes.parquet")
    line = refused(bench_run.main, [*RUN[:-1], "{run}"], inputs, tmp_path, monkeypatch, capsys, watch=["run"])
    assert "already holds a run — valid: --resume to complete it, or another --out" in line


def test_bench_run_refuses_episodes_past_the_fixed_initial_states(inputs, tmp_path, monkeypatch, capsys):
    from suites import get_suite
    get_suite("libero_long")    # robosuite's import-time warnings go to the terminal's stderr, not this command's
    line = refused(bench_run.main, ["--suite", "libero_long", "--first-episode", "45", "--episodes", "10",
                                    "--out", "{out}"], inputs, tmp_path, monkeypatch, capsys)
    assert "reaches episode 54, past the suite's 50 fixed initial states — valid: --first-episode + --episodes <= 50" \
        in line


TRAIN = ["--suite", "metaworld", "--data", "{demos}", "--d-model", "32", "--layers", "1", "--heads", "2", "--steps",
         "2", "--batch", "4", "--out", "{out}", "--state", "{out}.pt"]
TRAIN_CASES = [
    ("data missing", [*TRAIN, "--data", "{nope}"], "--data: demonstration file "),
    ("data not HDF5", [*TRAIN, "--data", "{notdemo}"], "notdemo.hdf5 is not an HDF5 file — valid: an HDF5 file of"),
    ("data without demos", [*TRAIN, "--data", "{no_demos}"], "holds no demonstrations (no data/demo_* groups)"),
    ("one of two files missing", [*TRAIN, "--data", "{demos},{nope}"], "nope.hdf5 does not exist"),
    ("observation the data lacks", [*TRAIN, "--obs", "image,proprio"], "have no observation image — valid: keys it"),
    ("unknown observation key", [*TRAIN, "--obs", "state,foo"], "unknown key(s) foo — valid: comma-separated keys"),
    ("all demos held out", [*TRAIN, "--data", "{one_demo}"], "holds 1 demonstration(s) and --val-share 0.1 holds"),
    ("--init empty", [*TRAIN, "--init", "{empty}"], "--init: checkpoint file missing"),
    ("--init truncated", [*TRAIN, "--init", "{trunc}"], "trunc/model.safetensors: cannot read weights"),
    ("--init other suite", [*TRAIN, "--init", "{libero_teacher}"], "trained for suite 'libero_long'"),
    ("--resume without a state", [*TRAIN, "--resume"], "--resume: no training state at"),
    ("--out is a file", [*TRAIN, "--out", "{afile}"], "is a file — valid: a folder"),
    ("unknown suite", [*TRAIN, "--suite", "atari"], "unknown suite 'atari' — valid: metaworld, libero_long"),
    ("unknown config", [*TRAIN, "--config", "nope"], "no config 'nope' for suite 'metaworld' — valid: none here"),
    ("--steps 0", [*TRAIN, "--steps", "0"], "--steps 0 is out of range — valid: an integer >= 1"),
    ("--lr 0", [*TRAIN, "--lr", "0"], "--lr 0 is out of range — valid: a number > 0"),
    ("--val-share 1", [*TRAIN, "--val-share", "1"], "--val-share 1 is out of range — valid: a number >= 0 and < 1"),
    ("--threads -1", [*TRAIN, "--threads", "-1"], "--threads -1 is out of range"),
    ("bad --state-encoder", [*TRAIN, "--state-encoder", "x"], "--state-encoder 'x' is not a choice — valid: chunk, mlp"),
    ("no --suite", ["--data", "{demos}"], "the following arguments are required: --suite"),
]


DISTILL = ["--suite", "metaworld", "--teacher", "{tiny}", "--data", "{demos}", "--traj", "{out}/t.h5", "--out",
           "{out}/student", "--steps", "2"]
DISTILL_CASES = [
    ("teacher empty", [*DISTILL, "--teacher", "{empty}"], "--teacher: checkpoint file missing"),
    ("teacher truncated", [*DISTILL, "--teacher", "{trunc}"], "cannot read weights"),
    ("teacher config damaged", [*DISTILL, "--teacher", "{badcfg}"], "corrupt or incomplete config"),
    ("teacher of the other suite", [*DISTILL, "--teacher", "{libero_teacher}"], "trained for suite 'libero_long'"),
    ("teacher without a record", [*DISTILL, "--teacher", "{bare}"], "its record names no observation keys"),
    ("data not HDF5", [*DISTILL, "--data", "{notdemo}"], "notdemo.hdf5 is not an HDF5 file"),
    ("--init of another shape", [*DISTILL, "--init", "{other_shape}"], "its model or action tokenizer differs from"),
    ("--init of another teacher", [*DISTILL, "--init", "{a}"], "was distilled from /t/teacher, not from"),
    ("--student-states damaged", [*DISTILL, "--student-states", "{badcfg}"], "badcfg/config.json: corrupt"),
    ("--stage train before trajectories", [*DISTILL, "--stage", "train"], "--stage train: trajectory file missing"),
    ("--resume without a state", [*DISTILL, "--resume"], "--resume: no training state at"),
    ("--traj is a folder", [*DISTILL, "--traj", "{empty}"], "is a folder — valid: a file path"),
    ("--out is a file", [*DISTILL, "--out", "{afile}"], "is a file"),
    ("unknown suite", [*DISTILL, "--suite", "atari"], "unknown suite 'atari'"),
    ("--every 0", [*DISTILL, "--every", "0"], "--every 0 is out of range"),
    ("--delta-quantile 2", [*DISTILL, "--delta-quantile", "2"], "a number >= 0 and <= 1"),
    ("--w -1", [*DISTILL, "--w", "-1"], "--w -1 is out of range — valid: a number >= 0"),
    ("bad --labels", [*DISTILL, "--labels", "foo"], "--labels 'foo' is not a choice — valid: mixed, teacher, gt"),
]


INTERP = ["--suite", "metaworld", "--a", "{a}", "--b", "{b}", "--alpha", "0.5", "--out", "{out}"]
INTERP_CASES = [
    ("--alpha 1.5", [*INTERP, "--alpha", "1.5"], "--alpha 1.5 is out of range — valid: a number >= 0 and <= 1"),
    ("--alpha -0.1", [*INTERP, "--alpha=-0.1"], "--alpha -0.1 is out of range"),
    ("--alpha x", [*INTERP, "--alpha", "x"], "--alpha 'x' is not a number"),
    ("--alpha nan", [*INTERP, "--alpha", "nan"], "--alpha 'nan' is not a number"),
    ("--a empty", [*INTERP, "--a", "{empty}"], "--a: checkpoint file missing"),
    ("--b truncated", [*INTERP, "--b", "{trunc}"], "trunc/model.safetensors: cannot read weights"),
    ("--b of the other suite", [*INTERP, "--b", "{libero_student}"], "trained for suite 'libero_long'"),
    ("--b of another teacher", [*INTERP, "--b", "{c}"], "--a and --b must be students of one teacher"),
    ("--b of another shape", [*INTERP, "--b", "{other_shape}"], "differs from"),
    ("--out is --a", [*INTERP, "--out", "{a}"], "is --a — valid: a folder other than the two inputs"),
    ("--out is a file", [*INTERP, "--out", "{afile}"], "is a file"),
    ("unknown suite", [*INTERP, "--suite", "atari"], "unknown suite 'atari'"),
    ("no --alpha", ["--suite", "metaworld", "--a", "{a}", "--b", "{b}", "--out", "{out}"], "required: --alpha"),
]


COLLECT = ["--suite", "metaworld", "--tasks", "reach", "--demos", "1", "--out", "{out}.hdf5", "--no-progress"]
COLLECT_CASES = [
    ("unknown suite", [*COLLECT, "--suite", "atari"], "unknown suite 'atari'"),
    ("unknown task", [*COLLECT, "--tasks", "fly"], "unknown task 'fly'"),
    ("a task twice", [*COLLECT, "--tasks", "reach,reach"], "name a task twice"),
    ("--demos 0", [*COLLECT, "--demos", "0"], "--demos 0 is out of range"),
    ("--noise not numbers", [*COLLECT, "--noise", "a,b"], "--noise 'a,b' — valid: comma-separated numbers"),
    ("--noise of the wrong length", [*COLLECT, "--noise", "0.1,0.1"], "valid: 4 non-negative stds"),
    ("--noise negative", [*COLLECT, "--noise=-1,0,0,0"], "valid: 4 non-negative stds"),
    ("--noise without a value", [*COLLECT, "--noise", "-1,0,0,0"], "--noise expected one argument — valid: a value"),
    ("--no-images without a camera", [*COLLECT, "--no-images"], "has no camera images"),
    ("--out not HDF5", [*COLLECT, "--out", "{notdemo}"], "exists and is not an HDF5 file"),
    ("--out a folder", [*COLLECT, "--out", "{empty}"], "is a folder — valid: a file path"),
    ("resume with other post-success steps", [*COLLECT, "--out", "{demos}", "--post-success-steps", "3"],
     "was collected with post_success_steps=0 — valid: the same value to resume, or --overwrite"),
    ("resume with other noise", [*COLLECT, "--out", "{demos}", "--noise", "0.1,0.1,0.1,0.1"],
     "was collected with action noise None"),
    ("--max-attempts-factor 0", [*COLLECT, "--max-attempts-factor", "0"], "valid: a number > 0"),
    ("--seed-offset -1", [*COLLECT, "--seed-offset", "-1"], "--seed-offset -1 is out of range"),
]


MICRO = ["--size", "tiny", "--methods", "ar,jacobi", "--prefixes", "1", "--repeats", "1", "--warmup", "0",
         "--out", "{out}"]
MICRO_CASES = [
    ("checkpoint empty", [*MICRO, "--checkpoint", "{empty}"], "--checkpoint: checkpoint file missing"),
    ("checkpoint truncated", [*MICRO, "--checkpoint", "{trunc}"], "cannot read weights"),
    ("checkpoint config damaged", [*MICRO, "--checkpoint", "{badcfg}"], "corrupt or incomplete config"),
    ("no ar to compare with", [*MICRO, "--methods", "jacobi"], "--methods jacobi has no ar — valid: a list that"),
    ("fastv k beyond the layers", [*MICRO, "--methods", "ar,fastv:k=9"], "option k=9 is invalid"),
    ("default methods on a 2-layer model", MICRO[:2] + MICRO[4:], "--methods fastv:k=2,ratio=0.5: fastv: option k=2"),
    ("unknown decoder", [*MICRO, "--methods", "ar,beam"], "--methods beam: unknown decoder 'beam' — valid: ar,"),
    ("option of the wrong type", [*MICRO, "--methods", "ar,early_exit:x"], "sigma='x' must be int"),
    ("unknown size", [*MICRO, "--size", "huge"], "unknown model size 'huge' — valid: tiny, small, 3m"),
    ("--prefixes 0", [*MICRO, "--prefixes", "0"], "--prefixes 0 is out of range"),
    ("--weight-std 0", [*MICRO, "--weight-std", "0"], "valid: a number > 0"),
    ("--out is a file", [*MICRO, "--out", "{afile}"], "is a file"),
]


PAIRED_CASES = [
    ("not RUN:METHOD", ["nocolon", "{empty}:ar"], "'nocolon': expected RUN:METHOD — valid: a run folder or its"),
    ("no episodes there", ["{empty}:ar@teacher", "{empty}:ar@teacher"], "no episodes file at"),
    ("--boot 0", ["{empty}:ar", "{empty}:ar", "--boot", "0"], "--boot 0 is out of range — valid: an integer >= 1"),
    ("one argument", ["{empty}:ar"], "the following arguments are required: b"),
]
ABLATION_CASES = [
    ("a run without summary.csv", ["--suite", "metaworld", "--run", "{empty}", "--students", "student"],
     "no summary.csv there — valid: a run folder written by bench.run"),
    ("no --students", ["--suite", "metaworld", "--run", "{empty}"], "the following arguments are required: --students"),
]
HF_CHECK_CASES = [     # flags refused before `transformers` is needed: the same with or without the [hf] extra
    ("--prefixes 0", ["--prefixes", "0"], "--prefixes 0 is out of range — valid: an integer >= 1"),
    ("--weight-std 0", ["--weight-std", "0"], "--weight-std 0 is out of range — valid: a number > 0"),
]
REGRESS_CASES = [
    ("unknown suite", ["check", "--suite", "atari"], "--suite 'atari' is not a suite with a shipped teacher — valid:"),
    ("--tolerance 1", ["check", "--tolerance", "1"], "--tolerance 1 is out of range — valid: a number >= 0 and < 1"),
    ("--every 0", ["record", "--every", "0"], "--every 0 is out of range"),
    ("unknown subcommand", ["measure"], "command 'measure' is not a choice — valid: record, baseline, check"),
]


COMMANDS = {"bench.run": (bench_run.main, RUN_CASES), "training.train": (train.main, TRAIN_CASES),
            "training.distill": (distill.main, DISTILL_CASES), "training.interpolate": (interpolate.main, INTERP_CASES),
            "suites.collect": (collect.main, COLLECT_CASES), "bench.tools.micro": (micro.main, MICRO_CASES),
            "bench.report.paired": (paired.main, PAIRED_CASES), "bench.report.ablation": (ablation.main, ABLATION_CASES),
            "bench.tools.hf_check": (hf_check.main, HF_CHECK_CASES), "bench.tools.regress": (regress.main, REGRESS_CASES)}
ALL = [(cmd, *case) for cmd, (_, cases) in COMMANDS.items() for case in cases]


@pytest.mark.parametrize("command,argv,needle", [(c[0], *c[2:]) for c in ALL], ids=[f"{c[0]}: {c[1]}" for c in ALL])
def test_refused(command, argv, needle, inputs, tmp_path, monkeypatch, capsys):
    assert needle in refused(COMMANDS[command][0], argv, inputs, tmp_path, monkeypatch, capsys)


@pytest.mark.parametrize("module,argv,needle", [
    ("bench.run", ["--workers", "-1"], "error: --workers -1 is out of range — valid: an integer >= 0"),
    ("bench.run", ["--model", "{trunc}", "--tasks", "reach"], "cannot read weights"),
    ("bench.tools.micro", ["--methods", "jacobi"], "has no ar"),
    ("training.train", ["--suite", "metaworld", "--data", "{notdemo}"], "is not an HDF5 file"),
    ("training.distill", ["--suite", "metaworld", "--teacher", "{empty}"], "--teacher: checkpoint file missing"),
    ("training.interpolate", ["--suite", "metaworld", "--a", "{a}", "--b", "{c}", "--alpha", "0.5", "--out", "o"],
     "students of one teacher"),
    ("suites.collect", ["--suite", "metaworld", "--demos", "0"], "--demos 0 is out of range"),
    ("bench.report.paired", ["{empty}:ar", "{empty}:ar"], "no episodes file at"),
    ("bench.report.ablation", ["--suite", "metaworld", "--run", "{empty}", "--students", "student"], "no summary.csv"),
    ("bench.tools.hf_check", ["--prefixes", "0"], "--prefixes 0 is out of range"),
    ("bench.tools.regress", ["check", "--suite", "atari"], "is not a suite with a shipped teacher"),
])
def test_each_command_refuses_in_one_line_from_the_shell(module, argv, needle, inputs, tmp_path):
    """As a user runs it: a fresh interpreter, no debug variable, stderr exactly one line, the directory untouched."""
    env = {k: v for k, v in os.environ.items() if k != "VLA_DEBUG"}
    env["PYTHONPATH"] = str(ROOT)
    proc = subprocess.run([sys.executable, "-m", module, *(a.format(**inputs) for a in argv)], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.splitlines()) == 1 and LINE.fullmatch(proc.stderr.strip()), proc.stderr
    assert needle in proc.stderr
    assert not os.listdir(tmp_path)


def test_a_bug_is_one_line_and_status_1_and_its_traceback_needs_debug(monkeypatch, capsys):
    def broken():
        raise RuntimeError("a bug in the runner")
    monkeypatch.setattr(bench_run, "list_everything", broken)
    monkeypatch.delenv("VLA_DEBUG", raising=False)
    assert bench_run.main(["--list"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == ("error: internal error, not bad input: RuntimeError: a bug in the runner (rerun with --debug or "
                   "VLA_DEBUG=1 for the traceback, and report it)")
    with pytest.raises(RuntimeError, match="a bug in the runner"):
        bench_run.main(["--list", "--debug"])
    monkeypatch.setenv("VLA_DEBUG", "1")
    with pytest.raises(RuntimeError, match="a bug in the runner"):
        bench_run.main(["--list"])
