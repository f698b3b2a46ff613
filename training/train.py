"""Behaviour cloning of the teacher with the AR loss:  python -m training.train --suite metaworld

Deterministic for a seed and thread count. Writes the checkpoint (safetensors + config.json with tokenizer and
normalisation statistics and the training record) and, every --save-every steps, a resumable training state.
`main` is its steps in order: parse, settings (every option, path and file checked before any work), load_data,
build (model, references, optimiser; a resumed state), train_steps, record.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from common.cli import Parser, Refused, command, int_at_least, number_in, refusing
from common.files import atomic_path
from common.provenance import git_revision
from models.checkpoint import load_checkpoint, save_checkpoint
from models.compose import with_perception
from models.device import add_device_args, check_device
from models.hf import HFConfig, HFTokenModel
from models.perception import load_perception
from models.prefix import IMAGE_KEYS, action_tokens, to_prefix
from models.fast import DEFAULT_SCALE as FAST_SCALE
from models.fast import DEFAULT_VOCAB as FAST_VOCAB
from models.fast import FastTokenizer, token_figures
from models.tokenizers import ActionTokenizer, InstructionTokenizer
from models.transformer import ModelConfig, TokenModel
from suites import get_suite
from training.aux_objects import ObjectProbe
from training.checks import check_train, resume_state
from training.data import load_samples, object_stats, random_shift, render_record, split_demos
from training.masked import all_masked_logits, masked_loss

# Per-suite defaults: what the policy perceives and the model size (small enough to train on 2 CPU cores).
SUITE_DEFAULTS = {
    "metaworld": dict(obs_keys=("state", "proprio"), chunk=4, d_model=128, n_layers=4, n_heads=4, instr_len=12,
                      steps=5000, batch=128, lr=1e-3, state_encoder="mlp"),
    "libero_long": dict(obs_keys=("image", "proprio"), chunk=4, d_model=128, n_layers=4, n_heads=4, instr_len=16,
                        steps=5000, batch=64, lr=5e-4),
}
# Second, documented configs (--config NAME): what changes from the suite's default, and where the checkpoint goes.
# libero_long/state: object-state perception tokens instead of the camera (issue 4's fallback when camera-only
# perception cannot reach 50% success within the CPU training budget); the camera config stays the default.
SUITE_CONFIGS = {
    # Object state + proprio, trained on the Markov expert's clean and DART demonstrations (README, "Reference
    # figures"). The earlier generator expert hid its phase from the observation; the previous-action input
    # (ModelConfig.prev_action, `--obs state,proprio,prev_action`) was tried against that and is kept as an option.
    ("libero_long", "state"): dict(obs_keys=("state", "proprio"), state_encoder="mlp", steps=10000,
                                   batch=128, lr=1e-3, out="teacher_state"),
    # One perception token per object (env.object_rows: kind, pose, pose - hand, joint) instead of an MLP of the
    # whole state vector: the README's next lever for the pick-and-place tasks, where the state teacher closes on
    # the wrong object or in the air once off the demonstrations' states. Same budget as "state".
    ("libero_long", "objects"): dict(obs_keys=("objects", "proprio"), steps=10000, batch=128, lr=1e-3,
                                     out="teacher_objects"),
}


ARCHS = ("ours", "llama", "qwen2", "gpt2")
OBJECTIVES = ("ar", "mask")   # ours: models/transformer.py; the others: models/hf.py
ACTION_TOKENIZERS = ("bins", "fast")
HF_OBS = ("state", "proprio")               # the perception the HF wrapper's projector takes


def make_model(suite, samples: dict, obs_keys, chunk, d_model, n_layers, n_heads, instr_len, dropout=0.1,
               state_encoder="chunk", arch: str = "ours", image_encoder: str = "linear", patch: int = 8,
               attention: str = "causal", action_tok=None):
    a = samples["actions"]
    fast = action_tok is not None and action_tok.kind == "fast"   # FAST tokens (models/fast.py): its vocabulary and max length
    if arch != "ours":
        return _normalised(make_hf_model(suite, samples, obs_keys, chunk, d_model, n_layers, n_heads, instr_len,
                                         dropout, arch), samples, obs_keys)
    cfg = ModelConfig(action_dim=a.shape[-1], chunk=chunk, d_model=d_model, n_layers=n_layers, n_heads=n_heads,
                      instr_len=instr_len, dropout=dropout, suite=suite.name, state_encoder=state_encoder,
                      state_dim=samples["state"].shape[1] if "state" in obs_keys else 0,
                      proprio_dim=samples["proprio"].shape[1] if "proprio" in obs_keys else 0,
                      prev_action="prev_action" in obs_keys,
                      object_slots=samples["objects"].shape[1] if "objects" in obs_keys else 0,
                      object_cols=samples["objects"].shape[2] - 1 if "objects" in obs_keys else 0,
                      image_size=samples["image"].shape[1] if "image" in obs_keys else 0,
                      wrist_size=samples["wrist_image"].shape[1] if "wrist_image" in obs_keys else 0,
                      image_encoder=image_encoder, patch=patch, attention=attention,
                      **(dict(vocab_size=action_tok.vocab_size, max_tokens=action_tok.max_tokens) if fast else {}))
    return _normalised(TokenModel(cfg), samples, obs_keys)


def make_hf_model(suite, samples, obs_keys, chunk, d_model, n_layers, n_heads, instr_len, dropout, arch):
    """A `transformers` LM of family `arch` from scratch, our teacher's size: the same width, depth and heads, and
    a SwiGLU width of 2 d (3 matrices of d x 2d: the parameters of our 2 of d x 3d)."""
    check_hf_obs(arch, obs_keys)
    cfg = HFConfig(family=arch, action_dim=samples["actions"].shape[-1], chunk=chunk, instr_len=instr_len,
                   state_dim=samples["state"].shape[1] if "state" in obs_keys else 0,
                   proprio_dim=samples["proprio"].shape[1] if "proprio" in obs_keys else 0,
                   d_model=d_model, n_layers=n_layers, n_heads=n_heads, ff_dim=2 * d_model, dropout=dropout,
                   suite=suite.name)
    return HFTokenModel(cfg, seed=None)          # initialised from the generator main() seeded with --seed


def check_hf_obs(arch: str, obs_keys) -> None:
    bad = sorted(set(obs_keys) - set(HF_OBS)) if arch != "ours" else []
    if bad:
        raise ValueError(f"--arch {arch} takes {' and '.join(HF_OBS)} perception, not {', '.join(bad)}; "
                         f"valid: --obs state,proprio (or a subset)")


def _normalised(model, samples, obs_keys):
    with torch.no_grad():  # observation normalisation is part of the model (saved with the weights)
        for k in ("state", "proprio"):
            if k in obs_keys:
                x = torch.as_tensor(samples[k], dtype=torch.float64)
                getattr(model, f"{k}_mean").copy_(x.mean(0))
                getattr(model, f"{k}_std").copy_(x.std(0).clamp_min(1e-3))
        if "objects" in obs_keys:                    # over the occupied slots only (kind index > 0)
            mean, std = object_stats(samples["objects"])
            model.objects_mean.copy_(mean)
            model.objects_std.copy_(std)
    return model


@torch.no_grad()
def evaluate(model, data: dict, tokens: torch.Tensor, idx: np.ndarray, batch: int = 512, logits_of=None) -> dict:
    """Validation loss and token accuracy; `logits_of(model, prefix, tokens)`: how the objective predicts them (default
    teacher-forced AR, forward_train)."""
    model.eval()
    loss = acc = 0.0
    dev = next(model.parameters()).device
    for s in range(0, len(idx), batch):
        b = idx[s:s + batch]
        t = tokens[b].to(dev)
        logits = (logits_of or _teacher_forced)(model, to_prefix({k: data[k][b] for k in data
                                                                  if k not in ("task", "demo")}, dev), t)
        loss += F.cross_entropy(logits.float().flatten(0, 1), t.flatten(), reduction="sum").item()
        acc += (logits.argmax(-1) == t).float().sum().item()
    model.train()
    n = len(idx) * tokens.shape[1]
    return {"loss": loss / n, "token_acc": acc / n}


def _teacher_forced(model, prefix: dict, tokens: torch.Tensor) -> torch.Tensor:
    return model.forward_train(prefix, tokens)


def parse(argv) -> argparse.Namespace:
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", required=True)
    ap.add_argument("--data", help="demos HDF5, or comma-separated files (default data/<suite>_demos.hdf5)")
    ap.add_argument("--out", help="checkpoint folder (default models/checkpoints/<suite>/teacher)")
    ap.add_argument("--config", help="a documented second config of the suite (see SUITE_CONFIGS), e.g. state")
    ap.add_argument("--steps", type=int_at_least(1))
    ap.add_argument("--batch", type=int_at_least(1))
    ap.add_argument("--lr", type=number_in(0, lo_open=True))
    ap.add_argument("--d-model", type=int_at_least(1))
    ap.add_argument("--layers", type=int_at_least(1))
    ap.add_argument("--heads", type=int_at_least(1))
    ap.add_argument("--obs", help="comma-separated perception keys, e.g. image,proprio or state,proprio; "
                                  "prev_action (with proprio) adds the action executed before the chunk")
    ap.add_argument("--prev-action-dropout", type=number_in(0, 1, hi_open=True),
                    help="share of training samples whose prev_action input is zeroed (default 0)")
    ap.add_argument("--state-encoder", choices=("chunk", "mlp"),
                    help="state tokens: fixed slices of the state vector (chunk) or learned tokens from all of it (mlp)")
    ap.add_argument("--image-encoder", choices=("linear", "conv"),
                    help="camera tokens: a linear map of each patch (default) or a small CNN of the patch's stride")
    ap.add_argument("--patch", type=int_at_least(1),
                    help="camera patch side in pixels, one token per patch (default 8; 16 at 128 px gives 64 tokens "
                         "per camera)")
    ap.add_argument("--aug-shift", type=int_at_least(0),
                    help="random-shift augmentation of training frames: pad by N pixels and crop back (default 0)")
    ap.add_argument("--aux-objects", type=number_in(0, lo_open=True),
                    help="weight of a training-only loss that predicts every object's pose (obs objects) from the "
                         "image tokens (training/aux_objects.py; the shipped policy still sees pixels only)")
    ap.add_argument("--perceive", help="a perception stage (models/perception.py) that fills the object rows from the "
                                       "frames, frozen: the policy reads pixels, trained on the rows it will see")
    ap.add_argument("--init", help="warm start: begin from this checkpoint's weights, action tokenizer and observation "
                                   "normalisation (e.g. to continue on more demonstrations); the model config must match, "
                                   "or the checkpoint has no cameras and this run adds them (--obs with image)")
    ap.add_argument("--keep", type=number_in(0, lo_open=True),
                    help="weight of a KL term that keeps the policy's action-token distribution near the --init "
                         "checkpoint's (frozen) at every teacher-forced position: training on a few demonstrations "
                         "then adds what it learns (e.g. new image tokens) without losing what --init learnt from others")
    ap.add_argument("--val-share", type=number_in(0, 1, hi_open=True), default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int_at_least(0), default=0, help="torch threads (0 = torch default)")
    ap.add_argument("--eval-every", type=int_at_least(1), default=500)
    ap.add_argument("--save-every", type=int_at_least(0), default=500,
                    help="every N steps write the checkpoint so far (record marks it partial) and the training state")
    ap.add_argument("--resume", action="store_true", help="continue from the training state of an interrupted run")
    ap.add_argument("--state", help="training-state file (default runs/train/<suite>_<out folder name>.pt)")
    ap.add_argument("--objective", choices=OBJECTIVES, default="ar",
                    help="ar: next-token cross-entropy (the AR teacher); mask: the masked-chunk objective of a "
                         "discrete-diffusion policy (training/masked.py), causal over the prefix and bidirectional "
                         "in the chunk, for mask_predict / parallel / block_diffusion")
    ap.add_argument("--action-tokenizer", choices=ACTION_TOKENIZERS, default="bins",
                    help="bins: 256 bins per dimension and step (OpenVLA's); fast: FAST-style DCT + BPE tokens, a "
                         "variable-length chunk ending in an end token (models/fast.py), fitted on the training chunks")
    ap.add_argument("--fast-scale", type=number_in(0, lo_open=True),
                    help=f"FAST: the DCT coefficients' scale before rounding (default {FAST_SCALE:g}, FAST's)")
    ap.add_argument("--fast-vocab", type=int_at_least(2),
                    help=f"FAST: the BPE vocabulary size, the end token not included (default {FAST_VOCAB}, FAST's)")
    ap.add_argument("--arch", default="ours", help=f"the network: {' | '.join(ARCHS)} (ours: models/transformer.py; "
                                                   "the others a `transformers` LM of that family, models/hf.py)")
    add_device_args(ap, "training")
    return ap.parse_args(argv)


def training_config(a) -> tuple[dict, str]:
    """The suite's defaults with --config's changes and every option given -> (config, default checkpoint folder
    name). An option joins the config only when set, so that the training states of older runs still resume."""
    if a.suite not in SUITE_DEFAULTS:
        raise Refused(f"no training defaults for suite {a.suite!r}", ", ".join(SUITE_DEFAULTS))
    d = dict(SUITE_DEFAULTS[a.suite])
    default_out = "teacher"
    if a.config:
        if (a.suite, a.config) not in SUITE_CONFIGS:
            valid = [c for s, c in SUITE_CONFIGS if s == a.suite]
            raise Refused(f"no config {a.config!r} for suite {a.suite!r}",
                          ", ".join(valid) or "none here: omit --config")
        d.update(SUITE_CONFIGS[(a.suite, a.config)])
        default_out = d.pop("out")
    for k, ak in (("steps", "steps"), ("batch", "batch"), ("lr", "lr"), ("d_model", "d_model"),
                  ("n_layers", "layers"), ("n_heads", "heads")):
        if getattr(a, ak) is not None:
            d[k] = getattr(a, ak)
    if a.obs:
        d["obs_keys"] = tuple(a.obs.split(","))
    if a.state_encoder:
        d["state_encoder"] = a.state_encoder
    with refusing():
        check_hf_obs(a.arch, d["obs_keys"])
    for k in ("image_encoder", "patch", "aug_shift", "aux_objects"):
        if getattr(a, k) is not None:
            if "image" not in d["obs_keys"]:
                raise Refused(f"--{k.replace('_', '-')} needs the camera (this run perceives "
                              f"{','.join(d['obs_keys'])})", "--obs with image")
            d[k] = getattr(a, k)
    if a.perceive:
        if "objects" not in d["obs_keys"]:
            raise Refused("--perceive fills the object rows, and this run reads none", "--obs with objects")
        d["perceive"] = str(a.perceive)
    if a.keep is not None:
        if not a.init:
            raise Refused("--keep keeps the policy near the --init checkpoint, and this run has none", "--init CKPT")
        d["keep"] = a.keep
    if a.prev_action_dropout is not None:              # its range is checked when parsed
        d["prev_action_dropout"] = a.prev_action_dropout
    if a.objective != "ar":
        if a.arch != "ours":
            raise Refused(f"--objective {a.objective} trains our transformer's chunk attention, not --arch {a.arch}",
                          "--arch ours")
        bad = [f for f in ("aux_objects", "keep", "perceive") if d.get(f)]
        if bad:
            raise Refused(f"--objective {a.objective} cannot be combined with "
                          + ", ".join("--" + f.replace("_", "-") for f in bad), "those options with --objective ar")
        d["objective"] = a.objective    # in the hyper record: a resume with another objective is refused
    if a.action_tokenizer == "fast":    # in the hyper record: a resume with other tokens is refused
        if a.arch != "ours":
            raise Refused(f"--action-tokenizer fast is for our transformer, not --arch {a.arch} (its adapter maps "
                          "the 256 bins onto the LM's last ids)", "--arch ours, or --action-tokenizer bins")
        d.update(action_tokenizer="fast", fast_scale=a.fast_scale or FAST_SCALE, fast_vocab=a.fast_vocab or FAST_VOCAB)
    elif a.fast_scale is not None or a.fast_vocab is not None:
        raise Refused("--fast-scale / --fast-vocab set the FAST tokenizer, and this run uses bins",
                      "--action-tokenizer fast with them")
    if a.arch != "ours":
        d["arch"] = a.arch          # in the hyper record: a resume with another --arch is refused
    if a.dtype != "float32":
        d["dtype"] = a.dtype        # mixed precision changes the result: part of the record too
    return d, default_out


@dataclass
class Settings:
    """What this run trains and where, every part checked before any work."""
    suite: object
    config: dict                # SUITE_DEFAULTS with --config and the options applied (training_config)
    hyper: dict                 # the config as the record and the training state keep it: a resume must match it
    data_path: str              # one file or comma-separated files
    out: Path
    state_path: Path
    device: torch.device
    amp_dtype: torch.dtype      # weights stay float32; bfloat16 / float16 run the forward under autocast
    stage: nn.Module | None     # --perceive's perception stage, frozen inside the policy


def settings(a) -> Settings:
    """Every option, path and file of the run checked (training.checks), before anything is loaded or written."""
    with refusing():
        device, amp_dtype = check_device(a.device, a.dtype)
        suite = get_suite(a.suite)
    if a.arch not in ARCHS:
        raise Refused(f"--arch {a.arch!r} is unknown", ", ".join(ARCHS))
    d, default_out = training_config(a)
    stage = None
    if a.perceive:
        with refusing("--perceive: "):
            stage = load_perception(a.perceive)
    if a.threads:
        torch.set_num_threads(a.threads)
    data_path = a.data or f"data/{a.suite}_demos.hdf5"
    out = Path(a.out or f"models/checkpoints/{a.suite}/{default_out}")
    state_path = Path(a.state or f"runs/train/{a.suite}_{out.name}.pt")
    check_train(a, d["obs_keys"], data_path, out, state_path)    # every path and option, before any work
    hyper = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}
    if a.init:
        hyper["init"] = str(a.init)
    return Settings(suite, d, hyper, data_path, out, state_path, device, amp_dtype, stage)


@dataclass
class TrainData:
    """The demonstrations as samples (training.data), split by demonstration into training and validation."""
    samples: dict
    n_demos: int
    val_demos: np.ndarray
    train_idx: np.ndarray
    val_idx: np.ndarray
    instr_tok: InstructionTokenizer
    action_tok: ActionTokenizer | FastTokenizer   # fitted on the training samples' actions
    render: dict | None                 # how the camera frames were rendered, for the record


def load_data(a, s: Settings) -> TrainData:
    """The demonstrations of --data as samples of the run's perception keys, and the validation split."""
    d = s.config
    instr_tok = InstructionTokenizer(max_len=d["instr_len"])
    # the probe's target is read from the demonstrations beside the model's own perception keys
    load_keys = tuple(d["obs_keys"]) + (("objects",) if d.get("aux_objects") and "objects" not in d["obs_keys"]
                                        else ())
    if s.stage is not None:      # its frames are loaded beside the model's keys, for the stage to read
        load_keys += tuple(k for k in IMAGE_KEYS if k not in load_keys)
    try:
        samples, n_demos = load_samples(s.data_path, d["chunk"], instr_tok, load_keys)
    except KeyError as e:
        raise Refused(f"--data {s.data_path}: {e.args[0]}", "demonstrations holding every --obs key (and objects "
                      "with --aux-objects)") from None
    render = render_record(s.data_path) if set(IMAGE_KEYS) & set(load_keys) else None
    val_demos = split_demos(n_demos, a.val_share, a.seed)
    is_val = np.isin(samples["demo"], val_demos)
    train_idx, val_idx = np.nonzero(~is_val)[0], np.nonzero(is_val)[0]
    action_tok = ActionTokenizer.fit(samples["actions"][train_idx].reshape(-1, samples["actions"].shape[-1]),
                                     binary_dims=s.suite.binary_action_dims)
    if d.get("action_tokenizer") == "fast":         # the same normalisation, then DCT + BPE on the training chunks
        action_tok = FastTokenizer.fit(samples["actions"][train_idx], scale=d["fast_scale"], vocab=d["fast_vocab"],
                                       norm=action_tok)
        print(f"FAST tokens: {action_tok.n_bpe} BPE tokens + end, max_tokens {action_tok.max_tokens}")
    return TrainData(samples, n_demos, val_demos, train_idx, val_idx, instr_tok, action_tok, render)


@dataclass
class Run:
    """The model and what steps it. `trained` is what the optimiser steps and the training state saves: the
    policy, and the probe when there is one."""
    model: nn.Module
    trained: nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler
    gen: torch.Generator                # the batches, dropout of prev_action and the frames' shifts draw from it
    scaler: torch.amp.GradScaler
    action_tok: ActionTokenizer         # the training data's, or --init's (so its weights keep meaning its bins)
    tokens: torch.Tensor                # every sample's action tokens
    ref: nn.Module | None               # --keep: the --init policy as it was, frozen
    probe: ObjectProbe | None           # --aux-objects
    init_record: dict | None
    history: list = field(default_factory=list)
    start: int = 0
    t0: float = field(default_factory=time.time)


def build(a, s: Settings, data: TrainData) -> Run:
    """The model (initialised from the torch seed, or --init's weights), its references and the optimiser; with
    --resume, all of them as the training state left them."""
    d, samples, dev = s.config, data.samples, s.device
    with refusing():
        # the training split's statistics normalise the model's inputs; frames give only their size (no copy of them)
        model = make_model(s.suite, {k: samples[k][:1] if k in IMAGE_KEYS else samples[k][data.train_idx]
                                     for k in samples},
                           d["obs_keys"], d["chunk"], d["d_model"],
                           d["n_layers"], d["n_heads"], d["instr_len"], state_encoder=d.get("state_encoder", "chunk"),
                           arch=a.arch, image_encoder=d.get("image_encoder", "linear"), patch=d.get("patch", 8),
                           attention="chunk" if d.get("objective") == "mask" else "causal", action_tok=data.action_tok)
        if s.stage is not None:
            model = with_perception(model, s.stage, data.instr_tok)
    action_tok, init_record = data.action_tok, None
    if a.init:
        action_tok, init_record = warm_start(model, a.init, a.suite)
    tokens = action_tokens(action_tok, samples["actions"])
    ref = None
    if d.get("keep"):
        ref = load_checkpoint(a.init, suite=a.suite)[0].to(dev).eval().requires_grad_(False)
    probe = None
    if d.get("aux_objects"):     # made after the model, so the model's initial weights do not depend on it
        with refusing("--aux-objects: "):
            probe = ObjectProbe.fit(d["d_model"], samples["objects"][data.train_idx]).to(dev).train()
    trained = nn.ModuleDict({"policy": model, "probe": probe}) if probe is not None else model
    model.to(dev).train()
    opt = torch.optim.AdamW(trained.parameters(), lr=d["lr"], weight_decay=0.01)
    # capped below 0.5 as in distill: at 1 or 2 steps 2 / steps leaves OneCycleLR an empty phase (division by zero)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=d["lr"], total_steps=d["steps"],
                                                pct_start=min(0.45, max(0.05, 2.0 / d["steps"])))
    g = torch.Generator().manual_seed(a.seed)
    # float16 gradients underflow without loss scaling (CUDA); a disabled scaler is a no-op
    scaler = torch.amp.GradScaler(dev.type, enabled=s.amp_dtype == torch.float16 and dev.type == "cuda")
    print(f"{data.n_demos} demos, {len(data.train_idx)} train / {len(data.val_idx)} val samples, "
          f"{model.n_params() / 1e6:.2f} M parameters, n={model.tokens_per_chunk} tokens/chunk, "
          f"torch threads {torch.get_num_threads()}, arch {a.arch}, {a.device} {a.dtype}")
    run = Run(model, trained, opt, sched, g, scaler, action_tok, tokens, ref, probe, init_record)
    if a.resume:
        run.start, run.history, elapsed = load_train_state(s.state_path, trained, opt, sched, g, s.hyper, a.seed)
        run.t0 -= elapsed
        print(f"resumed from {s.state_path} at step {run.start}")
    return run


def draw_batch(d: dict, data: TrainData, g: torch.Generator) -> tuple[dict, np.ndarray]:
    """A batch of training samples drawn from `g`, with --prev-action-dropout and --aug-shift applied."""
    b = data.train_idx[torch.randint(len(data.train_idx), (d["batch"],), generator=g).numpy()]
    batch = {k: data.samples[k][b] for k in data.samples if k not in ("task", "demo")}
    if d.get("prev_action_dropout") and "prev_action" in batch:
        # zero the previous action of some samples (zeros = "not known", as at an episode's start), so the
        # policy cannot lean on it alone: without this it copies a near-zero previous action back into the
        # episode-start action and stalls (measured on the LIBERO-Long-like object-state teacher)
        drop = torch.rand(len(b), generator=g).numpy() < d["prev_action_dropout"]
        batch["prev_action"] = np.where(drop[:, None], 0.0, batch["prev_action"]).astype(np.float32)
    if d.get("aug_shift"):
        for k in IMAGE_KEYS:
            if k in batch:
                batch[k] = random_shift(batch[k], d["aug_shift"], g)
    return batch, b


def step_losses(s: Settings, run: Run, pre: dict, tb: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """-> (the loss to step: AR cross-entropy + the --aux-objects and --keep terms, or the masked-chunk loss;
    {name: each term})."""
    if s.config.get("objective") == "mask":
        with torch.autocast(s.device.type, dtype=s.amp_dtype, enabled=s.amp_dtype != torch.float32):
            loss = masked_loss(run.model, pre, tb, run.gen)
        return loss, {"train_loss": loss}
    with torch.autocast(s.device.type, dtype=s.amp_dtype, enabled=s.amp_dtype != torch.float32):
        if run.probe is not None:
            logits, perception = run.model.forward_train(pre, tb, hidden=True)
            aux_loss = run.probe.loss(perception.float(), pre["objects"])
        else:
            logits = run.model.forward_train(pre, tb)
    loss = F.cross_entropy(logits.float().flatten(0, 1), tb.flatten())
    terms = {"train_loss": loss}
    if run.probe is not None:
        loss = loss + s.config["aux_objects"] * aux_loss
        terms["aux_objects_loss"] = aux_loss
    if run.ref is not None:
        keep_kl = keep_divergence(run.ref, pre, tb, logits)
        loss = loss + s.config["keep"] * keep_kl
        terms["keep_kl"] = keep_kl
    return loss, terms


def optimise(run: Run, loss: torch.Tensor) -> None:
    run.opt.zero_grad(set_to_none=True)
    run.scaler.scale(loss).backward()
    run.scaler.unscale_(run.opt)
    torch.nn.utils.clip_grad_norm_(run.trained.parameters(), 1.0)
    run.scaler.step(run.opt)
    run.scaler.update()
    run.sched.step()


def train_steps(a, s: Settings, data: TrainData, run: Run) -> None:
    """From run.start to the last step: the validation losses every --eval-every steps into run.history, the
    checkpoint so far (marked partial) and the training state every --save-every steps."""
    steps = s.config["steps"]
    bar = tqdm(range(run.start, steps), desc=f"train {a.suite}", mininterval=2, initial=run.start, total=steps)
    for step in bar:
        batch, b = draw_batch(s.config, data, run.gen)
        tb = run.tokens[b].to(s.device)
        loss, terms = step_losses(s, run, to_prefix(batch, s.device), tb)
        optimise(run, loss)
        bar.set_postfix(loss=f"{loss.item():.3f}")
        if (step + 1) % a.eval_every == 0 or step + 1 == steps:
            ev = evaluate(run.model, data.samples, run.tokens, data.val_idx,
                          logits_of=all_masked_logits if s.config.get("objective") == "mask" else None) \
                if len(data.val_idx) else {}
            run.history.append({"step": step + 1, **{k: v.item() for k, v in terms.items()},
                                **{f"val_{k}": v for k, v in ev.items()}, "wall_s": round(time.time() - run.t0, 1)})
            tqdm.write(json.dumps(run.history[-1]))
        if a.save_every and (step + 1) % a.save_every == 0 and step + 1 < steps:
            save_checkpoint(s.out, run.model.eval(), run.action_tok, data.instr_tok, record(a, s, data, run, True))
            run.model.train()
            save_train_state(s.state_path, step + 1, run.trained, run.opt, run.sched, run.gen, s.hyper, a.seed,
                             run.history, time.time() - run.t0)


def record(a, s: Settings, data: TrainData, run: Run, partial: bool) -> dict:
    """The training record the checkpoint keeps (config.json's "record")."""
    keep, history = s.config.get("keep"), run.history
    objective = ("masked-chunk cross-entropy (discrete diffusion, training/masked.py; validation: every slot masked)"
                 if s.config.get("objective") == "mask" else "AR cross-entropy (behaviour cloning)"
                 + (f" + {keep:g} x KL(--init || policy)" if keep else ""))
    return {"kind": "diffusion" if s.config.get("objective") == "mask" else "teacher",
            "config": a.config or "default", "objective": objective,
            "data": str(s.data_path),
            "n_demos": data.n_demos, "val_share": a.val_share, "val_demos": data.val_demos.tolist(), "seed": a.seed,
            "git_rev": git_revision(),
            "torch_threads": torch.get_num_threads(), "train_wall_s": round(time.time() - run.t0, 1),
            "hyper": s.hyper, "history": history,
            **({"init_from": run.init_record} if run.init_record else {}),
            **({"render": data.render} if data.render else {}),
            **({"action_tokens": token_figures(run.action_tok, data.samples["actions"], data.train_idx,
                                               data.val_idx)} if run.action_tok.kind == "fast" else {}),
            **({"partial": f"step {history[-1]['step'] if history else 0} of {s.config['steps']}"} if partial else {})}


@command
def main(argv=None):
    a = parse(argv)
    s = settings(a)                 # every option, path and file checked: a refusal writes nothing
    torch.manual_seed(a.seed)       # the model's initialisation and its dropout draw from here
    data = load_data(a, s)
    run = build(a, s, data)
    train_steps(a, s, data, run)
    rec = record(a, s, data, run, partial=False)
    save_checkpoint(s.out, run.model.eval(), run.action_tok, data.instr_tok, rec)
    print(f"saved {s.out} after {rec['train_wall_s']} s")
    return 0


def keep_divergence(ref, prefix: dict, tokens: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """Mean over positions of KL(ref || policy) of the action-token distributions, both teacher-forced on the
    demonstration's tokens (--keep)."""
    with torch.no_grad():
        ref_logp = F.log_softmax(ref.forward_train(prefix, tokens).float(), -1)
    logp = F.log_softmax(logits.float(), -1)
    return (ref_logp.exp() * (ref_logp - logp)).sum(-1).mean()


def warm_start(model, path, suite: str):
    """Copy a checkpoint's weights and normalisation into `model` (built for this run's data); -> (its action
    tokenizer, a short record of it). The tokenizer is kept so the weights keep meaning the same bins."""
    init, atok, _, cfg = load_checkpoint(path, suite=suite)
    want, have = model.cfg.to_dict(), init.cfg.to_dict()
    diff = {k: (have[k], want[k]) for k in want if want[k] != have[k]}
    # the one change allowed: cameras added to a policy that had none (its image tokens join the prefix)
    adds_cameras = bool(diff) and set(diff) <= set(CAMERA_FIELDS) and not (have["image_size"] or have["wrist_size"])
    # the other: an AR policy's weights as a discrete-diffusion policy's start (Discrete Diffusion VLA and LLaDA-VLA
    # start from an AR VLM): every weight copied, the mask token's embedding new
    to_chunk = set(diff) == {"attention"} and (have["attention"], want["attention"]) == ("causal", "chunk")
    if diff and not (adds_cameras or to_chunk):
        raise Refused(f"--init {path}: its model config differs from this run's: "
                      + ", ".join(f"{k} {h!r} there vs {w!r} here" for k, (h, w) in diff.items()),
                      "a checkpoint of this run's model config (flags and data as it was trained), "
                      "or one without cameras when this run adds them")
    if adds_cameras:
        add_cameras(model, init)
    elif to_chunk:
        src = init.state_dict()
        with torch.no_grad():
            src["action_emb.weight"] = torch.cat([src["action_emb.weight"], model.action_emb.weight[-1:]])
        model.load_state_dict(src)
    else:
        model.load_state_dict(init.state_dict())
    rec = cfg.get("record", {})
    return atok, {"path": str(path), "git_rev": rec.get("git_rev"), "data": rec.get("data"),
                  "steps": rec["history"][-1]["step"] if rec.get("history") else None,
                  "hyper": rec.get("hyper"), "partial": rec.get("partial"),
                  **({"cameras_added": model.cfg.n_image_tokens} if adds_cameras else {}),
                  **({"attention": "causal -> chunk (mask token added)"} if to_chunk else {}),
                  **({"init_from": rec["init_from"]} if rec.get("init_from") else {})}   # the whole chain


CAMERA_FIELDS = ("image_size", "wrist_size", "patch", "image_encoder")


def add_cameras(model, init) -> None:
    """`init`'s weights into `model`, which is `init` with image tokens added after its object tokens: every weight
    is copied, the position embeddings after the new tokens move along with their positions, and the camera
    encoders' output projections start at zero, so the image tokens enter as their positions alone and the
    policy learns what to read from them."""
    src, dst = init.state_dict(), model.state_dict()
    at, n = init.cfg.perception.stop, model.cfg.n_image_tokens     # where the image tokens go, how many
    for k, v in src.items():
        if k == "pos_emb.weight":
            dst[k][:at], dst[k][at + n:] = v[:at], v[at:]
        else:
            dst[k] = v
    model.load_state_dict(dst)
    stem_outputs = {"patch_in", "wrist_patch_in", "image_conv.proj", "wrist_conv.proj"}    # linear or conv stems
    with torch.no_grad():
        for name, module in model.named_modules():
            if name in stem_outputs:
                module.weight.zero_(), module.bias.zero_()


def save_train_state(path: Path, step, model, opt, sched, gen, hyper, seed, history, elapsed):
    """Everything needed to continue bit-for-bit: weights, optimiser, schedule, both RNG streams, history."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:          # an interrupt never leaves a half-written state
        torch.save({"step": step, "model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                    "gen": gen.get_state(), "torch_rng": torch.get_rng_state(), "hyper": hyper, "seed": seed,
                    "history": history, "elapsed": elapsed}, tmp)


def load_train_state(path: Path, model, opt, sched, gen, hyper, seed):
    """The training state save_train_state wrote, into these objects, when it was written with these settings.
    -> (step, history, elapsed seconds)"""
    resume_state(path)
    try:
        st = torch.load(path, weights_only=False)
    except Exception as e:  # noqa: BLE001  (torch.load raises many types for a damaged file)
        raise Refused(f"--resume: training state {path} is unreadable ({e})",
                      "a state torch.save wrote (delete this one to start over)") from None
    if st["hyper"] != hyper or st["seed"] != seed:
        raise Refused(f"--resume: {path} was written with other settings (hyper {st['hyper']}, seed {st['seed']}); "
                      f"now hyper {hyper}, seed {seed}", "the settings of the interrupted run, or no --resume")
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["opt"])
    sched.load_state_dict(st["sched"])
    gen.set_state(st["gen"])
    torch.set_rng_state(st["torch_rng"])
    return st["step"], st["history"], st["elapsed"]


if __name__ == "__main__":
    sys.exit(main())
