"""Latency in the loop: the control clock of a run (bench.run's --latency, --latency-scale, --control-hz,
--execution, --align), and the latency profiles (latency_profiles.json beside this file).

Without a clock (`--latency none`, the default) the world waits for the policy and nothing here runs. With one,
every call gets a time in seconds and a delay d in control steps:

- `measured`: the call's own wall time (`latency_s`) x scale. Real, but machine noise moves the delays, so two runs
  can differ.
- `profile:NAME`: the time a model of a named size on a named device would take for what the decoder did:
  overhead + prefill + its forward calls x their cost (`Profile.call_s`), x scale. It reads only counts the decode
  rows hold (iterations, speculative's draft passes), so the same command gives the same episodes.
- d = ceil(seconds x control_hz): a chunk that comes back between two control ticks is applied at the next tick (a
  controller acts on ticks), so any call that takes time costs at least one step; 0 only for a call of zero time
  (scale 0). A product within 1e-9 of an integer counts as that integer (12.5 ms x 80 Hz is 1 step, not 2).

`--execution sync`: the world waits (today's rollouts, same episodes); the clock only adds time columns: task time
= steps / control_hz + the calls' seconds. `--execution async`: the world does not wait (`Episode` in rollout.py):
a call is issued on the observation of its tick and its chunk arrives d ticks later; meanwhile the arm executes what
is left of the previous chunk, then holds (the suite's hold action). The next call is issued when the actions left
are no more than the previous call's delay (what a deployed controller knows of its own inference time; at d = 0
that is "when the queue is empty", so async at zero latency is sync). A chunk that arrives replaces what is left of
the one before (`superseded`), executed from its first action (`--align start`) or with its first d actions dropped
as stale, their time having passed (`--align time`, real-time chunking's naive baseline).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from decoders import get_decoder

PROFILES_FILE = Path(__file__).with_name("latency_profiles.json")
LATENCY_KINDS = ("none", "measured", "profile:NAME")
EXECUTIONS = ("sync", "async")
ALIGNS = ("start", "time")

# which forward calls a decoder's `iterations` count (the decode rows record the count, not the width), from what the
# decoder declares (decoders/base.py): the AR families' iterations are one-token steps on the cache; a fused
# decoder's first counted pass rides on the prefill (one_forward, speculative, the discrete-diffusion decoders);
# every other decoder (Jacobi's family, early exit, relaxed, a new one) is costed as block passes
STEP_FAMILIES = ("autoregressive", "visual pruning", "token reuse")


@dataclass(frozen=True)
class Profile:
    """Seconds per part of a call, for one model size on one device. `source` says where each number comes from."""
    name: str
    prefill_s: float                 # the prefill (for published figures: image encoding and prefill together)
    step_s: float                    # one one-token forward on the cache (an AR step)
    block_s: float                   # one block forward over the chunk on the cache (a Jacobi pass)
    fused_s: float                   # what a block adds when fused into the prefill (a fused decoder's first pass)
    overhead_s: float = 0.0          # per call, outside the model (observation encoding, detokenizing)
    draft_scale: float = 1.0         # a draft model's pass / the target's (1: a draft of the target's size)
    source: str = ""
    suite: str | None = None         # calibrated on this suite's models (None: any suite)
    extra: dict = field(default_factory=dict, compare=False)   # the derivation's inputs, for the record

    def call_s(self, decoder: str | None, rec: dict) -> float:
        """Seconds of one call from its record (policy.last): what `decoder` ran, at this profile's costs. A policy
        with no model (expert, random: no decoder, no tokens) takes none."""
        if not decoder or not rec.get("tokens"):
            return 0.0
        passes = int(rec.get("iterations") or 0)
        dec = get_decoder(decoder)
        if dec.family in STEP_FAMILIES:
            model = self.prefill_s + passes * self.step_s
        elif dec.fused:                             # iterations count the fused pass as one
            model = self.prefill_s + (self.fused_s if passes else 0.0) + max(passes - 1, 0) * self.block_s
        else:
            model = self.prefill_s + passes * self.block_s
        drafts = int((rec.get("extra") or {}).get("draft_passes") or 0)
        if drafts:                                  # the draft decodes as one_forward does: fused pass, then blocks
            model += self.draft_scale * (self.prefill_s + self.fused_s + (drafts - 1) * self.block_s)
        return self.overhead_s + model

    def record(self) -> dict:
        return {"name": self.name, "prefill_s": self.prefill_s, "step_s": self.step_s, "block_s": self.block_s,
                "fused_s": self.fused_s, "overhead_s": self.overhead_s, "draft_scale": self.draft_scale,
                "source": self.source, "suite": self.suite, **({"extra": self.extra} if self.extra else {})}


PROFILE_FIELDS = ("prefill_s", "step_s", "block_s", "fused_s", "overhead_s", "draft_scale")


def load_profiles(path: Path = PROFILES_FILE) -> dict[str, Profile]:
    table = json.loads(Path(path).read_text())
    return {name: profile_of({**entry, "name": name}) for name, entry in table.items()}


def profile_of(entry: dict) -> Profile:
    """A profile from its JSON entry (the table's, or the one meta.json carries to the workers)."""
    return Profile(entry["name"], *(float(entry.get(k, d)) for k, d in zip(PROFILE_FIELDS, (None,) * 4 + (0.0, 1.0))),
                   source=entry.get("source", ""), suite=entry.get("suite"), extra=entry.get("extra") or {})


def check_clock(latency: str, scale: float | None, execution: str, align: str | None, control_hz: float | None,
                suite, profiles: dict[str, Profile] | None = None) -> dict | None:
    """The run's clock settings, checked before any work -> the config the workers build their clock from (the
    profile's numbers and source included, so meta.json records them), or None for `--latency none`. Raises
    ValueError "<what>; valid: <what>" (the driver refuses it in one line)."""
    kind, _, name = latency.partition(":")
    if kind not in ("none", "measured", "profile") or (kind == "profile") != bool(name):
        raise ValueError(f"--latency {latency} is unknown; valid: {', '.join(LATENCY_KINDS)} (profiles: "
                         f"{', '.join(profiles or load_profiles())})")
    if kind == "none":
        ignored = [flag for flag, v in (("--latency-scale", scale), ("--control-hz", control_hz)) if v is not None]
        if ignored:
            raise ValueError(f"{' and '.join(ignored)} without --latency would be ignored; valid: --latency measured "
                             "or profile:NAME with them, or neither")
        if execution == "async":
            raise ValueError("--execution async with --latency none: the chunk would never be late, nothing to "
                             "overlap; valid: --latency measured or profile:NAME (--latency-scale 0 for zero "
                             "latency), or --execution sync")
        if align is not None:
            raise ValueError("--align without --execution async would be ignored; valid: --execution async "
                             "--latency measured|profile:NAME --align start|time, or no --align")
        return None
    if execution not in EXECUTIONS:
        raise ValueError(f"--execution {execution} is unknown; valid: {', '.join(EXECUTIONS)}")
    if align is not None and execution != "async":
        raise ValueError(f"--align {align} with --execution {execution} would be ignored (the world waits, nothing "
                         "is stale); valid: --execution async, or no --align")
    if align is not None and align not in ALIGNS:
        raise ValueError(f"--align {align} is unknown; valid: {', '.join(ALIGNS)}")
    if scale is not None and not (scale >= 0 and math.isfinite(scale)):
        raise ValueError(f"--latency-scale {scale} is out of range; valid: a number >= 0 (0: zero latency)")
    hz = control_hz if control_hz is not None else suite.control_hz
    if hz is None:
        raise ValueError(f"suite {suite.name} has no control rate of its own; valid: --control-hz F (env steps "
                         "per second)")
    if not (hz > 0 and math.isfinite(hz)):
        raise ValueError(f"--control-hz {hz} is out of range; valid: a number > 0 (env steps per second; "
                         f"{suite.name}'s own: {suite.control_hz})")
    cfg = {"latency": latency, "scale": 1.0 if scale is None else float(scale), "execution": execution,
           "align": align or "start", "control_hz": float(hz), "profile": None}
    if kind == "profile":
        profiles = profiles if profiles is not None else load_profiles()
        if name not in profiles:
            raise ValueError(f"--latency profile:{name}: no such profile; valid: "
                             + ", ".join(f"profile:{n}" for n in profiles) + f" (table: {PROFILES_FILE.name})")
        p = profiles[name]
        if p.suite is not None and p.suite != suite.name:
            fits = [n for n, q in profiles.items() if q.suite in (None, suite.name)]
            raise ValueError(f"--latency profile:{name} was calibrated on suite {p.suite}'s models, not "
                             f"{suite.name}'s; valid: " + ", ".join(f"profile:{n}" for n in fits))
        cfg["profile"] = p.record()
    return cfg


def describe(cfg: dict | None) -> str:
    """One line for tables: how the world waited."""
    if not cfg:
        return "the world waits for the policy (no latency model)"
    scale = "" if cfg["scale"] == 1 else f" x {cfg['scale']:g}"
    start = "time-aligned (stale actions dropped)" if cfg["align"] == "time" else "from their first action"
    how = (f"async, new chunks {start}" if cfg["execution"] == "async"
           else "sync (the world waits; task time adds the calls)")
    return f"latency {cfg['latency']}{scale}, control {cfg['control_hz']:g} Hz, execution {how}"


@dataclass(frozen=True)
class Clock:
    """What an episode needs of the run's clock: the seconds and steps of a call, the execution mode, the hold."""
    latency: str                    # measured | profile
    scale: float
    control_hz: float
    execution: str
    align: str
    profile: Profile | None
    hold: object                    # suite.hold_action: last action or None -> the action that holds the arm

    @property
    def overlaps(self) -> bool:
        return self.execution == "async"

    def seconds(self, decoder: str | None, rec: dict) -> float:
        if self.profile is None:
            return self.scale * float(rec.get("latency_s") or 0.0)
        return self.scale * self.profile.call_s(decoder, rec)

    def steps(self, seconds: float) -> int:
        # ceil, with products a rounding error above an integer counted as that integer (see the module note)
        return math.ceil(round(seconds * self.control_hz, 9))


def make_clock(cfg: dict | None, suite) -> Clock | None:
    """The worker's clock from the run's config (check_clock's), or None without one."""
    if not cfg:
        return None
    kind = cfg["latency"].partition(":")[0]
    return Clock(kind, float(cfg["scale"]), float(cfg["control_hz"]), cfg["execution"], cfg["align"],
                 profile_of(cfg["profile"]) if cfg.get("profile") else None, suite.hold_action)


def profile_from_run(eps, decs, model: str, name: str, source: str, suite: str | None) -> Profile:
    """A profile of this machine from a finished run's one-pass ceiling calibration (bench/report/ceiling.py's
    parts): prefill, 1-token step and (n-1)-token block = the medians over the model's episodes of the
    `calib_*_s` columns; overhead = the median over its calls of latency - prefill - decode; fused = the median over
    the run's one_forward calls (any model: their prefill is the fused pass) of their prefill time minus their
    model's calibrated prefill, or a whole block when the run has none."""
    calib = ["calib_prefill_s", "calib_step_s", "calib_block_s"]
    cal = eps.dropna(subset=calib) if all(c in eps for c in calib) else eps.iloc[0:0]
    e = cal[cal["model"] == model]
    d = decs[decs["method"].isin(e["method"].unique()) & (decs["tokens"] > 0)]
    if e.empty or d.empty:
        raise ValueError(f"the run has no calibrated episodes of model {model!r}; valid: "
                         f"{', '.join(sorted(cal['model'].unique())) or 'a run made by bench.run (calib_*_s columns)'}")
    prefill, step, block = (float(e[c].median()) for c in calib)
    num = d[["latency_s", "prefill_s", "decode_s"]].astype(float)
    overhead = float((num["latency_s"] - num["prefill_s"] - num["decode_s"]).median())
    own_prefill = cal.groupby("method")["calib_prefill_s"].median()
    fused_rows = decs[decs["method"].str.startswith("one_forward") & decs["method"].isin(own_prefill.index)]
    fused = (float((fused_rows["prefill_s"].astype(float) - fused_rows["method"].map(own_prefill)).median())
             if len(fused_rows) else block)
    return Profile(name, prefill, step, block, max(fused, 0.0), max(overhead, 0.0), 1.0, source, suite,
                   extra={"model": model, "episodes": len(e), "calls": len(d),
                          "one_forward_calls": len(fused_rows)})
