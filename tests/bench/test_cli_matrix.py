"""Every command a user is told about works alone, as typed, with plots on (issue 43): every registered decoder with
its defaults, the aliases, the expert and random policies, every preset (the libero_long one as `make bench
SUITE=libero_long` runs it), DESIGN's `--decoder early_exit --sigma 8` and the README's `bench.run` lines (read from
the README, cut to one episode). Each exits 0 and writes its summary, and the frontier and iteration plots where the
policy emits tokens (the exit-point plot where an exit-point decoder runs). Each runs once, in a fresh interpreter
as from the shell, on one task and one episode; the tests below it read the same runs (method order, headline rows,
blank cells, quiet robosuite)."""
import json
import logging
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pytest

from bench.report.frontier import SIGMA_DECODERS
from decoders import REGISTRY
from suites.quiet import ROBOSUITE_LOGGER, VERBOSE_ENV, quiet_robosuite

ROOT = Path(__file__).resolve().parents[2]
MW = ["--suite", "metaworld", "--tasks", "reach-v3", "--episodes", "1"]
LL_TASK = "stack_three_cubes"
# token_reuse needs camera tokens, which no Meta-World model has: a LIBERO-Long-like camera checkpoint
CAMERA = ["--suite", "libero_long", "--model", "teacher_perceived_v5_img", "--tasks", LL_TASK, "--episodes", "1"]
TOKENS = {"frontier.png", "iterations_hist.png"}
SIGMA = TOKENS | {"speedup_success_vs_sigma.png"}
# speculative decoding with each draft the issue names (decoders/speculative.py), checked against AR on every call
SPECULATIVE = ("ar@teacher", "speculative(draft=student)@teacher", "speculative(draft=student_fused)@teacher",
               "speculative(draft=prev)@teacher")
HEADLINE = ("ar@teacher", "jacobi(init=prev)@teacher", "ceed(sigma=1)@student", "one_forward(sigma=1)@student_fused")


@dataclass(frozen=True)
class Command:
    id: str
    argv: tuple
    plots: frozenset = frozenset()      # the PNG files the run must write, and no others
    out: bool = True                    # a run (writes a folder), or --list


def readme_commands() -> list[list[str]]:
    """The README's `bench.run` lines, as written (continuation lines joined, comments dropped)."""
    text = (ROOT / "README.md").read_text().replace("\\\n", " ")
    lines = [shlex.split(line, comments=True) for line in text.splitlines()
             if line.strip().startswith(".venv/bin/python -m bench.run")]
    return [argv[argv.index("bench.run") + 1:] for argv in lines]


def one_episode(argv: list[str]) -> list[str]:
    """A README line cut small: one episode, and its --out dropped (each test run gets its own folder)."""
    out, skip = [], False
    for i, arg in enumerate(argv):
        if skip:
            skip = False
            continue
        if arg in ("--episodes", "--out"):
            skip = True
            out += ["--episodes", "1"] if arg == "--episodes" else []
            continue
        out.append(arg)
    return out


def matrix() -> list[Command]:
    cmds = []
    for name in sorted(REGISTRY):
        argv = [*CAMERA, "--decoder", name, "--verbose"] if name == "token_reuse" else [*MW, "--decoder", name]
        cmds.append(Command(name, tuple(argv), frozenset(SIGMA if name in SIGMA_DECODERS else TOKENS)))
    cmds += [Command(alias, (*MW, "--decoder", alias), frozenset(SIGMA)) for alias in ("consistency", "ceed")]
    cmds += [Command(policy, (*MW, "--decoder", policy)) for policy in ("expert", "random")]
    cmds += [Command(f"preset {p}", (*MW, "--preset", p), frozenset(SIGMA)) for p in ("bench", "frontier", "table7")]
    cmds.append(Command("preset fast --check-ar", (*MW, "--preset", "fast", "--check-ar"), frozenset(SIGMA)))
    # `make bench SUITE=libero_long`, cut to one task and one episode
    cmds.append(Command("make bench SUITE=libero_long", ("--suite", "libero_long", "--preset", "bench", "--episodes",
                                                         "1", "--workers", "0", "--tasks", LL_TASK), frozenset(SIGMA)))
    cmds.append(Command("speculative drafts --check-ar", (*MW, "--methods", *SPECULATIVE, "--check-ar"),
                        frozenset(TOKENS)))
    cmds.append(Command("DESIGN early_exit --sigma 8", ("--decoder", "early_exit", "--sigma", "8", "--tasks", "reach",
                                                        "--episodes", "1"), frozenset(SIGMA)))
    for argv in readme_commands():
        argv = one_episode(argv)
        decoders = {a.split("@")[0].split("(")[0] for a in argv if "@" in a}
        plots = frozenset(SIGMA if decoders & set(SIGMA_DECODERS) else TOKENS) if "--list" not in argv else frozenset()
        cmds.append(Command("README " + " ".join(argv)[:60], tuple(argv), plots, out="--list" not in argv))
    return cmds


MATRIX = matrix()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Each command run once, from the shell, on first use: -> {id: (process, run folder)}."""
    done = {}

    def run(cmd: Command):
        if cmd.id not in done:
            out = tmp_path_factory.mktemp("run") / "out"
            argv = [sys.executable, "-m", "bench.run", *cmd.argv, *(["--out", str(out)] if cmd.out else [])]
            env = {k: v for k, v in os.environ.items() if k != VERBOSE_ENV}
            done[cmd.id] = (subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600), out)
        return done[cmd.id]
    return run


def by_id(name: str) -> Command:
    return next(c for c in MATRIX if c.id == name)


def test_the_matrix_holds_every_command_the_docs_name():
    ids = [c.id for c in MATRIX]
    assert set(REGISTRY) <= set(ids) and {"consistency", "ceed", "expert", "random"} <= set(ids)
    readme = [c for c in MATRIX if c.id.startswith("README")]
    assert any("--list" in c.argv for c in readme) and any("--trace" in c.argv for c in readme), readme


@pytest.mark.slow
@pytest.mark.parametrize("cmd", MATRIX, ids=[c.id for c in MATRIX])
def test_command_finishes_with_its_summary_and_plots(cmd, runs):
    proc, out = runs(cmd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    if not cmd.out:                                         # --list
        assert "decoders and options:" in proc.stdout and "presets:" in proc.stdout
        return
    assert (out / "summary.csv").is_file() and (out / "episodes.parquet").is_file()
    text = (out / "summary.md").read_text()
    assert text.startswith("## ") and "| method |" in text and "Metric definitions:" in text
    assert "| method |" in proc.stdout                      # the table is printed too
    # a value that does not apply is blank: never "nan", "nanx", "-x" or "-%"
    assert not re.search(r"\bnan|\| -x |\| -% ", text), [ln for ln in text.splitlines() if "nan" in ln or "-x" in ln]
    assert {p.name for p in out.glob("*.png")} == cmd.plots
    for png in cmd.plots:
        assert (out / png).stat().st_size > 5_000, png             # drawn, not an empty canvas
    if "--trace" in cmd.argv:                   # what the README's `rerun runs/first/traces/ceed*/push_ep000.rrd` opens
        assert list(out.glob("traces/ceed*/push_ep000.rrd")), sorted(out.rglob("*.rrd"))


@pytest.mark.slow
@pytest.mark.parametrize("name,suite", [("preset bench", "metaworld"), ("preset table7", "metaworld"),
                                        ("make bench SUITE=libero_long", "libero_long")])
def test_tables_keep_the_run_order_with_ar_first_and_bench_holds_the_headline_rows(name, suite, runs):
    proc, out = runs(by_id(name))
    assert proc.returncode == 0, proc.stderr[-3000:]
    given = json.loads((out / "meta.json").read_text())["config"]["methods"]
    summary = pd.read_csv(out / "summary.csv")
    ar = [m for m in given if m.startswith("ar@")]
    assert summary["method"].tolist() == ar + [m for m in given if m not in ar]
    tasks = pd.read_csv(out / "summary_tasks.csv")
    assert list(dict.fromkeys(tasks["method"])) == summary["method"].tolist()
    if name != "preset table7":
        assert set(HEADLINE) <= set(given), given           # `make bench` reproduces the README's headline rows
        # one_forward's prefill is its whole call: its decode-only columns do not apply (blank, not 44x)
        fused = summary.set_index("method").loc["one_forward(sigma=1)@student_fused"]
        assert pd.isna(fused["speedup_decode"]) and pd.isna(fused["tok_s_decode_mean"])
        row = next(ln for ln in (out / "summary.md").read_text().splitlines()
                   if ln.startswith("| one_forward(sigma=1)@student_fused |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[6] == "" and cells[7] == "" and cells[5].endswith("x"), cells
        assert (out / "table7.md").is_file()                # the student_fused row is no third model for Table 7


@pytest.mark.slow
def test_preset_fast_puts_both_tokenizations_side_by_side_each_against_its_own_ar(runs):
    proc, out = runs(by_id("preset fast --check-ar"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = pd.read_csv(out / "summary.csv").set_index("method")
    assert set(summary["action_tokens"]) == {"bins", "fast"}
    # every speedup divides by AR of its own tokens: each AR row is 1.00x and is a reference
    assert summary.loc[["ar@teacher", "ar@fast_teacher"], "speedup"].eq(1.0).all()
    assert summary.loc[["ar@teacher", "ar@fast_teacher"], "reference"].all()
    # the exact decoders of FAST tokens agree with FAST AR on every call, the end token included
    exact = ["jacobi@fast_teacher", "jacobi(init=prev)@fast_teacher", "speculative(draft=prev)@fast_teacher"]
    assert summary.loc[exact, "agreement_ar"].eq(1.0).all(), summary["agreement_ar"]
    tokens = pd.read_csv(out / "tokens.csv").set_index("method")
    fast = tokens[tokens["action_tokens"] == "fast"]
    assert (fast["tokens_mean"] < 16).all() and (tokens.loc["ar@teacher", "tokens_mean"] == 16)
    assert fast["no_end"].between(0, 1).all() and fast["undecodable"].between(0, 1).all()
    assert "| ar@fast_teacher | fast |" in (out / "tokens.md").read_text()
    decs = pd.read_parquet(out / "decodes.parquet")
    ar_fast = decs[decs["method"] == "ar@fast_teacher"]
    assert (ar_fast["iterations"] == ar_fast["tokens"] - 1).all()      # AR stops at its end token


@pytest.mark.slow
def test_speculative_at_r0_agrees_with_ar_on_every_call_and_hashes_its_drafts(runs):
    proc, out = runs(by_id("speculative drafts --check-ar"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = pd.read_csv(out / "summary.csv").set_index("method")
    assert summary.loc[list(SPECULATIVE), "agreement_ar"].eq(1.0).all(), summary["agreement_ar"]
    spec = list(SPECULATIVE[1:])
    assert summary.loc[spec, "accepted_per_verification"].gt(0).all()
    assert pd.isna(summary.loc[spec, "tok_s_decode_mean"]).all()        # its prefill verifies: no decode-only cells
    decs = pd.read_parquet(out / "decodes.parquet")
    rows = decs[decs["method"].isin(spec)]
    assert rows["accepted"].le(rows["tokens"]).all() and rows["iterations"].ge(1).all()
    drafted = rows["method"] != "speculative(draft=prev)@teacher"
    assert rows.loc[drafted, "draft_s"].gt(0).all() and rows.loc[~drafted, "draft_passes"].eq(0).all()
    hashes = json.loads((out / "meta.json").read_text())["checkpoint_sha256"]
    assert set(hashes) == {*SPECULATIVE, *(f"{m} draft" for m in SPECULATIVE[1:3])}, hashes
    assert hashes["speculative(draft=student)@teacher draft"] != hashes["speculative(draft=student_fused)@teacher draft"]


def test_token_reuse_on_metaworld_is_refused_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bench.run", *MW, "--decoder", "token_reuse", "--out",
                           str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert re.fullmatch(r"error: method token_reuse@teacher: .* — valid: .*on a model with camera tokens.*",
                        proc.stderr.strip()), proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_robosuite_chatter_shows_only_with_verbose(runs):
    """Workers and driver: a LIBERO-Long-like run prints none of robosuite's INFO/WARNING lines; with --verbose
    (the token_reuse row of the matrix) they are there."""
    quiet, _ = runs(by_id("make bench SUITE=libero_long"))
    listing, _ = runs(by_id("README --list"))               # --list loads the LIBERO-Long-like suite too
    loud, _ = runs(by_id("token_reuse"))
    assert quiet.returncode == 0 and loud.returncode == 0, (quiet.stderr[-2000:], loud.stderr[-2000:])
    for proc in (quiet, listing):
        assert "[robosuite" not in proc.stderr + proc.stdout, proc.stderr[-2000:]
    assert '[robosuite WARNING] The config has defined for the controller "legs"' in loud.stderr, loud.stderr[-2000:]


@pytest.mark.parametrize("verbose", [False, True])
def test_the_quiet_filter_drops_info_and_warning_but_never_errors_or_our_warnings(verbose, monkeypatch):
    monkeypatch.setenv(VERBOSE_ENV, "1" if verbose else "0")
    quiet_robosuite()
    seen = []

    class Keep(logging.Handler):
        def emit(self, record):
            seen.append((record.name, record.levelname, record.getMessage()))
    keep = Keep()
    robosuite, ours = logging.getLogger(ROBOSUITE_LOGGER), logging.getLogger("bench.execution.journal")
    for logger in (robosuite, ours):
        logger.addHandler(keep)
    level = robosuite.level
    robosuite.setLevel(logging.INFO)
    try:
        robosuite.info("Loading controller configuration from: BASIC.json")
        robosuite.warning('The config has defined for the controller "legs", but the robot does not have it')
        robosuite.error("the simulation became unstable")
        robosuite.warning("No private macro file found!")           # import chatter: dropped even with --verbose
        ours.warning("journal line 7 damaged: kept in episodes.jsonl.damaged")
    finally:
        robosuite.setLevel(level)
        for logger in (robosuite, ours):
            logger.removeHandler(keep)
    levels = [(name == ROBOSUITE_LOGGER, lvl) for name, lvl, _ in seen]
    assert levels == ([(True, "INFO"), (True, "WARNING")] if verbose else []) + [(True, "ERROR"), (False, "WARNING")]
