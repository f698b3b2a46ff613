"""What training.train and training.distill check before any work (load data, collect trajectories, train): every path
and option they were given, so a typo or a damaged file is one line (common.cli), not a traceback minutes in.
"""
from __future__ import annotations

from pathlib import Path

from common.cli import Refused, output_path, refusing

from models.checkpoint import load_checkpoint
from models.prefix import PREFIX_KEYS
from training.train import split_demos


def known_suite(name: str) -> None:
    from suites import SUITES
    if name not in SUITES:
        raise Refused(f"unknown suite {name!r}", ", ".join(SUITES))


def checkpoint(flag: str, path, suite: str | None = None):
    """-> load_checkpoint's (model, action tokenizer, instruction tokenizer, config), or a refusal naming `flag`."""
    with refusing(f"{flag}: "):
        return load_checkpoint(path, suite=suite)


def demo_files(flag: str, spec: str, obs_keys=None) -> int:
    """Each of the comma-separated demonstration files exists, is HDF5 and holds the observations needed.
    -> how many demos they hold."""
    from suites.collect import check_demo_file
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


def check_distill(a, teacher_path: Path, traj_path: Path, out: Path, state_path: Path):
    """-> the teacher, loaded (model, action tokenizer, instruction tokenizer, config)."""
    from training.distill import (load_trajectories, require_same_shape, require_student_of, states_file, teacher_folder,
                          with_student_states)
    known_suite(a.suite)
    teacher = checkpoint("--teacher", teacher_path, suite=a.suite)
    model, atok = teacher[0], teacher[1]
    obs_keys = teacher[3].get("record", {}).get("hyper", {}).get("obs_keys")
    if obs_keys is None:
        raise Refused(f"--teacher {teacher_path}: its record names no observation keys",
                      "a teacher written by `python -m training.train`")
    demo_files("--data", a.data or f"data/{a.suite}_demos.hdf5", obs_keys)
    for flag, name in (("--init", a.init), ("--student-states", a.student_states)):
        if name:
            path = teacher_folder(a.suite, name)
            other, otok, _, ocfg = checkpoint(flag, path, suite=a.suite)
            with refusing():
                require_same_shape(f"{flag} {path}", other, otok, model, atok, teacher_path)
                if flag == "--init":
                    require_student_of(path, ocfg, teacher_path)
    if a.stage == "train":          # stage 2 alone reads what stage 1 wrote
        with refusing("--stage train: "):
            traj = load_trajectories(traj_path)
            if a.student_states:
                with_student_states(traj, load_trajectories(states_file(traj_path,
                                                                        teacher_folder(a.suite, a.student_states))))
    if a.resume:
        resume_state(state_path)
    output_path("--out", out)
    output_path("--traj", traj_path, kind="file")
    return teacher
