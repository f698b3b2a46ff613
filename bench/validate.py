"""What bench.run checks in the driver before it writes anything (DESIGN.md, "Execution"): the suite, tasks and
episode range; flags that would be silently ignored; the run folder and --resume; and every method against its own
model: each checkpoint is loaded once here, each decoder's options resolved against it, the execution horizon
checked against its chunk. Workers then load the folders validated here, each with the sha256 hashed here (a
changed one stops the run; `--resume` refuses it). A refusal is `common.cli.Refused`.
"""
from __future__ import annotations

import json
import re
import socket
from pathlib import Path

from bench.execution.executors import RAY_INSTALL, ray_available
from bench.execution.latency import check_clock
from bench.execution.policy import check_execute
from bench.execution.worker import named_models, second_key
from common.cli import Refused, output_path, refusal, refusing
from common.files import folder_sha256
from decoders import get_decoder
from models.checkpoint import SHIPPED, checkpoint_path, load_checkpoint
from suites import get_suite

DECODER_FLAGS = (("sigma", "--sigma"), ("init", "--init"), ("fastv_k", "--fastv-k"), ("fastv_ratio", "--fastv-ratio"))
EPISODE_LIMIT = 1_000_000        # suites.base.episode_seed's range


def check_args(a):
    """-> (suite, tasks). The checks that need no model and no run folder."""
    with refusing():
        suite = get_suite(a.suite)
        tasks = [suite.task(t).name for t in a.tasks.split(",")] if a.tasks else list(suite.tasks)   # aliases too
        for t in tasks:
            suite.task(t)
    if len(set(tasks)) < len(tasks):
        raise Refused(f"--tasks {a.tasks} names a task twice", "each task once, comma-separated")
    last = a.first_episode + a.episodes - 1
    limit = suite.n_init_states or EPISODE_LIMIT
    if last >= limit:
        kind = f"the suite's {limit} fixed initial states" if suite.n_init_states else "the episode index range"
        raise Refused(f"--first-episode {a.first_episode} --episodes {a.episodes} reaches episode {last}, past {kind}",
                      f"--first-episode + --episodes <= {limit}")
    given = [flag for key, flag in DECODER_FLAGS if getattr(a, key) is not None]
    if a.decoder is not None:
        given.insert(0, "--decoder")
    if (a.preset or a.methods) and given:
        raise Refused(f"{', '.join(given)} with --{'preset' if a.preset else 'methods'} would be ignored",
                      "options inside each method, e.g. --methods 'early_exit(sigma=8)@student', or --decoder "
                      "with its flags and no --preset/--methods")
    if a.methods and a.model:
        raise Refused("--model with --methods would be ignored", "the model after each method's @, e.g. 'ar@teacher'")
    if a.resume and not a.out:
        raise Refused("--resume without --out", "--out naming the folder of the run to complete")
    return suite, tasks


def check_clock_args(a, suite) -> dict | None:
    """--latency, --latency-scale, --control-hz, --execution, --align -> the run's clock config (None: no clock)."""
    with refusing():
        return check_clock(a.latency, a.latency_scale, a.execution, a.align, a.control_hz, suite)


def check_run_folder(a, out: Path, labels: list[str], clock: dict | None = None) -> None:
    """--out must be a folder; a run already there needs --resume, and --resume needs the same run."""
    output_path("--out", out)
    # a run is its journal, or on a clone (journals are ignored by git) its Parquet file alone
    if any((out / f).exists() for f in ("episodes.jsonl", "episodes.parquet")) and not a.resume:
        raise Refused(f"--out {out} already holds a run", "--resume to complete it, or another --out")
    meta = out / "meta.json"
    if not (a.resume and meta.exists()):
        return
    try:
        old = json.loads(meta.read_text())["config"]
        was = (old["suite"], old["methods"], old.get("execute"))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise Refused(f"--resume: {meta} cannot be read ({type(e).__name__})",
                      "a meta.json written by bench.run, or another --out") from e
    if was != (a.suite, labels, a.execute):
        raise Refused(f"--resume with another suite, method list or --execute than the run in {out} (was "
                      f"{was[0]}: {was[1]}, execute {was[2]})",
                      f"--suite {was[0]}, the methods {' '.join(was[1])}, "
                      f"{'no --execute' if was[2] is None else f'--execute {was[2]}'}; or another --out")
    # rows of two devices, dtypes or batch sizes in one table would not compare (the executor does not matter)
    setting = {k: old.get(k, d) for k, d in (("device", "cpu"), ("dtype", "float32"), ("action_space", "bins"),
                                             ("batch_envs", 1))}
    asked = {"device": a.device, "dtype": a.dtype, "action_space": a.action_space, "batch_envs": a.batch_envs}
    if setting != asked:
        raise Refused(f"--resume with another --device, --dtype, --action-space or --batch-envs than the run in {out} "
                      f"(was {setting})", "the same as that run, or another --out")
    # episodes under two clocks would not compare either (a profile's numbers count, not only its name)
    if old.get("clock") != clock:
        was_clock = old.get("clock") or {}
        raise Refused(f"--resume with another latency model or execution than the run in {out} (was "
                      f"{_clock_flags(was_clock)})", f"{_clock_flags(was_clock)}, or another --out")


def _clock_flags(clock: dict) -> str:
    if not clock:
        return "--latency none"
    align = f" --align {clock['align']}" if clock["execution"] == "async" else ""
    return (f"--latency {clock['latency']} --latency-scale {clock['scale']:g} --control-hz {clock['control_hz']:g} "
            f"--execution {clock['execution']}{align}")


def check_executor(a) -> None:
    """--executor / --address: an address only for Ray, and Ray importable when asked for."""
    if a.address and a.executor != "ray":
        raise Refused(f"--address {a.address} without --executor ray would be ignored",
                      "--executor ray --address ADDR, or no --address")
    if a.executor == "ray" and not ray_available():
        raise Refused("--executor ray: Ray is not installed in this environment", RAY_INSTALL)
    if a.address and a.address != "auto":
        check_address(a.address)


def check_address(address: str, timeout_s: float = 5.0) -> None:
    """A cluster address is HOST:PORT or ray://HOST:PORT, and something listens there: ray.init on a dead address
    waits for many minutes before it gives up, so the driver knocks first."""
    m = re.fullmatch(r"(?:ray://)?\[?([^\[\]]+?)\]?:(\d+)", address)
    valid = "HOST:PORT of a running cluster's head (`ray start --head` prints it), ray://HOST:PORT, or auto"
    if not m:
        raise Refused(f"--address {address} is not an address", valid)
    try:
        socket.create_connection((m[1], int(m[2])), timeout=timeout_s).close()
    except OSError as e:
        raise Refused(f"--address {address}: nothing answers there ({type(e).__name__}: {e})", valid) from e


def check_models(suite, methods, execute: int | None) -> dict[str, str]:
    """Load each method's checkpoint once, resolve its decoder's options against it and the execution horizon
    against its chunk; load each second model its decoder names (speculative's draft) and check that it fits.
    -> {method label (a second model's: second_key(label, option)): the checkpoint folder validated} for the
    workers to load (and for meta.json's checkpoint_sha256)."""
    loaded, folders = {}, {}

    def load(label: str, name: str, role: str):
        path = checkpoint_path(suite.name, name)
        if not path.is_dir():
            shipped = sorted(p.parent.name for p in (SHIPPED / suite.name).glob("*/config.json"))
            raise Refused(f"method {label}: {role} {name!r} is neither a checkpoint shipped for suite "
                          f"{suite.name!r} nor a folder", f"{', '.join(shipped)}, or a checkpoint folder")
        key = path.resolve()
        with refusing(f"method {label}: "):
            if key not in loaded:
                loaded[key] = load_checkpoint(key, suite=suite.name, action_dim=suite.action_dim)
        return key, loaded[key]

    for m in methods:
        if m.policy != "token":
            continue
        key, own = load(m.label, m.model, "model")
        model = own[0]
        resolve_on(model, m.decoder, m.opts, f"method {m.label}", m.model)
        if execute is not None:
            with refusing():
                check_execute(execute, model.cfg.chunk, m.label)
        folders[m.label] = str(key)
        for option, name in named_models(m).items():
            second_folder, second = load(m.label, name, option)
            check_fits(own, second, f"method {m.label}: {option} {name} does not fit model {m.model}")
            folders[second_key(m.label, option)] = str(second_folder)
    return folders


# what a second model must share with the method's model to read its prefix and speak its tokens
PREFIX_FIELDS = ("instr_len", "instr_vocab", "state_dim", "proprio_dim", "object_slots", "object_cols", "image_size",
                 "wrist_size", "prev_action", "perceive")


def check_fits(own, second, who: str) -> None:
    """A second model (speculative's draft) decodes the same tokens from the same prefix as the method's model:
    tokens per chunk, vocabulary, action tokenizer (bins and statistics), instruction tokenizer and prefix inputs.
    `own`, `second`: load_checkpoint's (model, action tokenizer, instruction tokenizer, config)."""
    (a, _, _, ca), (b, _, _, cb) = own, second
    pairs = [("tokens per chunk", a.tokens_per_chunk, b.tokens_per_chunk), ("vocabulary", a.vocab_size, b.vocab_size)]
    pairs += [(f, ca["model"].get(f) or None, cb["model"].get(f) or None) for f in PREFIX_FIELDS]
    for what, x, y in pairs:
        if x != y:
            raise Refused(f"{who}: {what} {y} vs {x}", VALID_SECOND)
    for what in ("action_tokenizer", "instruction_tokenizer"):
        if ca[what] != cb[what]:
            raise Refused(f"{who}: another {what.replace('_', ' ')} (bins, statistics or vocabulary)", VALID_SECOND)


VALID_SECOND = ("a model with the method's tokens per chunk, vocabulary, action and instruction tokenizers and "
                "prefix inputs (e.g. a student distilled from it), or a decoder option that names none (draft=prev)")


def checkpoint_hashes(folders: dict[str, str]) -> dict[str, str]:
    """{method label: checkpoint folder} -> {method label: the folder's sha256}, each folder hashed once (meta.json
    records them; workers and --resume compare against them)."""
    by_folder: dict[str, str] = {}
    for folder in folders.values():
        if folder not in by_folder:
            by_folder[folder] = folder_sha256(folder)
    return {label: by_folder[folder] for label, folder in folders.items()}


def check_checkpoints_unchanged(out: Path, folders: dict[str, str], hashes: dict[str, str]) -> None:
    """--resume: every method's checkpoint is the one the run started with (a run recorded before hashes were kept
    has nothing to compare and passes)."""
    try:
        then = json.loads((out / "meta.json").read_text()).get("checkpoint_sha256") or {}
    except (OSError, ValueError):
        return                      # no meta.json, or check_run_folder has refused an unreadable one already
    for label, now in hashes.items():
        if then.get(label) not in (None, now):
            raise Refused(f"--resume: the checkpoint of method {label} ({folders[label]}) changed on disk since the "
                          f"run in {out} started (sha256 {then[label][:12]} then, {now[:12]} now)",
                          "the checkpoint the run started with, or another --out")


def resolve_on(model, decoder: str, opts: dict, who: str, model_name: str = "") -> dict:
    """A decoder's options resolved against the model it will run on; a refusal says the model's size, since an
    option can be valid for one model and not another (FastV's k)."""
    with refusing(f"{who}: "):
        dec = get_decoder(decoder)
    try:
        return dec.resolve(model, **opts)
    except ValueError as e:
        bad = refusal(e)
        which = f"its model {model_name}" if model_name else "the model"
        raise Refused(f"{who}: {bad.what}", f"{bad.valid}; {which} has {model.n_layers} layers and "
                      f"{model.tokens_per_chunk} tokens per chunk") from e


def check_micro(model, methods, out: str | None) -> None:
    """bench.tools.micro: every method resolves on the model, and plain ar (what speedups divide by) is among them."""
    if model.tokens_per_chunk < 2:
        raise Refused(f"a chunk of {model.tokens_per_chunk} token", "--chunk x --action-dim >= 2 (block costs "
                      "compare a 1-token and an n-1 token forward)")
    for label, name, opts in methods:
        resolve_on(model, name, opts, f"--methods {label}")
    if not any(label == "ar" for label, _, _ in methods):
        raise Refused(f"--methods {','.join(label for label, _, _ in methods)} has no ar",
                      "a list that includes ar (every speedup is relative to it)")
    if out:
        output_path("--out", out)

