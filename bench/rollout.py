"""One episode: reset on its seed, ask the policy for chunks and step them, record every call. An exception
inside the episode (environment or policy) ends it as a failure with its error text; the run goes on."""
from __future__ import annotations

import time
import traceback

import numpy as np

DECODE_FIELDS = ("latency_s", "prefill_s", "decode_s", "tokens", "actions", "iterations", "fixed_tokens", "fixed_by_input", "fast_forward", "converged",
                 "agreement_ar", "action_l1_ar", "non_action")


def run_episode(env, policy, task, seed: int, trace=None, max_steps: int | None = None,
                warmup_calls: int = 0) -> tuple[dict, list[dict]]:
    max_steps = max_steps or task.max_steps
    decodes: list[dict] = []
    steps, success, subgoals, error, calib = 0, False, 0, None, {}
    t0 = time.perf_counter()
    try:
        obs, info = env.reset(seed=seed)
        policy.reset(task, seed)
        if warmup_calls:
            from bench.policy import warm_up
            warm_up(policy, _with_image(env, policy, obs), warmup_calls)
            policy.reset(task, seed)
            t0 = time.perf_counter()
        if hasattr(policy, "calibrate"):           # the one-pass ceiling's parts, on this episode's first prefix
            t_cal = time.perf_counter()
            calib = {f"calib_{k}": v for k, v in policy.calibrate(_with_image(env, policy, obs)).items()}
            t0 += time.perf_counter() - t_cal      # not part of the episode's wall time
        while steps < max_steps and not success:
            chunk = policy.act(_with_image(env, policy, obs))
            rec = policy.last or {}
            row = {"step": steps, **{k: rec.get(k) for k in DECODE_FIELDS}}
            decodes.append(row)
            if trace is not None and rec.get("tokens"):
                trace.decode(steps, rec)
            for a in chunk:
                obs, _, terminated, truncated, info = env.step(a)
                steps += 1
                success = success or bool(info.get("success", False))
                subgoals = max(subgoals, int(info.get("subgoals", 0)))
                if trace is not None:
                    trace.step(steps, obs, a)
                if success or terminated or truncated or steps >= max_steps:
                    break
            if terminated or truncated:
                break
    except Exception as e:  # noqa: BLE001  (an episode's crash is a failed episode, not a crashed run)
        error = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=3)}"
        success = False
    wall = time.perf_counter() - t0
    if trace is not None:
        trace.close(success, error)
    return {"success": bool(success), "subgoals": int(subgoals), "n_subgoals": task.n_subgoals, "steps": steps,
            "wall_s": wall, "loop_hz": steps / wall if wall > 0 else np.nan, "error": error, **calib}, decodes


def _with_image(env, policy, obs):
    """Render a camera frame only when the policy needs one and the env renders on demand."""
    if getattr(policy, "needs_image", False) and "image" not in obs and hasattr(env, "render_image"):
        obs = {**obs, "image": env.render_image()}
    return obs
