"""Lockstep rollouts (--batch-envs B): B environments of one (method, task) stepped one action at a time together;
at each step the slots whose action queue ran dry decode their prefixes as ONE batched decoder call
(bench.execution.policy.act_batch), the others go on executing their queued actions. A slot whose episode ends takes the next
pending episode of the unit at the batch's next decode tick (at most chunk - 1 environment steps later), so slots
stay in phase and decode together; started at once, mid-chunk, it would decode alone for its whole episode.

Each slot is its own environment instance and its own per-episode policy state (instruction cache, previous action
and chunk, the initial-guess seed of each call); only the model is shared. Row i of a batched call is decoded as a
batch-1 call of that slot would be, so exact decoders (ar, jacobi, jacobi_commit, fastv) give the same tokens as an
unbatched run in exact arithmetic (tests/test_batched.py, float64), and so the same episodes; in float32 a batched
matmul may round differently (results/batch/float32_difference.md counts how often a token changes).

A failure inside a batched decoder call cannot be told apart per slot: every episode in that call fails with its
error (an unbatched run would fail only the one whose prefix broke it). Policies other than token models (expert,
random) have no batch to share: they are called one by one, in the same lockstep loop.

Under an async clock (bench.execution.latency) each slot keeps its own control clock: a tick installs the chunks due
in every slot, decodes for the slots whose call is due (together), and steps every slot once, holding where a chunk
is still in flight. A slot's delays come from its own row of the call (a profile reads that row's iterations), so
its episode is the one it would have alone.
"""
from __future__ import annotations

from collections import deque

from bench.execution.policy import TokenPolicy, act_batch
from bench.execution.rollout import Episode


def act_all(policies: list, observations: list[dict]) -> list:
    """One batched decoder call when every policy is a token model, else one call per policy."""
    if all(isinstance(p, TokenPolicy) for p in policies):
        return act_batch(policies, observations)
    return [p.act(o) for p, o in zip(policies, observations)]


def run_lockstep(slots: list[tuple], task, episodes: list[int], seed_of, trace_of=None, warmup_calls: int = 0,
                 max_steps: int | None = None, clock=None):
    """slots: (environment, policy) pairs; episodes: their work, in order. Yields (episode, seed, episode row,
    decode rows) as each episode finishes; every episode runs exactly once, on whichever slot is free first."""
    pending = deque(episodes)

    def start(i: int) -> Episode:
        e = pending.popleft()
        env, policy = slots[i]
        seed = seed_of(e)
        ep = Episode(env, policy, task, seed, trace_of(e, seed, policy) if trace_of else None, max_steps, index=e,
                     clock=clock)
        ep.guard(ep.begin)
        return ep

    live: list[Episode | None] = [start(i) for i in range(min(len(slots), len(pending)))]
    if warmup_calls:
        _warm_up([ep for ep in live if not ep.done], warmup_calls)
    for ep in live:
        ep.guard(ep.calibrate)
    while pending or any(ep is not None for ep in live):
        for i, ep in enumerate(live):
            if ep is not None and ep.done:                 # finished: hand it over, free the slot
                yield (ep.index, ep.seed, *ep.finish())
                live[i] = None
        for ep in live:
            if ep is not None:
                ep.guard(ep.arrive)                        # chunks due at this tick (async; nothing otherwise)
        others = [ep for ep in live if ep is not None]
        # a free slot starts its next episode at the batch's next decode tick (at once when no other slot has queued
        # actions), at most chunk - 1 steps later: started mid-chunk it would decode out of phase, alone, all episode
        if pending and None in live and (not others or any(ep.needs_chunk for ep in others)):
            for i in range(len(live)):
                if live[i] is None and pending:
                    live[i] = start(i)
                    live[i].guard(live[i].calibrate)
        need = [ep for ep in live if ep is not None and ep.needs_chunk]
        if need:
            try:
                chunks = act_all([ep.policy for ep in need], [ep.observation() for ep in need])
            except Exception as e:  # noqa: BLE001  (see the module note: the whole call's episodes fail)
                for ep in need:
                    ep.fail(e)
            else:
                for ep, chunk in zip(need, chunks):
                    ep.guard(ep.take, chunk)
        for ep in live:
            if ep is not None and ep.can_step:             # a queued action, or async the hold while a chunk is out
                ep.guard(ep.step)


def _warm_up(episodes: list[Episode], calls: int) -> None:
    """Warm-up calls at the batch size the run will use, on each slot's first observation; then every slot's policy
    state and clock start again (as bench.execution.policy.warm_up does for one policy)."""
    if not episodes:
        return
    try:
        for _ in range(calls):
            act_all([ep.policy for ep in episodes], [ep.observation() for ep in episodes])
    except Exception as e:  # noqa: BLE001  (a warm-up crash fails those episodes, as it does unbatched)
        for ep in episodes:
            ep.fail(e)
    for ep in episodes:
        ep.guard(ep.restart_clock)
        ep.policy.last = None
