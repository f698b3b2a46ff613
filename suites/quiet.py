"""robosuite's console chatter, dropped: its INFO and WARNING lines (`[robosuite WARNING] The config has defined for
the controller "legs"...` for every robot part the Panda lacks, `[robosuite INFO] Loading controller configuration`)
come from every environment every worker builds and say nothing about a run. Its ERROR and CRITICAL lines always
reach the console, and so do our own warnings (they do not go through robosuite's logger).

`bench.run --verbose` sets VLA_VERBOSE=1, which lets the INFO and WARNING lines through again. The filter reads the
variable at each record, so it holds in the driver and in every worker it spawns (they inherit the environment),
whenever robosuite was imported. The five setup lines robosuite logs at import (no private macro file, how to write
one, robosuite_models, the mink whole-body IK: robots and tools this project does not use) are dropped even then.
"""
from __future__ import annotations

import logging
import os

ROBOSUITE_LOGGER = "robosuite_logs"          # robosuite.utils.log_utils.DefaultLogger's name
VERBOSE_ENV = "VLA_VERBOSE"
_CHATTER = ("No private macro file found", "It is recommended to use a private macro file", "To setup, run:",
            "Could not import robosuite_models", "Could not load the mink-based whole-body IK")


def verbose() -> bool:
    return os.environ.get(VERBOSE_ENV, "") not in ("", "0")


def set_verbose(on: bool = True) -> None:
    """For this process and the workers it starts from now on (they inherit the environment)."""
    os.environ[VERBOSE_ENV] = "1" if on else "0"


class _DropChatter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if str(record.msg).startswith(_CHATTER):
            return False
        return record.levelno >= logging.ERROR or verbose()


def quiet_robosuite() -> None:
    """Install the filter on robosuite's logger (before robosuite is first imported, so that its import lines are
    caught too); calling it again changes nothing."""
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    if not any(isinstance(f, _DropChatter) for f in logger.filters):
        logger.addFilter(_DropChatter())
