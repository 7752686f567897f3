"""Choices shared by CCMINN and the FNN baseline: input scaling and initialisation.

Both take the tip (x, y) in mm and feed X = [-x, -y, x, y] / s to their first layer, and both
start from Xavier-uniform (Glorot) weights and zero biases drawn from a seeded generator.
"""

from __future__ import annotations

import math

import torch

from controller.models.flat import FlatModule

__all__ = ["x_map", "xavier_init"]


def x_map(s_mm: float) -> torch.Tensor:
    """(2, 4) matrix M with [x, y] @ M = [-x, -y, x, y] / s (the paper's input layer)."""
    return torch.tensor([[-1.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0]]) / float(s_mm)


def xavier_init(model: FlatModule, seed: int) -> None:
    """Xavier-uniform for every 2-D parameter, zeros for every 1-D one (torch.Generator(seed))."""
    gen = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        for name, shape in model.layout:
            p = getattr(model, name)
            if len(shape) == 2:
                bound = math.sqrt(6.0 / (shape[0] + shape[1]))
                p.copy_(torch.rand(shape, generator=gen) * (2.0 * bound) - bound)
            else:
                p.zero_()
