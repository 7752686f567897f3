"""Learned models: CCMINN and the FNN baseline (inverse), MLP/RBF/CC forward models.

Inverse models are :class:`~controller.models.flat.FlatModule` subclasses: their parameters are
views of one flat float32 buffer, so the loop adopts new weights with one copy.
"""

from __future__ import annotations

from controller.model_names import INVERSE_MODEL_NAMES
from controller.models.ccminn import CCMINN, CCMINNNumpy, CCMINNPull
from controller.models.flat import FlatModule, FlatSwapper, copy_flat, script_and_warm
from controller.models.fnn import FNN, FNNNumpy

__all__ = [
    "CCMINN",
    "FNN",
    "INVERSE_MODELS",
    "CCMINNNumpy",
    "CCMINNPull",
    "FNNNumpy",
    "FlatModule",
    "FlatSwapper",
    "copy_flat",
    "make_inverse_model",
    "script_and_warm",
]

INVERSE_MODELS = dict(zip(INVERSE_MODEL_NAMES, (CCMINN, CCMINNPull, FNN), strict=True))


def make_inverse_model(name: str, s_mm: float, D_mm: float, seed: int = 0) -> FlatModule:
    """An inverse model by name (``ccminn``, ``ccminn-pull`` or ``fnn``) for geometry s, D
    in mm."""
    key = name.strip().lower() if isinstance(name, str) else name
    if key not in INVERSE_MODELS:
        raise ValueError(f"unknown inverse model {name!r}; valid: {', '.join(INVERSE_MODELS)}")
    return INVERSE_MODELS[key](s_mm, D_mm, seed=seed)
