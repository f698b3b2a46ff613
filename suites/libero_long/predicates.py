"""Goal predicates, evaluated on simulator state through a small read-only view (see SceneView).

A task's goal is a conjunction of these; info["subgoals"] counts how many hold. Placement predicates (In, On,
Stacked) also require that the gripper is not touching the object, so holding an object over the bin is not success.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class SceneView(Protocol):
    def body_pos(self, name: str) -> np.ndarray: ...            # world position of an item's root body
    def extent(self, name: str) -> tuple[np.ndarray, np.ndarray]: ...   # (lo, hi) local AABB of the item
    def joint(self, name: str) -> float: ...                    # articulated fixture's joint qpos
    def interior(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...  # cavity (centre, R, half)
    def touching_gripper(self, name: str) -> bool: ...


@dataclass(frozen=True)
class In:
    """`obj` has its centre inside the container cavity (xy strictly inside, z between floor and rim + margin)."""
    obj: str
    container: str
    margin: float = 0.02

    def __call__(self, v: SceneView) -> bool:
        c, R, half = v.interior(self.container)
        d = R.T @ (v.body_pos(self.obj) - c)
        inside_xy = bool(np.all(np.abs(d[:2]) < half[:2]))
        inside_z = -half[2] <= d[2] <= half[2] + self.margin
        return inside_xy and inside_z and not v.touching_gripper(self.obj)

    def __str__(self):
        return f"In({self.obj}, {self.container})"


@dataclass(frozen=True)
class On:
    """`obj` rests on top of `support`: its bottom within `tol` of the support's top face and its centre over it."""
    obj: str
    support: str
    tol: float = 0.015

    def __call__(self, v: SceneView) -> bool:
        lo_o, _ = v.extent(self.obj)
        lo_s, hi_s = v.extent(self.support)
        po, ps = v.body_pos(self.obj), v.body_pos(self.support)
        gap = (po[2] + lo_o[2]) - (ps[2] + hi_s[2])
        reach = np.minimum(-lo_s[:2], hi_s[:2])          # support's half footprint
        over = bool(np.all(np.abs(po[:2] - ps[:2]) < reach))
        return over and -self.tol <= gap <= self.tol and not v.touching_gripper(self.obj)

    def __str__(self):
        return f"On({self.obj}, {self.support})"


@dataclass(frozen=True)
class Stacked(On):
    """On() between two movable blocks; kept as its own name because the instruction says 'stack'."""

    def __str__(self):
        return f"Stacked({self.obj}, {self.support})"


@dataclass(frozen=True)
class Open:
    """An articulated fixture (drawer slide, box lid slide) is open past `threshold` (metres of travel)."""
    fixture: str
    threshold: float = 0.10

    def __call__(self, v: SceneView) -> bool:
        return v.joint(self.fixture) >= self.threshold

    def __str__(self):
        return f"Open({self.fixture})"


@dataclass(frozen=True)
class Closed:
    fixture: str
    threshold: float = 0.015

    def __call__(self, v: SceneView) -> bool:
        return v.joint(self.fixture) <= self.threshold

    def __str__(self):
        return f"Closed({self.fixture})"


def evaluate(goal, view: SceneView) -> tuple[int, bool]:
    """(sub-goals reached, success) for a conjunction `goal` (a sequence of predicates)."""
    n = sum(bool(p(view)) for p in goal)
    return n, n == len(goal)
