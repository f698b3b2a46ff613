"""The common policy interface: reset(task), act(observation) -> action chunk (steps, action_dim), `last` record.

The token-model policy is model + tokenizers + decoder; the scripted expert and a random policy implement the same
interface, so the runner treats them alike. An adapter to an outside model needs only these three members.
"""
from __future__ import annotations

import time
import zlib
from typing import Protocol

import numpy as np
import torch

from bench.metrics import action_l1, agreement, decode_metrics
from decoders import get_decoder
from models.data import pad_features, to_prefix, tokens_to_actions
from models.device import model_device, sync


class Policy(Protocol):
    name: str
    needs_image: bool
    last: dict | None            # the record of the last act() call (latency, iterations, trajectory, ...)

    def reset(self, task) -> None: ...
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


def check_execute(k: int, chunk: int, who: str) -> None:
    """An execution horizon K must lie in 1..chunk (the actions one decode yields)."""
    if not 1 <= k <= chunk:
        raise ValueError(f"--execute {k}: method {who} decodes {chunk}-step chunks; valid 1..{chunk}")


class TokenPolicy:
    """A token model decoded by a registered decoder. Latency covers the whole act() call: observation encoding,
    prefill, decoding and detokenizing. `check_ar` also decodes greedily with AR on the same prefix (outside the
    timed region) and records agreement and action L1. `execute` returns only the first `execute` actions of each
    decoded chunk (receding horizon: the next call sees the state after them); None returns the whole chunk."""

    def __init__(self, model, action_tok, instr_tok, decoder: str, options: dict | None = None,
                 check_ar: bool = False, seed: int = 0, name: str | None = None, execute: int | None = None):
        if execute is not None:
            check_execute(execute, model.cfg.chunk, name or decoder)
        self.model, self.action_tok, self.instr_tok = model, action_tok, instr_tok
        self.decoder = get_decoder(decoder)
        self.options = self.decoder.resolve(model, **(options or {}))
        self.check_ar, self.seed, self.execute = check_ar, seed, execute
        self.name = name or decoder
        self.needs_image = bool(model.cfg.image_size)
        self.keys = [k for k, on in (("state", model.cfg.state_dim), ("objects", model.cfg.object_slots),
                                     ("proprio", model.cfg.proprio_dim), ("image", model.cfg.image_size)) if on]
        self.device = model_device(model)
        self.last, self._instr, self._salt, self._calls = None, None, 0, 0
        self._prev = np.zeros(model.cfg.action_dim, dtype=np.float32)   # the action executed before this call

    def reset(self, task, episode_seed: int = 0) -> None:
        self._instr = self.instr_tok.encode(task.instruction)[None]
        # Per-call seeds for random initial guesses: a function of (run seed, episode, call), so runs are repeatable
        # and resumable whatever the worker or order.
        self._salt = zlib.crc32(f"{self.seed}/{task.name}/{episode_seed}".encode())
        self._calls = 0
        self._prev[:] = 0.0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        t0 = time.perf_counter()
        batch = {"instruction": self._instr}
        for k in self.keys:
            batch[k] = np.asarray(obs[k])[None]
        for k, width in (("state", self.model.cfg.state_dim), ("proprio", self.model.cfg.proprio_dim)):
            if k in batch:
                batch[k] = pad_features(batch[k], width)        # as in training (models/data.py)
        if self.model.cfg.prev_action:
            # the runner executes every action act() returns, so the previous action is the last one returned
            batch["prev_action"] = self._prev[None]
        prefix = to_prefix(batch, self.device)
        opts = dict(self.options)
        if "seed" in opts:
            opts["seed"] = (self._salt + self._calls) % 2**31
        res, prefill_s, decode_s = self.decoder.run(self.model, prefix, validate=False, **opts)
        bins, non_action = self._bins(res.tokens)
        actions = tokens_to_actions(self.action_tok, bins, self.model.cfg.action_dim)[0]
        if self.execute is not None:
            actions = actions[:self.execute]
        sync(self.device)
        latency = time.perf_counter() - t0
        m = {k: int(v[0]) for k, v in decode_metrics(res).items()}
        self.last = {"latency_s": latency, "prefill_s": prefill_s, "decode_s": decode_s,
                     "tokens": int(res.tokens.shape[1]), "actions": int(actions.shape[0]), **m,
                     "converged": None if res.converged is None else bool(res.converged[0]),
                     "non_action": non_action,
                     "token_ids": res.tokens[0].cpu().numpy(),
                     "trajectory": None if res.trajectory is None else res.trajectory[0].cpu().numpy()}
        if self.check_ar:
            ar, _, _ = get_decoder("ar").run(self.model, prefix)
            ar_bins, _ = self._bins(ar.tokens)
            ar_actions = tokens_to_actions(self.action_tok, ar_bins, self.model.cfg.action_dim)[:, :len(actions)]
            self.last["agreement_ar"] = float(agreement(res.tokens, ar.tokens)[0])
            self.last["action_l1_ar"] = float(action_l1(actions[None], ar_actions)[0])
        self._calls += 1
        self._prev = np.asarray(actions[-1], dtype=np.float32).copy()
        return actions

    def _bins(self, tokens: torch.Tensor):
        """-> (action bins, non-action ids among the tokens): an HF model decoding over its whole vocabulary
        (models/hf.py, action space "vocab") maps ids to bins as OpenVLA does; a model of bins has none."""
        to_bins = getattr(self.model, "to_bins", None)
        return to_bins(tokens) if to_bins is not None else (tokens, None)


class ExpertPolicy:
    """The task's scripted expert (privileged state), one action per call."""
    needs_image = False

    def __init__(self, name: str = "expert"):
        self.name, self.last, self._expert = name, None, None

    def reset(self, task, episode_seed: int = 0) -> None:
        self._expert = task.make_expert()
        self._expert.reset()

    def act(self, obs):
        t0 = time.perf_counter()
        a = np.asarray(self._expert.act(obs), dtype=np.float32)[None]
        self.last = {"latency_s": time.perf_counter() - t0, "tokens": 0, "actions": 1}
        return a


class RandomPolicy:
    """Uniform actions in [-1, 1]: the floor every success rate should clear."""
    needs_image = False

    def __init__(self, action_dim: int, chunk: int = 1, seed: int = 0, name: str = "random"):
        self.action_dim, self.chunk, self.seed, self.name, self.last = action_dim, chunk, seed, name, None
        self._rng = np.random.default_rng(seed)

    def reset(self, task, episode_seed: int = 0) -> None:
        self._rng = np.random.default_rng([self.seed, episode_seed])

    def act(self, obs):
        t0 = time.perf_counter()
        a = self._rng.uniform(-1, 1, (self.chunk, self.action_dim)).astype(np.float32)
        self.last = {"latency_s": time.perf_counter() - t0, "tokens": 0, "actions": self.chunk}
        return a


def warm_up(policy, obs: dict, calls: int = 3) -> None:
    """Explicit warm-up calls (their timings are discarded; no timed call is ever dropped)."""
    for _ in range(calls):
        policy.act(obs)
    policy.last = None


