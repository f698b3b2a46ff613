"""robosuite logs five setup warnings at import (no private macro file, how to write one, robosuite_models, the
mink whole-body IK) about robots and controllers this project does not use. They are dropped here, before robosuite
is first imported; every other robosuite message, warnings included, still reaches the console."""
from __future__ import annotations

import logging

ROBOSUITE_LOGGER = "robosuite_logs"          # robosuite.utils.log_utils.DefaultLogger's name
_CHATTER = ("No private macro file found", "It is recommended to use a private macro file", "To setup, run:",
            "Could not import robosuite_models", "Could not load the mink-based whole-body IK")


class _DropImportChatter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_CHATTER)


def quiet_robosuite() -> None:
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    if not any(isinstance(f, _DropImportChatter) for f in logger.filters):
        logger.addFilter(_DropImportChatter())
