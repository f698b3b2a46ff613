"""Latency sweep: one bench.run per latency point into one folder, then its report (bench/report/latency.py).

    python -m bench.tools.latency_sweep --suite metaworld --preset closing --profiles openvla-7b-h100 \\
        --scales 0 0.25 0.5 1 --execution async --episodes 2 --out runs/latency/metaworld

A point is (latency model, scale): every name of --profiles (a profile of bench/execution/latency_profiles.json, or
`measured` for the calls' wall time) at every --scales value; scale 0 is the zero-latency point each method's
success is compared with (run once, under the first profile). The methods, tasks and episodes are the same at every
point, so every difference is paired.
A point whose run is complete is kept; an interrupted one is resumed; the report is written again at the end.
Defaults are small (2 episodes per task, scales 0 0.5 1): a few minutes for Meta-World on a 2-core CPU.

Calibrating a profile of this machine from a finished run's one-pass ceiling calibration (any bench.run folder: its
episodes carry calib_*_s):

    python -m bench.tools.latency_sweep --calibrate results/metaworld/fused_ep0_49 --model teacher --name cpu-here
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import pandas as pd

from bench import run as bench_run
from bench.execution.latency import ALIGNS, EXECUTIONS, PROFILES_FILE, check_clock, load_profiles, profile_from_run
from bench.methods import parse_method
from bench.report.latency import write_report
from bench.validate import check_models
from common.cli import Parser, Refused, command, int_at_least, number_in, output_path, refusing
from common.files import atomic_write_text
from suites import get_suite

# the decoders the closing figures compare: AR, Jacobi from the previous chunk, CEED at sigma = 1, the fused
# student in one forward call
PRESETS = {"closing": ["ar@teacher", "jacobi(init=prev)@teacher", "ceed(sigma=1)@student",
                       "one_forward(sigma=1)@student_fused"]}


def parse_args(argv):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="metaworld")
    ap.add_argument("--methods", nargs="+", metavar="METHOD", help="methods as bench.run --methods takes them")
    ap.add_argument("--preset", choices=sorted(PRESETS), help="closing: " + ", ".join(PRESETS["closing"])
                    + " (the default without --methods)")
    ap.add_argument("--profiles", nargs="+", default=["openvla-7b-h100"], metavar="NAME",
                    help="latency models: profile names (bench/execution/latency_profiles.json) or `measured` "
                         "(default openvla-7b-h100)")
    ap.add_argument("--scales", nargs="+", type=number_in(0), default=[0.0, 0.5, 1.0], metavar="S",
                    help="latency scales, each >= 0 (default 0 0.5 1; 0 is the zero-latency point)")
    ap.add_argument("--execution", choices=EXECUTIONS, default="async")
    ap.add_argument("--align", choices=ALIGNS, help="--execution async: start (default) | time")
    ap.add_argument("--control-hz", type=number_in(0, lo_open=True), help="default: the suite's own")
    ap.add_argument("--tasks", help="comma-separated tasks (default: all of the suite)")
    ap.add_argument("--episodes", type=int_at_least(1), default=2, help="episodes per task and point (default 2)")
    ap.add_argument("--first-episode", type=int_at_least(0), default=0)
    ap.add_argument("--workers", type=int_at_least(0), default=0, help="bench.run --workers (0: one per core)")
    ap.add_argument("--batch-envs", type=int_at_least(1), default=1)
    ap.add_argument("--reference", help="the report's reference method (default: the first AR method)")
    ap.add_argument("--out", help="the sweep folder (default runs/latency/<suite>_<date>)")
    ap.add_argument("--calibrate", metavar="RUN", help="instead of a sweep: add a profile of this machine made from "
                                                       "RUN's one-pass ceiling calibration to the profile table")
    ap.add_argument("--model", default="teacher", help="--calibrate: the model of RUN whose calibration to use")
    ap.add_argument("--name", help="--calibrate: the new profile's name (default cpu-<suite>-<model>)")
    ap.add_argument("--profiles-file", default=str(PROFILES_FILE), help="--calibrate: the table to add it to")
    return ap.parse_args(argv)


def latency_flag(name: str) -> str:
    return "measured" if name == "measured" else f"profile:{name}"


def point_name(name: str, scale: float) -> str:
    return f"{name}_x{scale:g}"


def check_methods(a, suite, methods: list[str]) -> None:
    """The methods, tasks and reference, checked before the sweep folder exists (as bench.run checks them)."""
    parsed = [parse_method(a.suite, m) for m in methods]
    check_models(suite, parsed, None)
    for t in (a.tasks.split(",") if a.tasks else []):
        suite.task(t)
    labels = [m.label for m in parsed]
    if a.reference is not None and a.reference not in labels:
        raise ValueError(f"--reference {a.reference} is not among the methods; valid: {', '.join(labels)}")


def plan(a, suite) -> list[tuple[str, str, float]]:
    """-> (point folder name, --latency value, scale) for every point, each checked as bench.run would check it."""
    profiles = load_profiles()
    if len(set(a.scales)) < len(a.scales) or len(set(a.profiles)) < len(a.profiles):
        raise ValueError(f"--profiles {' '.join(a.profiles)} --scales {' '.join(map(str, a.scales))} repeats a value;"
                         " valid: each once")
    out = []
    for name in a.profiles:
        for s in a.scales:
            check_clock(latency_flag(name), s, a.execution, a.align, a.control_hz, suite, profiles)
            if s == 0 and name != a.profiles[0]:       # zero latency is one point whatever the profile
                continue
            out.append((point_name(name, s), latency_flag(name), s))
    return out


def run_point(a, methods: list[str], folder: Path, latency: str, scale: float) -> int:
    args = ["--suite", a.suite, "--methods", *methods, "--episodes", str(a.episodes), "--first-episode",
            str(a.first_episode), "--workers", str(a.workers), "--batch-envs", str(a.batch_envs), "--no-plots",
            "--latency", latency, "--latency-scale", f"{scale:g}", "--execution", a.execution, "--out", str(folder)]
    args += ["--tasks", a.tasks] if a.tasks else []
    args += ["--align", a.align] if a.align else []
    args += ["--control-hz", f"{a.control_hz:g}"] if a.control_hz else []
    meta = folder / "meta.json"
    if meta.is_file():
        if json.loads(meta.read_text()).get("status") == "complete":
            print(f"{folder.name}: complete, kept")
            return 0
        args.append("--resume")
    return bench_run.main(args)


def calibrate(a) -> int:
    with refusing():
        run = Path(a.calibrate)
        if not (run / "episodes.parquet").is_file():
            raise FileNotFoundError(f"--calibrate {run}: no episodes.parquet there; valid: a bench.run folder")
        meta = json.loads((run / "meta.json").read_text())
        table_path = Path(a.profiles_file)
        table = json.loads(table_path.read_text()) if table_path.is_file() else {}
        suite = meta["config"]["suite"]
        name = a.name or f"cpu-{suite}-{a.model}"
        if name in table:
            raise ValueError(f"--name {name}: the table {table_path} has that profile already; valid: another --name")
        env = meta["environment"]
        source = (f"this machine's one-pass ceiling calibration in {run} (bench.run: TokenPolicy.calibrate at each "
                  f"episode's start, medians over the episodes of model {a.model}; per-call overhead and the fused "
                  f"pass from its decode rows): {env.get('device')}, {env.get('cpu_count')} cores, "
                  f"{meta['config'].get('threads_per_worker')} torch thread(s) per worker, "
                  f"{meta['config'].get('workers')} workers, torch {env.get('versions', {}).get('torch')}, "
                  f"{env.get('date')}. For models of that size on that machine only.")
        prof = profile_from_run(pd.read_parquet(run / "episodes.parquet"), pd.read_parquet(run / "decodes.parquet"),
                                a.model, name, source, suite)
    entry = {k: v for k, v in prof.record().items() if k != "name"}
    table[name] = entry
    atomic_write_text(table_path, json.dumps(table, indent=1) + "\n")
    print(f"{table_path}: added profile {name}:\n{json.dumps(entry, indent=1)}")
    return 0


@command
def main(argv=None) -> int:
    a = parse_args(argv)
    if a.calibrate:
        return calibrate(a)
    if a.methods and a.preset:
        raise Refused("--methods with --preset", "one of them")
    methods = a.methods or PRESETS[a.preset or "closing"]
    with refusing():
        suite = get_suite(a.suite)
        todo = plan(a, suite)
        check_methods(a, suite, methods)
    out = Path(a.out or f"runs/latency/{a.suite}_{time.strftime('%Y%m%d-%H%M%S')}")
    output_path("--out", out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "sweep.json", json.dumps({"points": [p for p, _, _ in todo], "methods": methods,
                                                      "argv": sys.argv[1:] if argv is None else argv}, indent=1))
    for name, latency, scale in todo:
        print(f"== point {name}: --latency {latency} --latency-scale {scale:g}")
        rc = run_point(a, methods, out / name, latency, scale)
        if rc != 0:
            print(f"error: point {name} stopped with status {rc}; the points before it are kept — valid: the same "
                  "command again, to resume", file=sys.stderr)
            return rc
    print(write_report(out, a.reference))
    return 0


if __name__ == "__main__":
    sys.exit(main())
