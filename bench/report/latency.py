"""Success against latency: the report of a latency sweep (bench.tools.latency_sweep), one bench.run folder per point.

    python -m bench.report.latency runs/latency/metaworld [--reference 'ar@teacher']

Per point (latency model x scale) and method: success with its 95% Wilson interval, the paired difference against
the reference method on the same episodes (bench/report/paired.py: 95% bootstrap over pairs, discordant counts),
the share of its own zero-latency success it keeps (against the sweep's scale-0 point, paired too), and what the
delays cost (delay steps, hold steps, real task time). Writes latency.md, latency.csv and latency.png (success
against the latency scale, or against the points in order when they are several profiles; one line per method)
into the sweep folder.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import pandas as pd

from bench.execution.latency import describe
from bench.report.cells import cell
from bench.report.paired import paired_difference
from bench.report.summary import LOOP_DEFINITIONS, in_run_order, wilson
from common.cli import Parser, command, refusing
from common.provenance import footer

BOOT = 2000            # bootstrap resamples per paired difference (a sweep has many)


def points(folder: Path) -> list[dict]:
    """The sweep's points in order (sweep.json's, else by latency and scale): {name, folder, clock, meta}."""
    order = {}
    if (folder / "sweep.json").is_file():
        order = {p: i for i, p in enumerate(json.loads((folder / "sweep.json").read_text())["points"])}
    found = []
    for run in sorted(p for p in folder.iterdir() if (p / "episodes.parquet").is_file() and (p / "meta.json").exists()):
        meta = json.loads((run / "meta.json").read_text())
        found.append({"name": run.name, "folder": run, "clock": meta["config"].get("clock"), "meta": meta})
    if not found:
        raise FileNotFoundError(f"{folder} holds no run folders (episodes.parquet + meta.json); valid: a folder "
                                "written by python -m bench.tools.latency_sweep")
    return sorted(found, key=lambda p: (order.get(p["name"], len(order)), _latency(p), _scale(p)))


def _latency(p) -> str:
    return (p["clock"] or {}).get("latency", "none")


def _scale(p) -> float:
    return (p["clock"] or {}).get("scale", 0.0) if p["clock"] else 0.0


def _zero(p) -> bool:
    """A point without latency: no clock, or a scale of 0 (async at zero latency is sync, tested)."""
    return not p["clock"] or p["clock"]["scale"] == 0


def method_order(episodes: list[pd.DataFrame], pts: list[dict]) -> list[str]:
    """Every method of the sweep, in the run's order with AR first."""
    return in_run_order(pd.concat([e["method"] for e in episodes]), pts[0]["meta"]["config"].get("methods"),
                        {m for e in episodes for m in e.loc[e["decoder"] == "ar", "method"]})


def check_reference(labels: list[str], reference: str | None) -> str:
    if reference is not None and reference not in labels:
        raise ValueError(f"--reference {reference}: the sweep has no such method; valid: {', '.join(labels)}")
    return reference or labels[0]


def sweep_table(pts: list[dict], reference: str | None = None) -> pd.DataFrame:
    """One row per (point, method)."""
    runs = [(p, pd.read_parquet(p["folder"] / "episodes.parquet"), pd.read_parquet(p["folder"] / "decodes.parquet"))
            for p in pts]
    labels = method_order([e for _, e, _ in runs], pts)
    ref = check_reference(labels, reference)
    zero = next((r for r in runs if _zero(r[0])), None)
    rows = []
    for p, eps, decs in runs:
        for label in labels:
            e = eps[eps["method"] == label]
            if e.empty:
                continue
            d = decs[decs["method"] == label]
            k, n = int(e["success"].sum()), len(e)
            lo, hi = wilson(k, n)
            row = {"point": p["name"], "latency": _latency(p), "scale": _scale(p), "method": label,
                   "success": k / n, "success_lo": lo, "success_hi": hi, "episodes": n,
                   "call_ms": 1e3 * d["delay_s"].median() if "delay_s" in d else 0.0,
                   "delay_steps": d["delay_steps"].mean() if "delay_steps" in d else 0.0,
                   "hold_steps": e["hold_steps"].mean() if "hold_steps" in e else 0.0,
                   "task_time_solved_s": _solved_time(e)}
            row.update(_paired("vs_ref", eps[eps["method"] == ref], e) if label != ref else {})
            if zero is not None:
                z = zero[1][zero[1]["method"] == label]
                row["kept"] = (k / n) / (z["success"].mean()) if len(z) and z["success"].mean() > 0 else math.nan
                if zero[0] is not p:
                    row.update(_paired("vs_zero", z, e))
            rows.append(row)
    return pd.DataFrame(rows).assign(reference=ref)


def _solved_time(e: pd.DataFrame) -> float:
    if "task_time_s" not in e:
        return math.nan
    solved = e.loc[e["success"].astype(bool), "task_time_s"]
    return float(solved.mean()) if len(solved) else math.nan


def _paired(prefix: str, a: pd.DataFrame, b: pd.DataFrame) -> dict:
    """b - a on the episodes both have, in points, with its interval and discordant counts; {} when none pair."""
    if a.empty or b.empty:
        return {}
    try:
        r = paired_difference(a, b, BOOT)
    except ValueError:               # no shared episode
        return {}
    return {f"{prefix}": r["difference"], f"{prefix}_lo": r["lo"], f"{prefix}_hi": r["hi"],
            f"{prefix}_pairs": r["pairs"], f"{prefix}_only_a": r["only_a"], f"{prefix}_only_b": r["only_b"]}


def _diff(r: dict, prefix: str) -> str:
    v = r.get(prefix)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return (f"{v:+.1f} [{r[f'{prefix}_lo']:+.1f}, {r[f'{prefix}_hi']:+.1f}] "
            f"({int(r[f'{prefix}_only_a'])}/{int(r[f'{prefix}_only_b'])})")


def to_markdown(t: pd.DataFrame, pts: list[dict]) -> str:
    ref = t["reference"].iloc[0]
    head = ["point", "method", "success [95% CI]", f"vs {ref}, points [95% CI] (only ref / only it)",
            "kept of zero-latency", "vs own zero latency", "call ms", "delay steps", "hold steps / episode",
            "task s (solved)", "episodes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t.to_dict("records"):
        lines.append("| " + " | ".join([
            r["point"], r["method"],
            f"{100 * r['success']:.1f} [{100 * r['success_lo']:.1f}, {100 * r['success_hi']:.1f}]",
            _diff(r, "vs_ref"), cell(100 * r.get("kept", math.nan), ".0f", "%"), _diff(r, "vs_zero"),
            cell(r["call_ms"], ".1f"), cell(r["delay_steps"], ".2f"), cell(r["hold_steps"], ".1f"),
            cell(r["task_time_solved_s"], ".2f"), str(r["episodes"])]) + " |")
    clocks = [f"- {p['name']}: {describe(p['clock'])}" for p in pts]
    profiles = {p["clock"]["profile"]["name"]: p["clock"]["profile"] for p in pts
                if p["clock"] and p["clock"].get("profile")}
    sources = [f"- profile {n}: prefill {1e3 * q['prefill_s']:.2f} ms, step {1e3 * q['step_s']:.2f} ms, block "
               f"{1e3 * q['block_s']:.2f} ms, fused {1e3 * q['fused_s']:.2f} ms, overhead {1e3 * q['overhead_s']:.2f} "
               f"ms. Source: {q['source']}" for n, q in profiles.items()]
    return "\n".join(lines) + "\n\nPoints:\n" + "\n".join(clocks) + ("\n\nProfiles:\n" + "\n".join(sources)
                                                                        if sources else "")


def plot(path: Path, t: pd.DataFrame) -> Path:
    import matplotlib  # only where the plot is drawn
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # pyplot (~0.4 s): as above
    order = list(dict.fromkeys(t["point"]))
    kinds = set(t.loc[t["scale"] > 0, "latency"])
    numeric = len(kinds) <= 1            # one latency model at several scales: the scale is the x axis
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    methods = list(dict.fromkeys(t["method"]))
    span = (t["scale"].max() - t["scale"].min() if numeric else len(order) - 1) or 1.0
    for j, label in enumerate(methods):
        r = t[t["method"] == label]
        # each method a little to the side, so that equal successes do not hide each other's markers and intervals
        x = (r["scale"] if numeric else r["point"].map(order.index)) + 0.012 * span * (j - (len(methods) - 1) / 2)
        y = 100 * r["success"]
        err = [y - 100 * r["success_lo"], 100 * r["success_hi"] - y]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
    if numeric:
        ax.set_xlabel(f"latency scale (x {next(iter(kinds), 'none')})")
    else:
        ax.set_xticks(range(len(order)), order, rotation=20, ha="right", fontsize=7)
        ax.set_xlabel("latency point")
    ax.set_ylabel("success % [95% CI]")
    ax.set_ylim(-2, 102)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(folder: str | Path, reference: str | None = None, with_plot: bool = True) -> str:
    folder = Path(folder)
    pts = points(folder)
    t = sweep_table(pts, reference)
    t.to_csv(folder / "latency.csv", index=False)
    meta = pts[0]["meta"]
    c = meta["config"]
    text = (f"## {c['suite']}: success against latency, {len(c['tasks'])} task(s) x {c['episodes']} episode(s) per "
            f"point\n\n{to_markdown(t, pts)}\n\nDifferences are in points, the method minus the reference (or minus "
            "itself at the zero-latency point), on the episodes both ran (95% paired bootstrap); kept = success / "
            f"its success at the zero-latency point.\n\n{LOOP_DEFINITIONS}\n\n"
            f"{footer(meta['environment'], c.get('threads_per_worker'))}")
    (folder / "latency.md").write_text(text + "\n")
    if with_plot:
        plot(folder / "latency.png", t)
    return text


def parse_args(argv):
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", help="a sweep folder (python -m bench.tools.latency_sweep --out)")
    ap.add_argument("--reference", help="the method the others are paired against (default: the first AR method)")
    ap.add_argument("--no-plot", action="store_true")
    return ap.parse_args(argv)


@command
def main(argv=None) -> int:
    a = parse_args(argv)
    with refusing():                 # the folder and the reference named: the user's input
        if not Path(a.folder).is_dir():
            raise FileNotFoundError(f"{a.folder} is not a folder; valid: a sweep folder")
        pts = points(Path(a.folder))
        check_reference(method_order([pd.read_parquet(p["folder"] / "episodes.parquet") for p in pts], pts),
                        a.reference)
    print(write_report(a.folder, a.reference, not a.no_plot))
    return 0


if __name__ == "__main__":
    sys.exit(main())
