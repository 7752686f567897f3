"""The inverse models' names, for command lines that check them before torch is imported
(``tdcr run --model``): ``controller.models.INVERSE_MODELS`` maps the same names to the classes."""

from __future__ import annotations

__all__ = ["INVERSE_MODEL_NAMES"]

#: CCMINN (the paper's input), CCMINN with the pull input (docs/models.md), the FNN baseline
INVERSE_MODEL_NAMES = ("ccminn", "ccminn-pull", "fnn")
