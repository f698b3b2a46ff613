"""One episode: reset on its seed, ask the policy for chunks and step them, record every call. An exception
inside the episode (environment or policy), a non-finite observation or non-finite prefill logits
(bench.execution.policy) end it as a failure with its error text; the run goes on.

`Episode` is the rollout as a state machine (begin; at each control tick: a chunk that arrives now, a call when one
is due, one step; finish), so that `run_episode` and the lockstep loop of bench.execution.batched, which steps several
environments one action at a time and decodes for those whose queue ran dry, share one definition of an episode.

With a clock (bench.execution.latency: --latency measured|profile:NAME) every call also gets its seconds and its
delay in control steps. `sync`: the world waits, so the episode is the same as without a clock. `async`: the chunk
of a call issued at tick t is installed at tick t + d; the ticks between execute what is left of the previous chunk,
then the suite's hold action. Per call the rows record the delay, the stale actions dropped (--align time), the
hold steps spent waiting for it, the actions of the previous chunk it replaced and its own actions executed.
"""
from __future__ import annotations

import time
import traceback

import numpy as np

from bench.execution.policy import warm_up

DECODE_FIELDS = ("latency_s", "prefill_s", "decode_s", "tokens", "actions", "iterations", "fixed_tokens", "fixed_by_input", "fast_forward", "converged",
                 "agreement_ar", "action_l1_ar", "non_action", "batch_size", "latency_share_s",
                 "reused_tokens", "token_ids", "forward_calls", "no_end", "undecodable")
# a call's record under a clock (bench.execution.latency), in its decode row
CLOCK_FIELDS = ("delay_s", "delay_steps", "stale_dropped", "hold_steps", "superseded", "executed")


class Episode:
    def __init__(self, env, policy, task, seed: int, trace=None, max_steps: int | None = None,
                 index: int | None = None, clock=None):
        self.env, self.policy, self.task, self.seed, self.trace, self.index = env, policy, task, seed, trace, index
        self.max_steps = max_steps or task.max_steps
        self.decodes: list[dict] = []
        self.steps, self.success, self.subgoals, self.error, self.calib = 0, False, 0, None, {}
        self.obs, self.queue, self.done, self.t0 = None, [], False, time.perf_counter()
        self.clock = clock                 # None: the world waits and no time is modelled (today's rollouts)
        self.pending = None                # async: (tick it arrives, chunk, its decode row) of the call in flight
        self.current = None                # the decode row of the chunk being executed
        self.expected = 0                  # async: the last call's delay, the lead the next call is issued with
        self.last_action = None            # what the arm was last commanded (the hold keeps its gripper)

    def guard(self, fn, *args):
        """Run one part of the episode; an exception ends it as a failure (its error text kept), not the run."""
        if self.done:
            return
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001  (an episode's crash is a failed episode, not a crashed run)
            self.fail(e)

    def fail(self, e: BaseException) -> None:
        self.error = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=3)}"
        self.success, self.done = False, True

    def begin(self) -> None:
        self.obs, _ = self.env.reset(seed=self.seed)
        _check_finite(self.obs, 0)
        self.policy.reset(self.task, self.seed)
        stats = self._render_stats()
        if stats is not None:
            stats(reset=True)

    def _render_stats(self):
        """The env's frame counter (suites whose env renders camera frames on demand), or None."""
        return getattr(getattr(self.env, "unwrapped", self.env), "render_stats", None)

    def restart_clock(self) -> None:
        """After warm-up calls on this episode's first observation: the policy's state and the clock start again."""
        self.policy.reset(self.task, self.seed)
        self.t0 = time.perf_counter()

    def calibrate(self) -> None:
        if hasattr(self.policy, "calibrate"):      # the one-pass ceiling's parts, on this episode's first prefix
            t_cal = time.perf_counter()
            self.calib = {f"calib_{k}": v for k, v in self.policy.calibrate(self.observation()).items()}
            self.t0 += time.perf_counter() - t_cal  # not part of the episode's wall time
        self.done = self.steps >= self.max_steps

    @property
    def needs_chunk(self) -> bool:
        """A call is due: the queue is empty (the world waits), or, async, no call is in flight and the actions left
        are no more than the last call's delay (its chunk would come back as they run out)."""
        if self.done:
            return False
        if self.clock is None or not self.clock.overlaps:
            return not self.queue
        return self.pending is None and len(self.queue) <= self.expected

    @property
    def can_step(self) -> bool:
        """There is an action for this tick: a queued one, or (async, waiting for a chunk) the hold."""
        return not self.done and bool(self.queue or (self.pending is not None and self.clock.overlaps))

    def observation(self) -> dict:
        return _with_image(self.env, self.policy, self.obs)

    def take(self, chunk) -> None:
        """The chunk the policy returned for the current observation (its record in policy.last)."""
        rec = self.policy.last or {}
        # a decoder's own records (DecodeResult.extra: speculative's accepted tokens, draft time) as columns of its
        # rows; the common fields win a name clash
        extra = {k: _plain(v) for k, v in (rec.get("extra") or {}).items()}
        self.decodes.append({"step": self.steps, **extra, **{k: _plain(rec.get(k)) for k in DECODE_FIELDS}})
        if self.trace is not None and rec.get("tokens"):
            self.trace.decode(self.steps, rec)
        if self.clock is None:
            self.queue = list(chunk)
            return
        row = self.decodes[-1]
        seconds = self.clock.seconds(getattr(getattr(self.policy, "decoder", None), "name", None), rec)
        delay = self.clock.steps(seconds)
        row.update(dict.fromkeys(CLOCK_FIELDS, 0), delay_s=seconds, delay_steps=delay)
        if not self.clock.overlaps:                   # sync: the world waited `seconds`; the chunk starts now
            self._install(list(chunk), row)
            return
        self.pending, self.expected = (self.steps + delay, list(chunk), row), delay
        self.arrive()                                 # d = 0: installed at this tick, as sync would

    def arrive(self) -> None:
        """Async: the chunk in flight is due at this tick: it replaces what is left of the previous one, its first d
        actions dropped with --align time (planned for ticks already past)."""
        if self.pending is None or self.pending[0] > self.steps:
            return
        _, chunk, row = self.pending
        self.pending = None
        if self.clock.align == "time":
            row["stale_dropped"] = min(row["delay_steps"], len(chunk))
            chunk = chunk[row["stale_dropped"]:]
        self._install(chunk, row)

    def _install(self, chunk: list, row: dict) -> None:
        row["superseded"] = len(self.queue)
        self.queue, self.current = chunk, row

    def step(self) -> None:
        if self.queue or self.clock is None:
            a = self.queue.pop(0)
            if self.current is not None:
                self.current["executed"] += 1
        else:                                         # async, the chunk not back yet: the arm holds
            a = self.clock.hold(self.last_action)
            self.pending[2]["hold_steps"] += 1
        self.last_action = a
        self.obs, _, terminated, truncated, info = self.env.step(a)
        self.steps += 1
        _check_finite(self.obs, self.steps)
        self.success = self.success or bool(info.get("success", False))
        self.subgoals = max(self.subgoals, int(info.get("subgoals", 0)))
        if self.trace is not None:
            self.trace.step(self.steps, self.obs, a)
        if self.success or terminated or truncated or self.steps >= self.max_steps:
            self.done = True

    def finish(self) -> tuple[dict, list[dict]]:
        wall = time.perf_counter() - self.t0
        if self.trace is not None:
            self.trace.close(self.success, self.error)
        stats = self._render_stats()
        return {"success": bool(self.success), "subgoals": int(self.subgoals), "n_subgoals": self.task.n_subgoals,
                "steps": self.steps, "wall_s": wall, "loop_hz": self.steps / wall if wall > 0 else np.nan,
                "error": self.error, **self.calib, **self._clock_columns(),
                **(stats() if stats is not None else {})}, self.decodes

    def _clock_columns(self) -> dict:
        """Under a clock: the episode in simulated seconds. task_time_s = steps / control rate, plus the calls'
        seconds when the world waited for them (sync); hold steps and stale actions summed over the calls."""
        if self.clock is None:
            return {}
        inference = float(sum(d.get("delay_s") or 0.0 for d in self.decodes))
        sim = self.steps / self.clock.control_hz
        return {"control_hz": self.clock.control_hz, "inference_s": inference,
                "task_time_s": sim + (0.0 if self.clock.overlaps else inference),
                "hold_steps": int(sum(d.get("hold_steps") or 0 for d in self.decodes)),
                "stale_dropped": int(sum(d.get("stale_dropped") or 0 for d in self.decodes))}


def run_episode(env, policy, task, seed: int, trace=None, max_steps: int | None = None,
                warmup_calls: int = 0, clock=None) -> tuple[dict, list[dict]]:
    ep = Episode(env, policy, task, seed, trace, max_steps, clock=clock)
    ep.guard(ep.begin)
    if warmup_calls:
        ep.guard(lambda: (warm_up(policy, ep.observation(), warmup_calls), ep.restart_clock()))
    ep.guard(ep.calibrate)
    while not ep.done:                 # one control tick: a chunk due now, a call due now, one step
        ep.guard(ep.arrive)
        if ep.needs_chunk:
            ep.guard(lambda: ep.take(policy.act(ep.observation())))
        if ep.can_step:
            ep.guard(ep.step)
    return ep.finish()


def _check_finite(obs: dict, step: int) -> None:
    """A simulator that returns NaN or inf fails its episode here, with the reason, instead of feeding the policy
    garbage for the rest of it (outside the policy's timed calls). Frames are integers and need no check: only the
    values already there are read (`dict.items`), so an env that renders its cameras on demand renders nothing here."""
    for k, v in (dict.items(obs) if isinstance(obs, dict) else obs.items()):
        if isinstance(v, np.ndarray) and v.dtype.kind == "f" and not np.isfinite(v).all():
            raise ValueError(f"the environment returned a non-finite (NaN/inf) observation {k!r} at step {step}")


def _plain(v):
    """Arrays in a record (token ids) as lists: journal rows and Parquet columns of plain values."""
    return v.tolist() if isinstance(v, np.ndarray) else v


def _with_image(env, policy, obs):
    """Render a camera frame only when the policy needs one and the env renders on demand."""
    if getattr(policy, "needs_image", False) and "image" not in obs and hasattr(env, "render_image"):
        obs = {**obs, "image": env.render_image()}
    return obs
