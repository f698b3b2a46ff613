"""Checkpoint format: a folder with `model.safetensors` (weights and observation-normalisation buffers) and
`config.json` (model config, action-tokenizer statistics, instruction tokenizer, training record).

Loading checks what a run depends on and names the file and the mismatch: a missing or corrupt file, weights that do
not fit the config, a checkpoint of another suite or with another action size than the caller expects.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from common.paths import ROOT
from models.hf import HF_FORMAT, HFConfig, load_hf_model, save_hf_checkpoint
from models.fast import load_action_tokenizer
from models.tokenizers import ActionTokenizer, InstructionTokenizer
from models.transformer import ModelConfig, TokenModel

FORMAT = "vla-decode-bench/checkpoint/v1"


class CheckpointError(ValueError):
    pass


def save_checkpoint(path: str | Path, model: TokenModel, action_tok: ActionTokenizer,
                    instr_tok: InstructionTokenizer, record: dict | None = None) -> Path:
    if getattr(model, "is_hf", False):         # a `transformers` LM: its own save_pretrained folder (models/hf.py)
        return save_hf_checkpoint(path, model, action_tok, instr_tok, record)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path / "model.safetensors"))
    cfg = {"format": FORMAT, "model": model.cfg.to_dict(), "action_tokenizer": action_tok.state_dict(),
           "instruction_tokenizer": instr_tok.state_dict(), "record": record or {}}
    (path / "config.json").write_text(json.dumps(cfg, indent=2))
    return path


def load_checkpoint(path: str | Path, suite: str | None = None, action_dim: int | None = None,
                    dtype=torch.float32, device="cpu", attn: str | None = None):
    """-> (model in eval mode, ActionTokenizer, InstructionTokenizer, config dict). Our format or an HF one
    (models/hf.py: `attn` chooses its attention, e.g. eager for FastV)."""
    path = Path(path)
    cfg_file, w_file = path / "config.json", path / "model.safetensors"
    hf = False
    try:
        hf = cfg_file.is_file() and json.loads(cfg_file.read_text()).get("format") == HF_FORMAT
    except (json.JSONDecodeError, AttributeError):
        pass                                   # reported below, with the file's name
    for f in (cfg_file,) if hf else (cfg_file, w_file):
        if not f.is_file():
            raise CheckpointError(f"checkpoint file missing: {f}; valid: a checkpoint folder holding config.json "
                                  "and model.safetensors (`python -m training.train` writes one)")
    try:
        cfg = json.loads(cfg_file.read_text())
        if cfg.get("format") not in (FORMAT, HF_FORMAT):
            raise CheckpointError(f"{cfg_file}: format {cfg.get('format')!r}; valid: {FORMAT!r} or {HF_FORMAT!r}")
        mcfg = _model_config(cfg)
        atok = load_action_tokenizer(cfg["action_tokenizer"])
        itok = InstructionTokenizer(**cfg["instruction_tokenizer"])
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{cfg_file}: corrupt or incomplete config ({type(e).__name__}: {e}); valid: the "
                              "config.json save_checkpoint wrote (restore or retrain it)") from e
    if suite is not None and mcfg.suite != suite:
        raise CheckpointError(f"{path}: checkpoint was trained for suite {mcfg.suite!r}, not {suite!r}; valid: a "
                              f"checkpoint of suite {suite!r}")
    if action_dim is not None and mcfg.action_dim != action_dim:
        raise CheckpointError(f"{path}: checkpoint has action_dim {mcfg.action_dim}, the suite needs {action_dim}; "
                              f"valid: a checkpoint with action_dim {action_dim}")
    if atok.action_dim != mcfg.action_dim:
        raise CheckpointError(f"{cfg_file}: tokenizer has {atok.action_dim} dims but the model {mcfg.action_dim}; "
                              "valid: a tokenizer of the model's action_dim")
    fast = atok.kind == "fast"
    if fast != bool(getattr(mcfg, "max_tokens", 0)) or fast and (atok.vocab_size, atok.max_tokens) != (
            mcfg.vocab_size, mcfg.max_tokens):
        raise CheckpointError(f"{cfg_file}: the action tokenizer ({'FAST' if fast else '256 bins'}) does not fit the "
                              f"model (vocab_size {mcfg.vocab_size}, max_tokens {getattr(mcfg, 'max_tokens', 0)}); "
                              "valid: the tokenizer the model was trained with")
    if hf:
        try:
            model = load_hf_model(path, cfg["model"], attn=attn)
        except (OSError, ValueError) as e:
            raise CheckpointError(f"{path}: cannot load the HF checkpoint ({type(e).__name__}: {e}); valid: a folder "
                                  "`python -m training.train --arch ...` wrote") from e
        return model.to(device, dtype).eval(), atok, itok, cfg
    try:
        weights = load_file(str(w_file))
    except Exception as e:  # noqa: BLE001  safetensors raises several error types for damaged files
        raise CheckpointError(f"{w_file}: cannot read weights ({type(e).__name__}: {e}); valid: the "
                              "model.safetensors save_checkpoint wrote (this one is damaged or cut short: restore "
                              "or retrain it)") from e
    model = TokenModel(mcfg)
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{w_file}: weights do not match config.json: {str(e).splitlines()[0]} ...; valid: "
                              "the weights saved with that config.json") from e
    return model.to(device, dtype).eval(), atok, itok, cfg


def _model_config(cfg: dict):
    return (HFConfig if cfg["format"] == HF_FORMAT else ModelConfig)(**cfg["model"])


SHIPPED = Path(__file__).resolve().parent / "checkpoints"


def suite_names(suite: str) -> dict:
    """models/checkpoints/<suite>/names.json: which shipped checkpoints are the defaults and why, the default CEED exit
    point, and other names of shipped checkpoints ("aliases": former names, so that commands in older result folders
    still run, and names shared across suites such as student_seed). {} when absent."""
    f = SHIPPED / suite / "names.json"
    return json.loads(f.read_text()) if f.is_file() else {}


def shipped_path(suite: str, name: str) -> Path | None:
    """The folder of the checkpoint shipped for `suite` under `name` (or a former name), else None."""
    if "/" in name or not name:
        return None
    p = SHIPPED / suite / suite_names(suite).get("aliases", {}).get(name, name)
    return p if p.is_dir() else None


def checkpoint_path(suite: str, name: str) -> Path:
    """The folder a model name stands for, the one resolver of every command: the checkpoint shipped for `suite`
    under `name` or a former name (teacher, student, student_seed, ...), else the folder given. A bare name that is
    neither is where it would be shipped (models/checkpoints/<suite>/NAME), so a refusal names the place looked at."""
    shipped = shipped_path(suite, name)
    if shipped is not None:
        return shipped
    bare = bool(name) and "/" not in name and not Path(name).is_dir()
    return SHIPPED / suite / name if bare else Path(name)


def recorded_path(path) -> str:
    """How a training record names a checkpoint folder: a shipped one as models/checkpoints/<suite>/NAME, the same
    on every clone (records name their teacher and --init this way), any other as given."""
    p = Path(path)
    try:
        return str(SHIPPED.relative_to(ROOT) / p.resolve().relative_to(SHIPPED))
    except ValueError:
        return str(p)
