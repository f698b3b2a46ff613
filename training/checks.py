"""What training.train and training.distill check before any work (load data, collect trajectories, train): every path
and option they were given, so a typo or a damaged file is one line (common.cli), not a traceback minutes in.
training.train's checks are here whole; training.distill's own (check_distill) sit beside the trajectory files and
model comparisons they read, in training/distill.py, and use the shared ones here.
"""
from __future__ import annotations

from pathlib import Path

from common.cli import Refused, output_path, refusing
from models.checkpoint import load_checkpoint
from models.prefix import PREFIX_KEYS
from suites import SUITES
from suites.demos import check_demo_file
from training.data import split_demos


def known_suite(name: str) -> None:
    if name not in SUITES:
        raise Refused(f"unknown suite {name!r}", ", ".join(SUITES))


def checkpoint(flag: str, path, suite: str | None = None):
    """-> load_checkpoint's (model, action tokenizer, instruction tokenizer, config), or a refusal naming `flag`."""
    with refusing(f"{flag}: "):
        return load_checkpoint(path, suite=suite)


def demo_files(flag: str, spec: str, obs_keys=None) -> int:
    """Each of the comma-separated demonstration files exists, is HDF5 and holds the observations needed.
    -> how many demos they hold."""
    with refusing(f"{flag}: "):
        return sum(check_demo_file(path, obs_keys) for path in filter(None, spec.split(",")))


def resume_state(path: Path) -> None:
    if not path.is_file():
        raise Refused(f"--resume: no training state at {path}",
                      "the state an interrupted run wrote (every --save-every steps), or no --resume")


def check_train(a, obs_keys, data_path: str, out: Path, state_path: Path) -> None:
    """training.train's inputs: the perception keys, the data files (and enough demos to train on after the
    validation split), --init, the state to --resume, and where it writes."""
    unknown = [k for k in obs_keys if k not in PREFIX_KEYS]
    if unknown:
        raise Refused(f"--obs {','.join(obs_keys)}: unknown key(s) {', '.join(unknown)}",
                      f"comma-separated keys among {', '.join(PREFIX_KEYS)}")
    n_demos = demo_files("--data", data_path, obs_keys)
    if n_demos - len(split_demos(n_demos, a.val_share, a.seed)) < 1:
        raise Refused(f"--data holds {n_demos} demonstration(s) and --val-share {a.val_share} holds them all out",
                      "more demonstrations than validation ones (at least 2 with --val-share > 0), or --val-share 0")
    if a.init:
        checkpoint("--init", a.init, suite=a.suite)
    if a.resume:
        resume_state(state_path)
    output_path("--out", out)
    output_path("--state", state_path, kind="file")

