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
from models.data import pad_features, tokens_to_actions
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
        raise ValueError(f"--execute {k}: method {who} decodes {chunk}-step chunks; valid: 1..{chunk}")


class TokenPolicy:
    """A token model decoded by a registered decoder. Latency covers the whole act() call: observation encoding,
    prefill, decoding and detokenizing. `check_ar` also decodes greedily with AR on the same prefix (outside the
    timed region) and records agreement and action L1. `execute` returns only the first `execute` actions of each
    decoded chunk (receding horizon: the next call sees the state after them); None returns the whole chunk.
    `instruction_cache`: when the model can (`encode_instruction`), the instruction's keys and values are computed
    once per episode, at reset, and every prefill runs only the observation tokens (exact: the instruction comes
    first, so under causal attention its keys and values do not depend on the observation)."""

    def __init__(self, model, action_tok, instr_tok, decoder: str, options: dict | None = None,
                 check_ar: bool = False, seed: int = 0, name: str | None = None, execute: int | None = None,
                 instruction_cache: bool = True):
        if execute is not None:
            check_execute(execute, model.cfg.chunk, name or decoder)
        self.model, self.action_tok, self.instr_tok = model, action_tok, instr_tok
        self.decoder = get_decoder(decoder)
        self.options = self.decoder.resolve(model, **(options or {}))
        self.check_ar, self.seed, self.execute = check_ar, seed, execute
        self.name = name or decoder
        self.needs_image = bool(model.cfg.image_size)
        c = model.cfg
        self.keys = [k for k, on in (("state", c.state_dim), ("objects", c.object_slots),
                                     ("proprio", c.proprio_dim), ("image", c.image_size)) if on]
        # (key, width to zero-pad to as in training (models/data.py) or 0, numpy dtype): worked out once, not per call
        self._inputs = [(k, {"state": c.state_dim, "proprio": c.proprio_dim}.get(k, 0),
                         np.uint8 if k == "image" else np.float32) for k in self.keys]
        self.device = model_device(model)
        self.instruction_cache = instruction_cache and hasattr(model, "encode_instruction")
        self._seeded = "seed" in self.options
        self._wants_previous = self.options.get("init") == "prev"
        # detokenizing as one table lookup: the tokenizer's decode is elementwise, so decoding every bin once gives
        # the same numbers as decoding each chunk
        self._centres = None
        if model.vocab_size <= action_tok.n_bins and not hasattr(model, "to_bins"):
            bins = np.arange(model.vocab_size)
            self._centres = action_tok.decode(np.repeat(bins[:, None], c.action_dim, 1))   # (V, action_dim)
            self._dims = np.arange(c.action_dim)
        self.last, self._instr, self._instr_kv, self._salt, self._calls = None, None, None, 0, 0
        self._prev = np.zeros(c.action_dim, dtype=np.float32)   # the action executed before this call
        self._prev_tokens = None                                # the tokens decoded at the last call

    def reset(self, task, episode_seed: int = 0) -> None:
        self._instr = torch.as_tensor(self.instr_tok.encode(task.instruction)[None]).to(self.device)
        with torch.inference_mode():
            self._instr_kv = self.model.encode_instruction(self._instr) if self.instruction_cache else None
        # Per-call seeds for random initial guesses: a function of (run seed, episode, call), so runs are repeatable
        # and resumable whatever the worker or order.
        self._salt = zlib.crc32(f"{self.seed}/{task.name}/{episode_seed}".encode())
        self._calls = 0
        self._prev[:] = 0.0
        self._prev_tokens = None

    def _prefix(self, obs: dict) -> dict:
        """The model's prefix for one observation (batch 1): the same tensors models.data.to_prefix builds."""
        prefix = {"instruction": self._instr}
        for k, width, dt in self._inputs:
            v = np.asarray(obs[k], dtype=dt)
            if width and v.shape[-1] != width:
                v = pad_features(v, width)
            prefix[k] = torch.from_numpy(v[None]).to(self.device)
        if self.model.cfg.prev_action:
            # the runner executes every action act() returns, so the previous action is the last one returned
            prefix["prev_action"] = torch.from_numpy(self._prev[None]).to(self.device)
        if self._instr_kv is not None:
            prefix["instruction_kv"] = self._instr_kv
        return prefix

    def _bins(self, tokens: torch.Tensor):
        """-> (action bins on the CPU, non-action ids among the tokens): an HF model decoding over its whole
        vocabulary (models/hf.py, action space "vocab") maps ids to bins as OpenVLA does; a model of bins has none."""
        to_bins = getattr(self.model, "to_bins", None)
        bins, non_action = to_bins(tokens) if to_bins is not None else (tokens, None)
        return bins.cpu(), non_action

    def _actions(self, tokens: torch.Tensor) -> tuple[np.ndarray, int | None]:
        """(B, n) tokens -> ((B, chunk, action_dim) actions, non-action ids among the tokens or None)."""
        bins, non_action = self._bins(tokens)
        if self._centres is None:
            return tokens_to_actions(self.action_tok, bins, self.model.cfg.action_dim), non_action
        t = bins.numpy().reshape(bins.shape[0], -1, len(self._dims))
        return self._centres[t, self._dims], non_action

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        t0 = time.perf_counter()
        with torch.inference_mode():
            prefix = self._prefix(obs)
            opts = {**self.options, "seed": (self._salt + self._calls) % 2**31} if self._seeded else self.options
            res, prefill_s, decode_s = self.decoder.run(
                self.model, prefix, validate=False, previous=self._prev_tokens if self._wants_previous else None,
                **opts)
            actions, non_action = self._actions(res.tokens)
            actions = actions[0]
        if self.execute is not None:
            actions = actions[:self.execute]
        sync(self.device)
        latency = time.perf_counter() - t0
        # record keeping, outside the timed region
        m = {k: int(v[0]) for k, v in decode_metrics(res).items()}
        self.last = {"latency_s": latency, "prefill_s": prefill_s, "decode_s": decode_s,
                     "tokens": int(res.tokens.shape[1]), "actions": int(actions.shape[0]), **m,
                     "converged": None if res.converged is None else bool(res.converged[0]),
                     "non_action": non_action,
                     "token_ids": res.tokens[0].cpu().numpy(),
                     "trajectory": None if res.trajectory is None else res.trajectory[0].cpu().numpy()}
        if self.check_ar:
            with torch.inference_mode():
                ar, _, _ = get_decoder("ar").run(self.model, prefix)
            ar_actions = self._actions(ar.tokens)[0][:, :len(actions)]
            self.last["agreement_ar"] = float(agreement(res.tokens, ar.tokens)[0])
            self.last["action_l1_ar"] = float(action_l1(actions[None], ar_actions)[0])
        self._calls += 1
        self._prev = np.asarray(actions[-1], dtype=np.float32).copy()
        self._prev_tokens = res.tokens
        return actions

    def calibrate(self, obs: dict, repeats: int = 7) -> dict[str, float]:
        """The parts of the one-pass ceiling, timed in this worker on this observation's prefix with this model:
        median seconds of a prefill, of a one-token step and of the (n-1)-token block one Jacobi pass feeds on the
        prefill's cache. Outside any act() call; the runner calls it once per episode, before the episode's clock."""
        n = self.model.tokens_per_chunk
        one = torch.zeros((1, 1), dtype=torch.long, device=self.device)
        block = torch.zeros((1, n - 1), dtype=torch.long, device=self.device)
        times: dict[str, list[float]] = {"prefill_s": [], "step_s": [], "block_s": []}
        with torch.inference_mode():
            prefix = self._prefix(obs)
            for _ in range(repeats):
                t0 = time.perf_counter()
                _, cache = self.model.prefill(prefix)
                sync(self.device)
                t1 = time.perf_counter()
                self.model.forward(one, cache, cache.length)
                sync(self.device)
                t2 = time.perf_counter()
                self.model.forward(block, cache, cache.prefix_len)
                sync(self.device)
                t3 = time.perf_counter()
                for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
                    times[k].append(v)
        return {k: float(np.median(v)) for k, v in times.items()}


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


