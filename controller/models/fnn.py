"""The FNN baseline of Duan et al. (2025), sec. 2.2.2: a plain fully connected inverse model.

Same input and output as CCMINN (tip (B, 2) x, y in mm -> cable lengths (B, 4) in mm), same
input scaling X = [-x, -y, x, y] / s, output scaled by s, tanh hidden layers, Xavier-uniform
weights and zero biases: only the CC inspiration layers are missing. Hidden widths (20, 20, 8)
give 724 parameters against CCMINN's 720.
"""

from __future__ import annotations

import numpy as np
import torch

from controller.models.flat import FlatModule
from controller.models.shared import x_map, xavier_init

__all__ = ["FNN", "FNNNumpy", "fnn_layout"]

ARCHITECTURE = "fnn-v1"
HIDDEN = (20, 20, 8)


def fnn_layout(hidden: tuple[int, ...] = HIDDEN) -> list[tuple[str, tuple[int, ...]]]:
    """Names and shapes of the FNN's parameters (3 hidden layers + output), flat order."""
    if len(hidden) != 3:
        raise ValueError(f"FNN has exactly three hidden layers, got widths {hidden}")
    sizes = (4, *hidden, 4)
    layout: list[tuple[str, tuple[int, ...]]] = []
    for i in range(4):
        layout.append((f"fc{i + 1}_w", (sizes[i], sizes[i + 1])))  # (in, out)
        layout.append((f"fc{i + 1}_b", (sizes[i + 1],)))
    return layout


class FNN(FlatModule):
    """Fully connected inverse model for a robot of length ``s_mm`` (``D_mm`` kept for checks)."""

    architecture = ARCHITECTURE
    model_name = "fnn"  # its name in make_inverse_model

    def __init__(self, s_mm: float, D_mm: float, hidden: tuple[int, int, int] = HIDDEN,
                 seed: int = 0) -> None:
        if not (s_mm > 0 and D_mm > 0 and D_mm < s_mm):
            raise ValueError(f"FNN needs 0 < D_mm < s_mm, got s_mm={s_mm}, D_mm={D_mm}")
        super().__init__(fnn_layout(tuple(hidden)))
        self.s_mm = float(s_mm)
        self.D_mm = float(D_mm)
        self.hidden = tuple(int(h) for h in hidden)
        self.register_buffer("x_map", x_map(self.s_mm), persistent=False)
        xavier_init(self, seed)

    def reset_parameters(self, seed: int) -> None:
        """Xavier-uniform weights, zero biases (seeded)."""
        xavier_init(self, seed)

    def forward(self, tip: torch.Tensor) -> torch.Tensor:
        """Cable lengths (B, 4) in mm for desired tips (B, 2) x, y in mm."""
        # X = [-x, -y, x, y] / s = tip @ x_map, folded into the first layer's weights
        h = torch.tanh(torch.addmm(self.fc1_b, tip, torch.mm(self.x_map, self.fc1_w)))
        h = torch.tanh(torch.addmm(self.fc2_b, h, self.fc2_w))
        h = torch.tanh(torch.addmm(self.fc3_b, h, self.fc3_w))
        return torch.addmm(self.fc4_b, h, self.fc4_w, beta=self.s_mm, alpha=self.s_mm)

    @torch.jit.export
    def infer_one(self, x: float, y: float) -> list[float]:
        """The loop's call: the four cable lengths (mm) for one desired tip x, y (mm), frame B."""
        return self.forward(torch.tensor([[x, y]], dtype=torch.float32))[0].tolist()


class FNNNumpy:
    """The FNN in plain numpy over a flat float32 vector (held by reference)."""

    def __init__(self, flat: np.ndarray, s_mm: float, hidden: tuple[int, ...] = HIDDEN) -> None:
        self.s = float(s_mm)
        self.p: list[np.ndarray] = []
        off = 0
        for _, shape in fnn_layout(tuple(hidden)):
            k = int(np.prod(shape))
            self.p.append(flat[off:off + k].reshape(shape))
            off += k
        if off != flat.shape[0]:
            raise ValueError(f"flat vector has {flat.shape[0]} values, the FNN needs {off}")

    def __call__(self, tip: np.ndarray) -> np.ndarray:
        """Cable lengths (B, 4) in mm for tips (B, 2) in mm."""
        x = tip[:, 0]
        y = tip[:, 1]
        h = np.stack([-x, -y, x, y], axis=1) / self.s
        p = self.p
        for i in range(3):
            h = np.tanh(h @ p[2 * i] + p[2 * i + 1])
        return (h @ p[6] + p[7]) * self.s
