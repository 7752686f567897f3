"""Operating modes of the online-learning framework (kept apart so light modules can log them)."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Mode"]


class Mode(IntEnum):
    """Operating mode (the value is what the run log stores)."""

    LEARNING = 1  # the pool records pairs, the learner trains when it is full
    APPLICATION = 2  # the model is applied; nothing is recorded
