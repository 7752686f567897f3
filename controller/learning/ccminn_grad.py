"""CCMINN's MAPE loss and its gradient in numpy, for the learner's minibatch steps.

Why: an online update is ``epochs_per_update * pool / batch_size`` (200 by default) minibatch
steps on a 720-parameter net. In eager torch one step costs ~1 ms here (a batch-10 forward
recomputes the cubic eq. (6) in some forty tensor ops, then autograd), which puts an update of
a 100-pair pool far above the 200 ms goal of issue 5. The CC factor k = 2sD/L^2 depends only on
the tips, so it is computed once per pool; forward and hand-written backward of the remaining
layers are some thirty numpy calls on tiny arrays.

The maths is CCMINN's forward (``controller.models.ccminn``, Fig. 3, eq. 8) with eq. (10) as the
loss; ``Trainer`` checks this forward against the model's own on every pool and falls back to
autograd if they ever differ, and tests compare the gradient with autograd's.
"""

from __future__ import annotations

import numpy as np

from controller.kinematics import cc_factor
from controller.models.ccminn import CCMINN, ccminn_inputs, ccminn_layout

__all__ = ["CCMINNGrad"]


class CCMINNGrad:
    """MAPE (eq. 10, percent) and its gradient for a CCMINN whose flat weights are ``flat``.

    ``flat`` (float32, n_params) is read by reference, so steps written into it are seen. Tips
    (B, 2) x, y in mm (frame B), cable lengths (B, 4) in mm; the gradient is laid out like the
    flat vector.
    """

    def __init__(self, model: CCMINN, flat: np.ndarray) -> None:
        if not isinstance(model, CCMINN):
            raise TypeError(f"CCMINNGrad needs a CCMINN, got {type(model).__name__}")
        self.s = float(model.s_mm)
        self.D = float(model.D_mm)
        self.pull_input = bool(model.pull_input)
        self.hidden = int(model.hidden)
        layout = ccminn_layout(model.hidden)
        self.p: dict[str, np.ndarray] = {}
        self.slices: dict[str, slice] = {}
        off = 0
        for name, shape in layout:
            k = int(np.prod(shape))
            self.p[name] = flat[off:off + k].reshape(shape)
            self.slices[name] = slice(off, off + k)
            off += k
        if off != flat.shape[0]:
            raise ValueError(f"flat vector has {flat.shape[0]} values, CCMINN needs {off}")
        self.grad = np.zeros(off, dtype=np.float64)

    def inputs(self, tips_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (n, 4), the model's input (``ccminn_inputs``), k = 2sD/L^2 (n, 1)) for tips
        (n, 2); once per pool.

        k is computed with the cubic z of eq. (6), as CCMINN's batch forward does.
        """
        x = tips_mm[:, 0].astype(np.float64)
        y = tips_mm[:, 1].astype(np.float64)
        X = ccminn_inputs(x, y, self.s, self.pull_input)
        k = cc_factor(x, y, self.s, self.D)[:, None]
        return X, k

    def forward(self, X: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Cable lengths (B, 4) mm from prepared inputs (see :meth:`inputs`)."""
        return self._forward(X, k)[-1]

    def _forward(self, X: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, ...]:
        p = self.p
        h = np.tanh(X @ p["fe1_w"] + p["fe1_b"])
        J = np.tanh(h @ p["fe2_w"] + p["fe2_b"])
        tA = np.tanh(k * (J @ p["nlip_w"]))
        B = J @ p["lip_w"]
        tB = np.tanh(B)
        g = tA + tB - B + 1.0
        o = g @ p["out1_w"] + p["out1_b"]
        out = self.s * (o @ p["out2_w"] + p["out2_b"])
        return h, J, tA, tB, g, o, out

    def loss_and_grad(self, X: np.ndarray, k: np.ndarray, y: np.ndarray) -> float:
        """MAPE (%) of the batch; its gradient is left in ``self.grad`` (float64, n_params)."""
        p = self.p
        s = self.s
        h, J, tA, tB, g, o, out = self._forward(X, k)
        err = out - y
        inv = 1.0 / np.abs(y)
        scale = 100.0 / err.size
        loss = scale * float(np.sum(np.abs(err) * inv))
        d_out = scale * np.sign(err) * inv
        gr = self.grad
        sl = self.slices
        d_lin = s * d_out  # through out = s * (o W + b)
        gr[sl["out2_w"]] = (o.T @ d_lin).ravel()
        gr[sl["out2_b"]] = d_lin.sum(0)
        d_o = d_lin @ p["out2_w"].T
        gr[sl["out1_w"]] = (g.T @ d_o).ravel()
        gr[sl["out1_b"]] = d_o.sum(0)
        d_g = d_o @ p["out1_w"].T
        d_a = d_g * (1.0 - tA * tA) * k  # through tanh(k * J W1)
        d_b = -d_g * tB * tB  # through tanh(J W2) - J W2
        gr[sl["nlip_w"]] = (J.T @ d_a).ravel()
        gr[sl["lip_w"]] = (J.T @ d_b).ravel()
        d_J = d_a @ p["nlip_w"].T + d_b @ p["lip_w"].T
        d_2 = d_J * (1.0 - J * J)
        gr[sl["fe2_w"]] = (h.T @ d_2).ravel()
        gr[sl["fe2_b"]] = d_2.sum(0)
        d_1 = (d_2 @ p["fe2_w"].T) * (1.0 - h * h)
        gr[sl["fe1_w"]] = (X.T @ d_1).ravel()
        gr[sl["fe1_b"]] = d_1.sum(0)
        return loss
