"""The common policy interface: reset(task), act(observation) -> action chunk (steps, action_dim), `last` record.

The token-model policy is model + tokenizers + decoder; the scripted expert and a random policy implement the same
interface, so the runner treats them alike. An adapter to an outside model needs only these three members.
"""
from __future__ import annotations

import copy
import time
import zlib
from typing import Protocol

import numpy as np
import torch

from bench.execution.metrics import action_l1, agreement, decode_metrics
from decoders import get_decoder
from models.checkpoint import checkpoint_path, load_checkpoint
from models.device import model_device, sync
from models.prefix import IMAGE_KEYS, pad_features, tokens_to_actions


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
    first, so under causal attention its keys and values do not depend on the observation).
    `ar_model`: the model `check_ar` decodes with AR; default the policy's own, and for a discrete-diffusion policy
    (chunk attention, which AR cannot decode) its suite's teacher, the AR policy it stands beside."""

    def __init__(self, model, action_tok, instr_tok, decoder: str, options: dict | None = None,
                 check_ar: bool = False, seed: int = 0, name: str | None = None, execute: int | None = None,
                 instruction_cache: bool = True, ar_model=None):
        if execute is not None:
            check_execute(execute, model.cfg.chunk, name or decoder)
        self.model, self.action_tok, self.instr_tok = model, action_tok, instr_tok
        self.decoder = get_decoder(decoder)
        self.options = self.decoder.resolve(model, **(options or {}))
        self.check_ar, self.seed, self.execute = check_ar, seed, execute
        if check_ar and ar_model is None:
            ar_model = model if getattr(model, "attention", "causal") == "causal" else load_checkpoint(
                checkpoint_path(model.cfg.suite, "teacher"), suite=model.cfg.suite, device=model_device(model),
                dtype=next(model.parameters()).dtype)[0]
        self.ar_model = ar_model
        self.name = name or decoder
        c = model.cfg
        # the frames the model reads (image tokens, perception stage): the runner builds its environments to render them
        frames = getattr(c, "frames", None)
        frames = frames if frames is not None else {k: s for k, s in (("image", c.image_size),
                                                                      ("wrist_image", c.wrist_size)) if s}
        self.needs_image = bool(frames)
        self.env_kwargs = {**({"image_size": frames["image"]} if frames else {}),
                           **({"wrist": True} if "wrist_image" in frames else {})}
        perceived = bool(getattr(c, "perceive", None))       # object rows from the frames, not from obs
        self.keys = [k for k, on in (("state", c.state_dim), ("objects", c.object_slots and not perceived),
                                     ("proprio", c.proprio_dim), ("image", "image" in frames),
                                     ("wrist_image", "wrist_image" in frames)) if on]
        # (key, width to zero-pad to as in training (training/data.py) or 0, numpy dtype): worked out once, not per call
        self._inputs = [(k, {"state": c.state_dim, "proprio": c.proprio_dim}.get(k, 0),
                         np.uint8 if k in IMAGE_KEYS else np.float32) for k in self.keys]
        self.device = model_device(model)
        self.instruction_cache = instruction_cache and hasattr(model, "encode_instruction")
        self._seeded = "seed" in self.options
        self._wants_previous = self.options.get("init") == "prev"
        # detokenizing as one table lookup: the tokenizer's decode is elementwise, so decoding every bin once gives
        # the same numbers as decoding each chunk
        self._centres = None
        if action_tok.kind == "bins" and model.vocab_size <= action_tok.n_bins and not hasattr(model, "to_bins"):
            bins = np.arange(model.vocab_size)
            self._centres = action_tok.decode(np.repeat(bins[:, None], c.action_dim, 1))   # (V, action_dim)
            self._dims = np.arange(c.action_dim)
        self.last, self._instr, self._instr_kv, self._salt, self._calls = None, None, None, 0, 0
        self._prev = np.zeros(c.action_dim, dtype=np.float32)   # the action executed before this call
        self._prev_tokens = None                                # the tokens decoded at the last call
        self._carry: dict = {}                                  # a carrying decoder's per-episode state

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
        self._carry = {}

    def _prefix(self, obs: dict) -> dict:
        """The model's prefix for one observation (batch 1): the same tensors training.data.to_prefix builds."""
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

    def _actions(self, tokens: torch.Tensor) -> tuple[np.ndarray, int | None, object]:
        """(B, n) tokens -> ((B, chunk, action_dim) actions, non-action ids among the tokens or None, what FAST could
        not read (models.fast.Malformed) or None)."""
        bins, non_action = self._bins(tokens)
        if self._centres is None:
            actions, bad = tokens_to_actions(self.action_tok, bins, self.model.cfg.action_dim, malformed=True)
            return actions, non_action, bad
        t = bins.numpy().reshape(bins.shape[0], -1, len(self._dims))
        return self._centres[t, self._dims], non_action, None

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return act_batch([self], [obs])[0]

    def spawn(self) -> TokenPolicy:
        """Another policy on the same model, decoder and options with its own per-episode state: one per environment
        a worker steps in lockstep (bench.execution.batched), so their prefixes decode as one batch."""
        other = copy.copy(self)
        other.last, other._prev, other._prev_tokens, other._carry = None, self._prev.copy(), None, {}
        return other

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


def act_batch(policies: list[TokenPolicy], observations: list[dict]) -> list[np.ndarray]:
    """One decoder call on the stacked prefixes of `policies` (the same model, decoder and options; each its own
    episode) -> one action chunk per policy, and each policy's own `last` record. Latency, prefill_s and decode_s
    are the batched call's (what each environment waited); `batch_size` and `latency_share_s` (latency / batch)
    give the throughput view. Row i is decoded as a batch-1 call of policies[i] would be: its own initial-guess
    seed and previous chunk, so exact decoders give the same tokens at any batch size (tests/test_batched.py)."""
    p0, B = policies[0], len(policies)
    t0 = time.perf_counter()
    with torch.inference_mode():
        prefixes = [p._prefix(o) for p, o in zip(policies, observations)]
        prefix = prefixes[0] if B == 1 else stack_prefixes(prefixes)
        opts = p0.options
        if p0._seeded:
            seeds = [(p._salt + p._calls) % 2**31 for p in policies]
            opts = {**opts, "seed": seeds[0] if B == 1 else seeds}
        res, prefill_s, decode_s = p0.decoder.run(
            p0.model, prefix, validate=False, previous=_previous(policies) if p0._wants_previous else None,
            carry=[p._carry for p in policies] if p0.decoder.carries else None, **opts)
        actions, non_action, malformed = p0._actions(res.tokens)
    if p0.execute is not None:
        actions = actions[:, :p0.execute]
    sync(p0.device)
    latency = time.perf_counter() - t0
    # record keeping, outside the timed region. NaN logits are looked for at prefill only: a check in every forward
    # would cost each decoder time in proportion to its forward calls (AR's most)
    if res.prefill_logits is not None and not bool(torch.isfinite(res.prefill_logits).all()):
        raise FloatingPointError("the model returned non-finite (NaN/inf) logits at prefill")
    metrics = {k: v.tolist() for k, v in decode_metrics(res).items()}
    if p0.check_ar:
        with torch.inference_mode():
            # another model's AR reads the prefix without this model's cached instruction keys and values
            ar, _, _ = get_decoder("ar").run(p0.ar_model, prefix if p0.ar_model is p0.model else
                                             {k: v for k, v in prefix.items() if k != "instruction_kv"})
        ar_actions = p0._actions(ar.tokens)[0][:, :actions.shape[1]]
        agree, l1 = agreement(res.tokens, ar.tokens), action_l1(actions, ar_actions)
    for i, p in enumerate(policies):
        p.last = {"latency_s": latency, "prefill_s": prefill_s, "decode_s": decode_s, "batch_size": B,
                  "latency_share_s": latency / B,
                  "tokens": int(res.tokens.shape[1] if res.lengths is None else res.lengths[i]),
                  "actions": int(actions.shape[1]), **{k: int(v[i]) for k, v in metrics.items()},
                  "converged": None if res.converged is None else bool(res.converged[i]),
                  "non_action": non_action if B == 1 or non_action is None else p0._bins(res.tokens[i:i + 1])[1],
                  "token_ids": res.tokens[i].cpu().numpy(),
                  "trajectory": None if res.trajectory is None else res.trajectory[i].cpu().numpy()}
        if p0.check_ar:
            p.last["agreement_ar"], p.last["action_l1_ar"] = float(agree[i]), float(l1[i])
        if malformed is not None:          # FAST output its decoder could not read as it is (models/fast.py)
            p.last["no_end"], p.last["undecodable"] = int(malformed.no_end[i]), int(malformed.undecodable[i])
        if "reused" in p._carry:
            p.last["reused_tokens"] = p._carry["reused"]
        if res.extra:                      # the decoder's own records (speculative: accepted tokens, draft time)
            p.last["extra"] = {k: _row_value(v, i) for k, v in res.extra.items()}
        # every forward call of the chunk, counted alike for every family: the prefill unless the decoder's first
        # pass rides on it (Decoder.fused), and a draft model's passes (speculative)
        p.last["forward_calls"] = (p.last.get("iterations", 0) + (0 if p0.decoder.fused else 1)
                                   + int(p.last.get("extra", {}).get("draft_passes", 0) or 0))
        p._calls += 1
        p._prev = np.asarray(actions[i, -1], dtype=np.float32).copy()
        p._prev_tokens = res.tokens[i:i + 1]
    return list(actions)


def _row_value(v, i: int):
    """Batch row i's value of a decoder's extra record: one value per row (a tensor or list), or the call's number."""
    if isinstance(v, torch.Tensor):
        return v.item() if v.ndim == 0 else v[i].item()
    if isinstance(v, (list, tuple, np.ndarray)):
        return v[i].item() if hasattr(v[i], "item") else v[i]
    return v


def stack_prefixes(prefixes: list[dict]) -> dict:
    """Batch-1 prefixes -> one batch-first prefix (the cached instruction keys and values stacked too)."""
    out = {}
    for k, v in prefixes[0].items():
        if k == "instruction_kv":
            kvs = [p[k] for p in prefixes]
            out[k] = type(v)([torch.cat(layer) for layer in zip(*(kv.k for kv in kvs))],
                             [torch.cat(layer) for layer in zip(*(kv.v for kv in kvs))],
                             torch.cat([kv.instruction for kv in kvs]))
        else:
            out[k] = torch.cat([p[k] for p in prefixes])
    return out


def _previous(policies) -> torch.Tensor | None:
    """The previous chunks of a batch (B, n); a policy at its episode's first call has none: a row of -1, which the
    initial guess reads as `random` (decoders.jacobi.initial_guess)."""
    prev = [p._prev_tokens for p in policies]
    if all(t is None for t in prev):
        return None
    like = next(t for t in prev if t is not None)
    return torch.cat([torch.full_like(like, -1) if t is None else t for t in prev])


def warm_up(policy, obs: dict, calls: int = 3) -> None:
    """Explicit warm-up calls (their timings are discarded; no timed call is ever dropped)."""
    for _ in range(calls):
        policy.act(obs)
    policy.last = None
    if getattr(policy, "_carry", None):     # a carrying decoder starts the timed calls as at an episode's start
        policy._carry = {}


