"""One episode: reset on its seed, ask the policy for chunks and step them, record every call. An exception
inside the episode (environment or policy), a non-finite observation or non-finite prefill logits
(bench.execution.policy) end it as a failure with its error text; the run goes on.

`Episode` is the rollout as a state machine (begin; take a chunk when the action queue is empty; step one action;
finish), so that `run_episode` and the lockstep loop of bench.execution.batched, which steps several environments one action
at a time and decodes for those whose queue ran dry, share one definition of an episode.
"""
from __future__ import annotations

import time
import traceback

import numpy as np

from bench.execution.policy import warm_up

DECODE_FIELDS = ("latency_s", "prefill_s", "decode_s", "tokens", "actions", "iterations", "fixed_tokens", "fixed_by_input", "fast_forward", "converged",
                 "agreement_ar", "action_l1_ar", "non_action", "batch_size", "latency_share_s",
                 "reused_tokens", "token_ids")


class Episode:
    def __init__(self, env, policy, task, seed: int, trace=None, max_steps: int | None = None,
                 index: int | None = None):
        self.env, self.policy, self.task, self.seed, self.trace, self.index = env, policy, task, seed, trace, index
        self.max_steps = max_steps or task.max_steps
        self.decodes: list[dict] = []
        self.steps, self.success, self.subgoals, self.error, self.calib = 0, False, 0, None, {}
        self.obs, self.queue, self.done, self.t0 = None, [], False, time.perf_counter()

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
        return not self.done and not self.queue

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
        self.queue = list(chunk)

    def step(self) -> None:
        a = self.queue.pop(0)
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
                "error": self.error, **self.calib,
                **(stats() if stats is not None else {})}, self.decodes


def run_episode(env, policy, task, seed: int, trace=None, max_steps: int | None = None,
                warmup_calls: int = 0) -> tuple[dict, list[dict]]:
    ep = Episode(env, policy, task, seed, trace, max_steps)
    ep.guard(ep.begin)
    if warmup_calls:
        ep.guard(lambda: (warm_up(policy, ep.observation(), warmup_calls), ep.restart_clock()))
    ep.guard(ep.calibrate)
    while not ep.done:
        ep.guard(lambda: ep.take(policy.act(ep.observation())))
        while ep.queue and not ep.done:
            ep.guard(ep.step)
        # a chunk stepped to its end with the episode still going: decode again (the loop's condition)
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
