"""Plots of the speed-success trade-off: the frontier (every method) and the exit-point sweep (sigma).

The x axis is the speedup vs AR when the run has an AR row, else tok/s (a decoder run alone has nothing to divide
by, and still gets its plots). Frontier labels stay readable where methods cluster: points of one model that
coincide share one label (`early_exit(σ=16 | 12 | 8)`), and a label that would cover another moves up or down, tied
to its point by a thin line.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pandas as pd

# the order of decoders.base.FAMILIES (tests/bench/test_calls.py holds them equal): the report reads the families the
# episode rows carry and imports no decoder
FAMILY_ORDER = ("autoregressive", "visual pruning", "token reuse", "Jacobi", "consistency early exit", "speculative",
                "discrete diffusion")
EXIT_DECODERS = ("jacobi", "early_exit", "consistency", "ceed")    # the seed's exit-point family (none = Jacobi)
SIGMA_DECODERS = EXIT_DECODERS + ("one_forward",)
COINCIDE = 0.015        # points closer than this share of both axes' spans share one label
OFFSET = (4, 3)         # a label's place from its point, in points (mirrored left near the right edge)


def _short(label: str) -> str:
    return label.rsplit("@", 1)[0].replace("sigma=", "σ=")


def _yerr(g: pd.DataFrame):
    return [100 * (g["success"] - g["success_lo"]), 100 * (g["success_hi"] - g["success"])]


def speed_axis(t: pd.DataFrame) -> tuple[str, str]:
    """(column, axis title): the speedup vs AR where the run has the AR row it divides by, else tok/s."""
    if "speedup" in t and t["speedup"].notna().any():
        kinds = set(t["action_tokens"]) - {"-"} if "action_tokens" in t else set()
        return "speedup", ("speedup vs AR of the same action tokens (bins / FAST; tok/s, prefill included)"
                           if len(kinds) > 1 else "speedup vs AR (tok/s, prefill included)")
    return "tok_s_mean", "tok/s mean (prefill included; the run has no AR row to divide by)"


def _merge(labels: list[str]) -> str:
    """Labels of one decoder: what they share written once, what differs joined by " | " (`early_exit(σ=16 | 12)`)."""
    if len(labels) == 1:
        return labels[0]
    head = os.path.commonprefix(labels)
    head = head[:max(head.rfind(c) for c in "(=,") + 1]            # cut back to an option's start, "" if none
    tail = os.path.commonprefix([s[::-1] for s in labels])[::-1]
    starts = [i for i in (tail.find(")"), tail.find(",")) if i >= 0]
    tail = tail[min(starts):] if starts else ""                     # cut forward to an option's end
    middles = [s[len(head):len(s) - len(tail)] for s in labels]
    if not head or any(not m for m in middles) or any(len(head) + len(tail) > len(s) for s in labels):
        return " | ".join(labels)
    return head + " | ".join(middles) + tail


def shared_label(labels: list[str]) -> str:
    """One label for points that coincide: per decoder, what its labels share is written once and what differs is
    joined by " | " (`early_exit(σ=16)`, `early_exit(σ=12)` -> `early_exit(σ=16 | 12)`); decoders are joined by " / "
    (`jacobi / early_exit(σ=16 | 12 | 8)`)."""
    by_decoder: dict[str, list[str]] = {}
    for s in dict.fromkeys(labels):
        by_decoder.setdefault(s.split("(", 1)[0], []).append(s)
    return " / ".join(_merge(group) for group in by_decoder.values())


def clusters(x: np.ndarray, y: np.ndarray, xspan: float, yspan: float) -> list[list[int]]:
    """Groups of point indices linked by pairs closer than COINCIDE of each axis' span (single linkage)."""
    parent = list(range(len(x)))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for i in range(len(x)):
        for j in range(i):
            if abs(x[i] - x[j]) <= COINCIDE * xspan and abs(y[i] - y[j]) <= COINCIDE * yspan:
                parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for i in range(len(x)):
        groups.setdefault(root(i), []).append(i)
    return list(groups.values())


def _text_box(ann, renderer):
    """The label's text box, with some air around it: labels that touch read as one."""
    from matplotlib.text import Text  # matplotlib: only where a plot is drawn (--no-plots never loads it)
    from matplotlib.transforms import Bbox  # (as above)
    ann.update_positions(renderer)
    b = Text.get_window_extent(ann, renderer)
    return Bbox.from_extents(b.x0 - 6, b.y0 - 1, b.x1 + 6, b.y1 + 1)


def _places(dx: float, dy: float, line: float, lines: int = 30):
    """Where a label may go, nearest first: beside its point on its own side, then the other side, then whole lines
    up and down (+1, -1, +2, ...) on each side. -> (x offset, y offset, horizontal alignment)."""
    sides = [(dx, "left" if dx > 0 else "right"), (-dx, "right" if dx > 0 else "left")]
    for k in range(lines + 1):
        for up in ((1, -1) if k else (1,)):
            for x, ha in sides:
                yield x, dy + up * k * line, ha


def spread_labels(ax, labelled) -> None:
    """Give each label the nearest place (see _places) inside the axes where it covers no earlier label, no other
    label's data points and not the legend; a label moved off its line gets a thin line back to its point, drawn
    under the labels (each on a white box) so that no line crosses a label's text.
    `labelled`: (annotation, the data points (x, y) it names)."""
    from matplotlib.transforms import Bbox  # matplotlib: only where a plot is drawn
    renderer = ax.figure.canvas.get_renderer()
    frame = ax.get_window_extent(renderer)
    marks = [[Bbox.from_extents(x - 4, y - 4, x + 4, y + 4) for x, y in ax.transData.transform(np.asarray(pts))]
             for _, pts in labelled]
    legend = [ax.get_legend().get_window_extent(renderer)] if ax.get_legend() is not None else []
    placed = []
    for i, (ann, _) in enumerate(labelled):
        taken = placed + legend + [b for j, m in enumerate(marks) if j != i for b in m]
        (dx, dy), ha = ann.xyann, ann.get_horizontalalignment()
        line = ann.get_size() + 2                                   # one line, in points
        box = None
        for x, y, side in _places(dx, dy, line):
            ann.xyann = (x, y)
            ann.set_horizontalalignment(side)
            box = _text_box(ann, renderer)
            inside = frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1
            if inside and not any(box.overlaps(b) for b in taken):
                break
        else:                                                       # nowhere free: where it started
            ann.xyann = (dx, dy)
            ann.set_horizontalalignment(ha)
            box = _text_box(ann, renderer)
        if ann.xyann[1] != dy:          # moved off its line: a thin line from its point, under every label's box
            centre = ax.transData.inverted().transform(((box.x0 + box.x1) / 2, (box.y0 + box.y1) / 2))
            ax.plot([ann.xy[0], centre[0]], [ann.xy[1], centre[1]], color=ann.get_color(), lw=0.5, zorder=2.5,
                    clip_on=False)
        placed.append(box)


def frontier_plot(path: Path, t: pd.DataFrame) -> Path | None:
    """Speed (x) against success with its 95% interval (y), one point per method: each decoder family its own
    colour (the same family the same colour in every run's plot), each model its own marker (the AR row's model,
    the teacher, drawn as circles), each model's one-pass ceiling a dotted vertical line."""
    import matplotlib.pyplot as plt  # pyplot (~0.4 s): only where a plot is drawn
    from matplotlib.lines import Line2D  # (as above)
    col, title = speed_axis(t)
    tt = t[t[col].notna() & (t["tokens"] > 0)] if "tokens" in t else t[t[col].notna()]
    if tt.empty:
        return None
    # the family each row's episodes carry (runs before the column: one family, "other")
    tt = tt.assign(family=tt["family"].fillna("other") if "family" in tt else "other")
    teachers = set(t.loc[t["decoder"] == "ar", "model"])
    models = sorted(dict.fromkeys(tt["model"]), key=lambda m: (m not in teachers, m))
    # the first model (the teacher, when the run has an AR row) a circle; markers repeat past the eleventh model
    marks = ["o", "s", "^", "D", "v", "P", "X", "*", "h", "<", ">"]
    marker = {m: marks[i % len(marks)] for i, m in enumerate(models)}
    colour = {f: f"C{i}" for i, f in enumerate((*FAMILY_ORDER, "other"))}
    colour.update({f: f"C{len(colour) + i}" for i, f in enumerate(sorted(set(tt["family"]) - set(colour)))})
    fig, ax = plt.subplots(figsize=(11, 5.5))
    top = float(tt[col].max())
    ceilings = {}
    for (model, fam), g in tt.groupby(["model", "family"], sort=False):
        ax.errorbar(g[col], 100 * g["success"], yerr=_yerr(g), fmt=marker.get(model, "s"), color=colour[fam],
                    capsize=3)
    handles = [Line2D([], [], color=colour[f], marker="o", ls="", label=f) for f in colour if f in set(tt["family"])]
    for model in models:
        fams = set(tt.loc[tt["model"] == model, "family"])
        kind = "" if not teachers else "teacher" if model in teachers else \
            "diffusion policy" if fams == {"discrete diffusion"} else "student"
        kind = "" if kind in ("", model) else f" ({kind})"
        handles.append(Line2D([], [], color="black", marker=marker.get(model, "s"), ls="", label=f"{model}{kind}"))
        g = tt[tt["model"] == model]
        c = g["ceiling"].dropna() if col == "speedup" and "ceiling" in g else pd.Series(dtype=float)
        if len(c):
            ceilings[model] = float(c.iloc[0])
            ax.axvline(ceilings[model], color="grey", ls=":", lw=1)
            handles.append(Line2D([], [], color="grey", ls=":", label=f"one-pass ceiling, {model}: "
                                                                     f"{ceilings[model]:.2f}x"))
            top = max(top, ceilings[model])
    if col == "speedup":
        ax.axvline(1.0, color="grey", lw=0.8)
    ax.set_xlim(0, 1.08 * top)
    lo_y, hi_y = ax.get_ylim()
    hi_y += 0.1 * (hi_y - lo_y)                     # room above the top points (often 100%) for their labels
    ax.set_ylim(lo_y, hi_y)
    ax.set_yticks([y for y in ax.get_yticks() if lo_y <= y <= 100])       # a success rate: no tick above 100
    annotations = []
    for (_, fam), g in tt.groupby(["model", "family"], sort=False):
        xs, ys = g[col].to_numpy(float), 100 * g["success"].to_numpy(float)
        for group in clusters(xs, ys, 1.08 * top, hi_y - lo_y):
            x, y = float(xs[group].mean()), float(ys[group].mean())
            left = x > 0.75 * 1.08 * top                            # near the right edge: the label goes left
            ann = ax.annotate(shared_label([_short(g["method"].iloc[k]) for k in group]), (x, y), fontsize=7,
                              xytext=(-OFFSET[0] if left else OFFSET[0], OFFSET[1]), textcoords="offset points",
                              ha="right" if left else "left", color=colour[fam], zorder=3,
                              bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.85})
            annotations.append((ann, [(float(xs[k]), float(ys[k])) for k in group]))
    ax.set_xlabel(title)
    ax.set_ylabel("success rate % [95% CI]")
    ax.grid(alpha=0.3)
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))   # outside: covers no point
    fig.tight_layout()
    spread_labels(ax, sorted(annotations, key=lambda a: a[0].xy))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sigma_plot(path: Path, t: pd.DataFrame) -> Path | None:
    """Speed and success against the exit point, one line per model and decoder family; the exit points are evenly
    spaced categories (1, 2, 3, 4, 8, ...), and Jacobi to convergence sits at the right end as "none"."""
    import matplotlib.pyplot as plt  # pyplot (~0.4 s): only where a plot is drawn
    jt = t[t["decoder"].isin(SIGMA_DECODERS)].copy()
    if jt.empty:
        return None
    col, title = speed_axis(t)
    sigma = pd.to_numeric(jt["sigma"], errors="coerce")             # Jacobi's None (an object column alone) -> NaN
    sigmas = sorted({int(s) for s in sigma.dropna()})
    ticks = [str(s) for s in sigmas] + (["none"] if sigma.isna().any() else [])
    pos = {s: i for i, s in enumerate(ticks)}
    jt["x"] = [pos["none" if pd.isna(s) else str(int(s))] for s in sigma]
    # a line per model, decoder family and initial guess: Jacobi from the previous chunk is another curve, not a
    # second point at "none" on the random-guess one
    def family(r) -> str:
        init = re.search(r"init=(\w+)", str(r.get("method", "")))
        return " ".join(w for w in ("one_forward" if r["decoder"] == "one_forward" else "",
                                    f"init={init[1]}" if init and init[1] != "random" else "") if w)
    jt["family"] = [family(r) for _, r in jt.iterrows()]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for (model, fam), g in jt.groupby(["model", "family"], sort=False):
        g = g.sort_values("x")
        label = f"{model} {fam}".strip()
        ax[0].plot(g["x"], g[col], "o-", label=label)
        ax[1].errorbar(g["x"], 100 * g["success"], yerr=_yerr(g), fmt="o-", capsize=3, label=label)
    for a_, yl in zip(ax, (title.split(" (")[0] if col == "speedup" else "tok/s mean", "success rate %")):
        a_.set_xticks(range(len(ticks)), ticks)
        a_.set_xlabel("exit point sigma (none = Jacobi to convergence)")
        a_.set_ylabel(yl)
        a_.legend(fontsize=7)
        a_.grid(alpha=0.3)
    if col == "speedup":
        ax[0].axhline(1.0, color="grey", lw=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
