"""The inverse models' names, for command lines that check them before torch is imported
(``tdcr run --model``): ``controller.models.INVERSE_MODELS`` maps the same names to the classes."""

from __future__ import annotations

__all__ = ["DEFAULT_INVERSE_MODEL", "INVERSE_MODEL_NAMES"]

#: CCMINN as Duan et al. (2025) give it (input X = v), CCMINN with the pull input
#: (docs/models.md), the FNN baseline
INVERSE_MODEL_NAMES = ("ccminn", "ccminn-pull", "fnn")
#: the network a run, a calibration and the experiments start de novo when none is named:
#: CCMINN with the pull input (docs/robustness.md: a lower true error on 20 of 24 plants)
DEFAULT_INVERSE_MODEL = "ccminn-pull"
