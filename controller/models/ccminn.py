"""CCMINN, the constant-curvature-model-inspired inverse model (Duan et al. 2025, sec. 2.2, Fig. 3).

Input: desired tip (x, y) in mm, frame B, shape (B, 2). Output: the four cable lengths l_i in mm,
shape (B, 4) (l_i = s + delta_i, tendon i at (i-1)*90 deg).

Layers (all internal quantities are lengths divided by s, so that the net sees numbers of order 1):

* input X = v = [-x, -y, x, y] / s (the paper's; architecture ``ccminn-v1``), or with the pull
  input X = v + max(v, 0) per component (:class:`CCMINNPull`, ``ccminn-v2``, model name
  ``ccminn-pull``; :func:`ccminn_inputs`)
* feature extraction: J = tanh(W_f2 tanh(W_f1 X + b_f1) + b_f2), two fully connected layers of 20
* CC inspiration layers, eq. (8) with s -> 1 in these units, k = 2 s D / L^2 (dimensionless) from
  the input tip through the closed-form cubic eq. (6) (``controller.kinematics.cc_factor_t``):
  O_N = tanh(k W1 J) + tanh(W2 J)   (non-linear inspired part, NLIP)
  O_L = W2 J - 1                    (linear inspired part, LIP)
  gamma = O_N - O_L
  With W1 J = X and W2 J small this is gamma = k X + 1, i.e. eq. (7) divided by s.
* output: two fully connected layers of 4, linear, and l = s * output.

Choices the paper leaves open (docs/models.md; identical in the FNN baseline where they apply):
tanh in the feature layers; Xavier-uniform weights and zero biases from a seeded generator;
input and output scaled by s. Specific to CCMINN: the two output layers start as the identity, so
that the untrained net already has the form of eq. (7) (the CC inspiration); W1 and W2 have no
bias, as in eq. (8).

Why the pull input. Component v_i is, up to eq. (7)'s factor k, how much longer cable i is than
s: negative where tendon i is the pulled one of its pair, positive where it is the released
one. A built robot bends by another amount per mm of cable on each
side of a pair (hole radii a few tenths of a mm apart, friction), so the inverse map has a kink
where a pair's pulled tendon changes, on the lines x = 0 and y = 0, and the tendon a loop
reverses turns there too. Smooth tanh features of v fit a kink only with many of them; with
X_i = v_i + max(v_i, 0) the first layer has both the line (X_i - X_{i+2} = 3 v_i) and the kink
(X_i + X_{i+2} = |v_i|) at its disposal, and every input still carries the tip everywhere (so
the one-epoch CC pretraining starts as before; max(v, 0) alone left two inputs at zero and the
first loop 12-22 mm further off). It is the default de novo network
(``controller.model_names.DEFAULT_INVERSE_MODEL``). Measured on the robustness family
(docs/robustness.md, "Where main stands"): the true error after learning lower than with the
paper's input on 20 of 24 plants, the medians 0.560 -> 0.516 mm (seed 0) and 0.610 -> 0.559 mm
(seed 1). On a streamed target its first update's model once left the travel at targets
inside the pool's range (tests/test_igtl_run.py's Lissajous stopped on "model output out of
range"); the learner's travel check over a stream's tips and targets now refuses such a
candidate (docs/models.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from controller.kinematics import cc_factor, cc_factor_t
from controller.models.flat import FlatModule
from controller.models.shared import x_map, xavier_init

__all__ = [
    "CCMINN",
    "CCMINNNumpy",
    "CCMINNPull",
    "cc_factor_py",
    "cc_factor_scalar",
    "cc_inspiration",
    "ccminn_inputs",
    "ccminn_layout",
    "set_cc_identity",
]

ARCHITECTURE = "ccminn-v1"  # the paper's input X = [-x, -y, x, y] / s
PULL_ARCHITECTURE = "ccminn-v2"  # the pull input X = v + max(v, 0)
HIDDEN = 20  # feature-extraction width (paper: 20)
OUT = 4


def ccminn_layout(hidden: int = HIDDEN) -> list[tuple[str, tuple[int, ...]]]:
    """Names and shapes of CCMINN's parameters, in flat-vector order.

    Weights are stored (inputs, outputs), the transpose of ``nn.Linear``'s, so that a layer is
    one ``addmm(b, x, W)`` with no transpose in the loop.
    """
    return [
        ("fe1_w", (4, hidden)), ("fe1_b", (hidden,)),
        ("fe2_w", (hidden, hidden)), ("fe2_b", (hidden,)),
        ("nlip_w", (hidden, OUT)),  # W1 of eq. (8), transposed
        ("lip_w", (hidden, OUT)),   # W2 of eq. (8), transposed
        ("out1_w", (OUT, OUT)), ("out1_b", (OUT,)),
        ("out2_w", (OUT, OUT)), ("out2_b", (OUT,)),
    ]


def cc_factor_py(x: float, y: float, s: float, D: float) -> float:
    """2 s D / L^2 for one tip (x, y) in mm, z from the cubic eq. (6) (scalar math).

    Same branches as ``controller.kinematics.z_cubic`` (largest real root of
    w^3 - w^2 + rho^2 w - 0.281 rho^2 = 0, z = s w); a batch-1 call in the loop costs a few
    scalar operations here instead of some forty tensor operations.
    """
    rho2 = (x * x + y * y) / (s * s)
    p = rho2 - 1.0 / 3.0
    q = -2.0 / 27.0 + (1.0 / 3.0 - 0.281) * rho2
    if p >= 0.0:
        m = 2.0 * math.sqrt(p / 3.0)
        t = -m * math.sinh(math.asinh(3.0 * q / (2.0 * p) * math.sqrt(3.0 / p)) / 3.0)
    else:
        m = 2.0 * math.sqrt(-p / 3.0)
        disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
        if disc <= 0.0:
            c = min(1.0, max(-1.0, 3.0 * q / p * math.sqrt(-3.0 / p) / 2.0))
            t = m * math.cos(math.acos(c) / 3.0)
        else:
            h = max(1.0, -3.0 * abs(q) / (2.0 * p) * math.sqrt(-3.0 / p))
            t = -math.copysign(1.0, q) * m * math.cosh(math.acosh(h) / 3.0)
    z = s * (t + 1.0 / 3.0)
    return 2.0 * s * D / (x * x + y * y + z * z)


cc_factor_scalar = torch.jit.script(cc_factor_py)  # the same, compiled into the loop's graph


def ccminn_inputs(x: np.ndarray, y: np.ndarray, s_mm: float, pull_input: bool = False
                  ) -> np.ndarray:
    """CCMINN's input X (n, 4) for tips x, y (n,) mm in frame B: v = [-x, -y, x, y] / s, and
    with ``pull_input`` v + max(v, 0) (module docstring)."""
    v = np.stack([-x, -y, x, y], axis=1) / s_mm
    return v + np.maximum(v, 0.0) if pull_input else v


@torch.jit.script
def cc_inspiration(J: torch.Tensor, k: torch.Tensor, w1: torch.Tensor, w2: torch.Tensor
                   ) -> torch.Tensor:
    """Eq. (8) in units of s: gamma = tanh(k W1 J) + tanh(W2 J) - (W2 J - 1).

    J: (B, H) features, k: (B, 1) the factor 2sD/L^2, w1, w2: (H, 4) (W1, W2 transposed).
    Returns gamma (B, 4).
    """
    a = torch.mm(J, w1)
    b = torch.mm(J, w2)
    return torch.tanh(k * a) + torch.tanh(b) - b + 1.0


class CCMINN(FlatModule):
    """CCMINN for a robot of backbone length ``s_mm`` and tendon radius ``D_mm``."""

    architecture = ARCHITECTURE
    model_name = "ccminn"  # its name in make_inverse_model
    pull_input = False  # the paper's X = v; CCMINNPull: X = v + max(v, 0)
    # geometry is fixed per model: constants fold into the scripted graph (the scalar cubic)
    __constants__ = ["s_mm", "D_mm", "pull_input"]  # noqa: RUF012 - torch reads this name

    def __init__(self, s_mm: float, D_mm: float, hidden: int = HIDDEN, seed: int = 0) -> None:
        if not (s_mm > 0 and D_mm > 0 and D_mm < s_mm):
            raise ValueError(f"CCMINN needs 0 < D_mm < s_mm, got s_mm={s_mm}, D_mm={D_mm}")
        if hidden < 4:
            raise ValueError(f"CCMINN hidden width must be >= 4, got {hidden}")
        super().__init__(ccminn_layout(hidden))
        self.s_mm = float(s_mm)
        self.D_mm = float(D_mm)
        self.pull_input = bool(type(self).pull_input)
        self.hidden = int(hidden)
        self.register_buffer("x_map", x_map(self.s_mm), persistent=False)
        # the batch-1 inference path: (out, in) views of the weights for addmv, and constants
        for name in ("fe1_w", "fe2_w", "nlip_w", "lip_w", "out1_w", "out2_w"):
            self.register_transposed_view(name)
        self.register_buffer("ones_out", torch.ones(OUT), persistent=False)
        self.reset_parameters(seed)

    def reset_parameters(self, seed: int) -> None:
        """Xavier-uniform weights, zero biases (seeded); output layers start as the identity."""
        xavier_init(self, seed)
        with torch.no_grad():
            self.out1_w.copy_(torch.eye(OUT))
            self.out2_w.copy_(torch.eye(OUT))

    def forward(self, tip: torch.Tensor) -> torch.Tensor:
        """Cable lengths (B, 4) in mm for desired tips (B, 2) x, y in mm."""
        if tip.size(0) == 1:  # the loop's case: scalar cubic, see cc_factor_scalar
            xy: list[list[float]] = tip.tolist()
            x = xy[0][0]
            y = xy[0][1]
            kv = cc_factor_scalar(x, y, self.s_mm, self.D_mm)
            if not torch.is_grad_enabled():
                return self._lengths_one(x, y, kv).unsqueeze(0)
            k = torch.full((1, 1), kv, dtype=tip.dtype)
        else:
            k = cc_factor_t(tip[:, 0], tip[:, 1], self.s_mm, self.D_mm).unsqueeze(1)
        if self.pull_input:  # X = v + max(v, 0), v = [-x, -y, x, y] / s = tip @ x_map
            v = torch.mm(tip, self.x_map)
            h = torch.tanh(torch.addmm(self.fe1_b, v + torch.relu(v), self.fe1_w))
        else:  # X = v, folded into the first layer's weights
            h = torch.tanh(torch.addmm(self.fe1_b, tip, torch.mm(self.x_map, self.fe1_w)))
        J = torch.tanh(torch.addmm(self.fe2_b, h, self.fe2_w))
        g = cc_inspiration(J, k, self.nlip_w, self.lip_w)
        o = torch.addmm(self.out1_b, g, self.out1_w)
        # s * (o W + b) in one op
        return torch.addmm(self.out2_b, o, self.out2_w, beta=self.s_mm, alpha=self.s_mm)

    @torch.jit.export
    def infer_one(self, x: float, y: float) -> list[float]:
        """The loop's call: the four cable lengths (mm) for one desired tip x, y (mm), frame B.

        The batch-1 path of ``forward`` without its tensor input and output: Python floats in
        and out, no autograd (call it under ``torch.inference_mode()`` or ``no_grad``).
        """
        return self._lengths_one(x, y, cc_factor_scalar(x, y, self.s_mm, self.D_mm)).tolist()

    def _lengths_one(self, x: float, y: float, k: float) -> torch.Tensor:
        """The batch-1 forward without autograd, (4,) mm: the same maths as ``forward``.

        On tensors this small every dispatched op costs about a microsecond whatever its size,
        so this path has as few as it can: 1-D vectors and ``addmv`` on transposed views of
        the weights (bias and product in one op, no broadcast copy), k as addmv's ``alpha``
        (a Python scalar in a tensor op would cost a wrapped-number tensor), in-place
        activations and sums (no autograd here), the ``+ 1`` as a tensor: 14 dispatched ops
        (``infer_one``'s ``tolist`` included) where the general batch-1 path has 18, and 21 once
        the profiling executor has split three of its ``addmm`` into ``mm`` + ``add``.
        """
        xs = x / self.s_mm
        ys = y / self.s_mm
        if self.pull_input:
            X = torch.tensor([-xs + max(-xs, 0.0), -ys + max(-ys, 0.0), xs + max(xs, 0.0),
                              ys + max(ys, 0.0)], dtype=torch.float32)
        else:
            X = torch.tensor([-xs, -ys, xs, ys], dtype=torch.float32)
        h = torch.addmv(self.fe1_b, self.fe1_w_t, X).tanh_()
        J = torch.addmv(self.fe2_b, self.fe2_w_t, h).tanh_()
        # eq. (8) in units of s: tanh(k W1 J) + tanh(W2 J) - W2 J + 1 (beta=0: no bias term)
        a = torch.addmv(self.ones_out, self.nlip_w_t, J, beta=0.0, alpha=k).tanh_()
        b = torch.mv(self.lip_w_t, J)
        g = torch.tanh(b).sub_(b).add_(a).add_(self.ones_out)
        o = torch.addmv(self.out1_b, self.out1_w_t, g)
        return torch.addmv(self.out2_b, self.out2_w_t, o, beta=self.s_mm, alpha=self.s_mm)


def set_cc_identity(model: CCMINN, alpha: float = 0.1) -> None:
    """Set weights so that CCMINN reproduces eq. (7) (k-hyperparameter 0, cubic z).

    The first four features carry v = [-x, -y, x, y] / s scaled by alpha twice (tanh is linear
    to 1e-3 there; with the pull input v_i = (X_i - X_{i+2}) / 3), W1 undoes the scaling,
    W2 = 0 and the output layers are the identity. Used by tests to check the CC layers against
    eq. (7), and as a safe starting point instead of random outputs.
    """
    with torch.no_grad():
        model.flat.zero_()
        eye = torch.eye(4)
        model.fe1_w[:4, :4] = (alpha * (eye - torch.roll(eye, 2, dims=0)) / 3.0
                               if model.pull_input else alpha * eye)
        model.fe2_w[:4, :4] = alpha * eye
        model.nlip_w[:4, :] = eye / (alpha * alpha)
        model.out1_w.copy_(eye)
        model.out2_w.copy_(eye)


class CCMINNNumpy:
    """The same network in plain numpy, reading the weights from a flat float32 vector.

    Reference for benchmarks/inference.py (and a check of the torch forward). ``flat`` is held by
    reference: copying into it changes the outputs, as with the torch module.
    """

    def __init__(self, flat: np.ndarray, s_mm: float, D_mm: float, hidden: int = HIDDEN,
                 pull_input: bool = False) -> None:
        layout = ccminn_layout(hidden)
        self.flat = flat
        self.s = float(s_mm)
        self.D = float(D_mm)
        self.pull_input = bool(pull_input)
        self.p: dict[str, np.ndarray] = {}
        off = 0
        for name, shape in layout:
            k = int(np.prod(shape))
            self.p[name] = flat[off:off + k].reshape(shape)
            off += k
        if off != flat.shape[0]:
            raise ValueError(f"flat vector has {flat.shape[0]} values, CCMINN needs {off}")

    def __call__(self, tip: np.ndarray) -> np.ndarray:
        """Cable lengths (B, 4) in mm for tips (B, 2) in mm."""
        p = self.p
        x = tip[:, 0]
        y = tip[:, 1]
        X = ccminn_inputs(x, y, self.s, self.pull_input)
        if tip.shape[0] == 1:  # as the torch module: scalar cubic for one tip
            k = np.array([[cc_factor_py(float(x[0]), float(y[0]), self.s, self.D)]])
        else:
            k = cc_factor(x, y, self.s, self.D)[:, None]
        J = np.tanh(np.tanh(X @ p["fe1_w"] + p["fe1_b"]) @ p["fe2_w"] + p["fe2_b"])
        a = J @ p["nlip_w"]
        b = J @ p["lip_w"]
        g = np.tanh(k * a) + np.tanh(b) - b + 1.0
        o = (g @ p["out1_w"] + p["out1_b"]) @ p["out2_w"] + p["out2_b"]
        return o * self.s


class CCMINNPull(CCMINN):
    """CCMINN with the pull input X = v + max(v, 0) (architecture ``ccminn-v2``, module
    docstring): ``tdcr run --model ccminn-pull``."""

    architecture = PULL_ARCHITECTURE
    model_name = "ccminn-pull"
    pull_input = True
