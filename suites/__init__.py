"""Task suites. Each suite module exposes `make_suite() -> Suite`; imported lazily (simulators are heavy)."""
from __future__ import annotations

import importlib

from suites.base import Suite, Task, episode_seed

SUITES = {"metaworld": "suites.metaworld", "libero_long": "suites.libero_long"}


def get_suite(name: str) -> Suite:
    if name not in SUITES:
        raise KeyError(f"unknown suite {name!r}; valid: {', '.join(SUITES)}")
    return importlib.import_module(SUITES[name]).make_suite()


__all__ = ["SUITES", "Suite", "Task", "episode_seed", "get_suite"]
