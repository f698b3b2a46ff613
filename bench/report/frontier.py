"""Plots of the speed-success trade-off: the frontier (every method) and the exit-point sweep (sigma)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

EXIT_DECODERS = ("jacobi", "early_exit", "consistency", "ceed")    # the seed's exit-point family (none = Jacobi)
SIGMA_DECODERS = EXIT_DECODERS + ("one_forward",)


def _short(label: str) -> str:
    return label.rsplit("@", 1)[0].replace("sigma=", "σ=")


def _yerr(g: pd.DataFrame):
    return [100 * (g["success"] - g["success_lo"]), 100 * (g["success_hi"] - g["success"])]


def frontier_plot(path: Path, t: pd.DataFrame) -> Path | None:
    """Speedup vs AR (x) against success with its 95% interval (y), one point per method; each model its own colour
    and marker (the AR row's model, the teacher, drawn as circles), its one-pass ceiling a dashed vertical line."""
    import matplotlib.pyplot as plt
    tt = t[t["speedup"].notna() & (t["tokens"] > 0)] if "tokens" in t else t[t["speedup"].notna()]
    if tt.empty:
        return None
    teachers = set(t.loc[t["decoder"] == "ar", "model"])
    models = sorted(dict.fromkeys(tt["model"]), key=lambda m: (m not in teachers, m))
    markers = iter(["s", "^", "D", "v", "P", "X"])
    fig, ax = plt.subplots(figsize=(8, 5))
    top = float(tt["speedup"].max())
    for i, model in enumerate(models):
        g = tt[tt["model"] == model]
        colour = f"C{i}"
        kind = "teacher" if model in teachers else "student"
        ax.errorbar(g["speedup"], 100 * g["success"], yerr=_yerr(g), fmt="o" if model in teachers else next(markers, "s"),
                    color=colour, capsize=3, label=f"{model} ({kind})")
        for r in g.itertuples():
            ax.annotate(_short(r.method), (r.speedup, 100 * r.success), fontsize=7, xytext=(4, 3),
                        textcoords="offset points", color=colour)
        c = g["ceiling"].dropna() if "ceiling" in g else pd.Series(dtype=float)
        if len(c):
            ax.axvline(float(c.iloc[0]), color=colour, ls="--", lw=1,
                       label=f"one-pass ceiling, {model}: {float(c.iloc[0]):.2f}x")
            top = max(top, float(c.iloc[0]))
    ax.axvline(1.0, color="grey", lw=0.8)
    ax.set_xlim(0, 1.08 * top)
    ax.set_xlabel("speedup vs AR (tok/s, prefill included)")
    ax.set_ylabel("success rate % [95% CI]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sigma_plot(path: Path, t: pd.DataFrame) -> Path | None:
    """Speedup and success against the exit point, one line per model and decoder family; the exit points are evenly
    spaced categories (1, 2, 3, 4, 8, ...), and Jacobi to convergence sits at the right end as "none"."""
    import matplotlib.pyplot as plt
    jt = t[t["decoder"].isin(SIGMA_DECODERS)].copy()
    if jt.empty:
        return None
    sigmas = sorted({int(s) for s in jt["sigma"].dropna()})
    ticks = [str(s) for s in sigmas] + (["none"] if jt["sigma"].isna().any() else [])
    pos = {s: i for i, s in enumerate(ticks)}
    jt["x"] = [pos["none" if s != s else str(int(s))] for s in jt["sigma"]]
    jt["family"] = np.where(jt["decoder"] == "one_forward", "one_forward", "")
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for (model, fam), g in jt.groupby(["model", "family"], sort=False):
        g = g.sort_values("x")
        label = f"{model} {fam}".strip()
        ax[0].plot(g["x"], g["speedup"], "o-", label=label)
        ax[1].errorbar(g["x"], 100 * g["success"], yerr=_yerr(g), fmt="o-", capsize=3, label=label)
    for a_, yl in zip(ax, ("speedup vs AR (tok/s)", "success rate %")):
        a_.set_xticks(range(len(ticks)), ticks)
        a_.set_xlabel("exit point sigma (none = Jacobi to convergence)")
        a_.set_ylabel(yl)
        a_.legend(fontsize=7)
        a_.grid(alpha=0.3)
    ax[0].axhline(1.0, color="grey", lw=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
