"""The Suite / Task contract (DESIGN.md): what the runner needs from a task suite, nothing about models or decoders.

An environment is a gymnasium.Env whose observations are dicts of numpy arrays:
  "state"   float32 (D,)       privileged/low-dimensional state (Meta-World's 39-D vector; object poses in robosuite)
  "proprio" float32 (P,)       proprioception (end-effector position, gripper opening, ...)
  "image"   uint8  (H, W, 3)   optional agent-view RGB frame, only present when the task renders one
  "wrist_image" uint8 (H, W, 3) optional hand-camera frame of the same size (LIBERO-Long-like, make_env(wrist=True))
  "eef_pos" float32 (3,)       end-effector position (for traces), always present
and whose `info` after every step carries "success" (bool) and "subgoals" (int, sub-goals reached so far).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

# The camera frames' side when nobody asks for another (collection, evaluation, a model's image_size records its own)
DEFAULT_IMAGE_SIZE = 64
# Evaluation and demonstration seeds live in disjoint ranges, so no demonstration episode is ever evaluated.
SPLIT_OFFSETS = {"eval": 0, "demo": 1_000_000}


def episode_seed(suite: str, task: str, split: str, episode: int) -> int:
    """Deterministic per-episode seed; the same (suite, task, split, episode) always gives the same initial state."""
    if split not in SPLIT_OFFSETS:
        raise ValueError(f"unknown split {split!r}; valid: {sorted(SPLIT_OFFSETS)}")
    if episode < 0 or episode >= 1_000_000:
        raise ValueError(f"episode index {episode} out of range; valid: 0..999999")
    task_salt = zlib.crc32(f"{suite}/{task}".encode()) % 1000
    return SPLIT_OFFSETS[split] + episode * 1000 + task_salt


class Expert(Protocol):
    def reset(self) -> None: ...
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


@dataclass
class Task:
    name: str
    instruction: str
    max_steps: int
    n_subgoals: int
    make_env: Callable[[], Any]          # -> gymnasium.Env; reset(seed=episode_seed(...)) fixes the initial state
    make_expert: Callable[[], Expert]    # scripted expert on privileged state
    meta: dict = field(default_factory=dict)


@dataclass
class Suite:
    name: str
    action_dim: int
    tasks: dict[str, Task]
    binary_action_dims: tuple[int, ...] = ()   # dims tokenized as open/close (e.g. a robosuite gripper)
    has_image: bool = False                     # envs render a camera; make_env(use_image=False) skips it
    n_init_states: int | None = None            # fixed initial states (LIBERO-style); None = any seed
    aliases: dict[str, str] = field(default_factory=dict)   # other names users type (Meta-World's env ids) -> task
    # The simulator's control rate: env steps per simulated second (what a latency in seconds is worth in steps when
    # the world does not wait for the policy; bench.execution.latency). None: the suite does not say.
    control_hz: float | None = None
    # What the arm does on a step with no action to execute (a chunk not back yet): zero motion on every dimension
    # except `hold_dims` (grippers), which keep their last command, so a held object is not dropped; before the first
    # action they take `rest` (the gripper as reset leaves it).
    hold_dims: tuple[int, ...] = ()
    rest: tuple[float, ...] = ()               # the held dims' values before any action (one per hold_dims entry)

    def task(self, name: str) -> Task:
        """The task by its name or an alias (rows and seeds always use the task's own name, `Task.name`)."""
        name = self.aliases.get(name, name)
        if name not in self.tasks:
            also = f" (or their aliases, e.g. {next(iter(self.aliases))})" if self.aliases else ""
            raise KeyError(f"unknown task {name!r} in suite {self.name!r}; valid: {', '.join(self.tasks)}{also}")
        return self.tasks[name]

    def hold_action(self, last: np.ndarray | None) -> np.ndarray:
        """The action that holds the arm still: zeros (delta control: no motion), the held dims as last commanded."""
        a = np.zeros(self.action_dim, dtype=np.float32)
        for i, dim in enumerate(self.hold_dims):
            a[dim] = self.rest[i] if last is None else np.asarray(last, dtype=np.float32).reshape(-1)[dim]
        return a

    def seed(self, task: str, split: str, episode: int) -> int:
        task = self.task(task).name
        if self.n_init_states is not None and split == "eval" and not 0 <= episode < self.n_init_states:
            raise ValueError(f"initial-state index {episode} out of range for suite {self.name!r}; "
                             f"valid: 0..{self.n_init_states - 1}")
        return episode_seed(self.name, task, split, episode)
