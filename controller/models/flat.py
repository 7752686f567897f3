"""Modules whose parameters are views of one flat float32 buffer.

The control loop adopts a new weight vector between two ticks with one ``copy_`` into that buffer
(about a microsecond); no re-scripting, no allocation. This works for the TorchScript module too:
``torch.jit.script`` keeps the very same tensors, so the scripted module's parameters still alias
the buffer. A frozen or optimised module would fold them into constants, so export never freezes.

A subclass calls ``FlatModule.__init__`` with its layout, a list of ``(name, shape)``; each name
becomes an ``nn.Parameter`` (autograd and optimisers work on it as usual, and their in-place
updates land in the buffer) and ``self.flat`` is the buffer (a registered buffer, not a parameter).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

__all__ = [
    "FlatModule",
    "FlatSwapper",
    "Layout",
    "copy_flat",
    "layout_size",
    "script_and_warm",
]

Layout = Sequence[tuple[str, tuple[int, ...]]]


def layout_size(layout: Layout) -> int:
    """Number of float32 values a layout holds."""
    return int(sum(math.prod(shape) for _, shape in layout))


class FlatModule(nn.Module):
    """Base class: parameters are views of ``self.flat`` (float32, 1-D, contiguous).

    Subclasses set the class attribute ``architecture`` (a name stored with saved weights) and
    the geometry attributes ``s_mm`` and ``D_mm`` they were built for.
    """

    architecture = "flat"
    __jit_ignored_attributes__ = ["layout", "_views"]  # noqa: RUF012 - torch reads this name

    def __init__(self, layout: Layout) -> None:
        super().__init__()
        names = [name for name, _ in layout]
        if len(set(names)) != len(names):
            raise ValueError(f"layout has duplicate names: {names}")
        self.layout: list[tuple[str, tuple[int, ...]]] = [
            (str(n), tuple(int(d) for d in shape)) for n, shape in layout]
        flat = torch.zeros(layout_size(self.layout), dtype=torch.float32)
        self.register_buffer("flat", flat)
        self._views: list[tuple[str, str]] = []  # (view buffer, parameter) pairs
        offset = 0
        for name, shape in self.layout:
            k = math.prod(shape)
            # nn.Parameter of a view shares its storage: the parameter *is* part of ``flat``
            self.register_parameter(name, nn.Parameter(flat[offset:offset + k].view(shape)))
            offset += k

    @property
    def n_params(self) -> int:
        """Length of the flat weight vector."""
        return int(self.flat.numel())

    def get_flat(self) -> np.ndarray:
        """A copy of the weight vector (float32, (n_params,))."""
        return self.flat.detach().numpy().copy()

    def set_flat(self, vec: np.ndarray | torch.Tensor) -> None:
        """Copy a weight vector into the buffer (checked; see :func:`copy_flat`)."""
        copy_flat(self, vec)

    def grad_vector(self) -> np.ndarray:
        """The parameters' gradients laid out like the flat vector (zeros where none)."""
        out = np.zeros(self.n_params, dtype=np.float32)
        offset = 0
        for name, shape in self.layout:
            k = math.prod(shape)
            g = getattr(self, name).grad
            if g is not None:
                out[offset:offset + k] = g.detach().reshape(-1).numpy()
            offset += k
        return out

    def register_transposed_view(self, name: str) -> str:
        """Register ``name + "_t"``, the (out, in) transposed view of parameter ``name``.

        A non-persistent buffer sharing ``flat``'s memory (no copy, not saved), so a copy into
        the flat buffer reaches it too; used by inference paths that call ``addmv``. Returns
        the buffer's name.
        """
        p = getattr(self, name)
        if p.ndim != 2:
            raise ValueError(f"parameter {name!r} has shape {tuple(p.shape)}; needs 2-D")
        view_name = f"{name}_t"
        self.register_buffer(view_name, p.detach().t(), persistent=False)
        self._views.append((view_name, name))
        return view_name

    def check_aliasing(self) -> None:
        """Raise RuntimeError unless every parameter (and view) still lives inside ``flat``.

        ``.to()``, ``.double()`` or ``load_state_dict(assign=True)`` would silently break it.
        """
        base = self.flat.data_ptr()
        offset = 0
        for name, shape in self.layout:
            p = getattr(self, name)
            if p.data_ptr() != base + 4 * offset or p.dtype != torch.float32:
                raise RuntimeError(f"parameter {name!r} no longer aliases the flat buffer")
            offset += math.prod(shape)
        for view_name, name in self._views:
            v = getattr(self, view_name)
            if v.data_ptr() != getattr(self, name).data_ptr() or v.dtype != torch.float32:
                raise RuntimeError(f"view {view_name!r} no longer aliases the flat buffer")


def _as_vector(module: nn.Module, vec: np.ndarray | torch.Tensor) -> torch.Tensor:
    flat: torch.Tensor = module.flat  # type: ignore[assignment]
    t = torch.from_numpy(np.ascontiguousarray(vec)) if isinstance(vec, np.ndarray) else vec
    if t.ndim != 1 or t.numel() != flat.numel():
        raise ValueError(f"weight vector has shape {tuple(t.shape)}, the model needs "
                         f"({flat.numel()},)")
    if not torch.is_floating_point(t):
        raise ValueError(f"weight vector has dtype {t.dtype}, expected a float dtype")
    if not bool(torch.isfinite(t).all()):
        raise ValueError("weight vector holds NaN or infinite values")
    return t


def copy_flat(module: nn.Module, vec: np.ndarray | torch.Tensor) -> None:
    """Copy ``vec`` (n_params,) into ``module.flat`` in place (eager or scripted module).

    Refuses a vector of the wrong length, a non-float or a non-finite one (ValueError).
    """
    t = _as_vector(module, vec)
    with torch.no_grad():
        module.flat.copy_(t)  # type: ignore[operator]


class FlatSwapper:
    """Hot swap for the loop: ``adopt(vec)`` is one numpy copy into the live buffer.

    Built once (checks done here); ``adopt`` only checks the length, so the caller (the learner's
    publisher) must hand finite float32 vectors, as it validates before publishing.
    """

    def __init__(self, module: nn.Module) -> None:
        flat: torch.Tensor = module.flat  # type: ignore[assignment]
        if flat.dtype != torch.float32 or not flat.is_contiguous():
            raise ValueError("module.flat must be a contiguous float32 tensor")
        self._view = flat.detach().numpy()  # shares memory with the buffer
        self.n = int(self._view.shape[0])

    def adopt(self, vec: np.ndarray) -> None:
        """Copy a float32 vector of length ``n`` into the live weights."""
        if vec.shape != self._view.shape:
            raise ValueError(f"weight vector has shape {vec.shape}, expected ({self.n},)")
        np.copyto(self._view, vec, casting="same_kind")


def script_and_warm(module: nn.Module, example: torch.Tensor, warmup: int = 30
                    ) -> torch.jit.ScriptModule:
    """Script ``module`` (never frozen) and run ``warmup`` calls on ``example``.

    The first calls of a scripted module profile and optimise its graph (tens of ms); they must
    happen before the module goes live. The result shares the flat buffer (and the parameter
    objects) with ``module``, whose parameters are set to ``requires_grad=False``: export a
    module that is not being trained (the learner trains its own copy). Returns the scripted
    module in eval mode; raises RuntimeError if aliasing was lost.

    The warm-up runs under ``torch.no_grad()`` and ``torch.inference_mode()`` (the loop's mode),
    so it compiles the path the loop takes (CCMINN's batch-1 inference path, and the module's
    ``infer_one`` when it has one: the loop's call). Executor:
    TorchScript's default (profiling executor, optimisation on), deliberately: the legacy
    executor (``torch._C._jit_set_profiling_executor(False)``, process-wide) and no
    optimisation (``torch.jit.optimized_execution(False)``) measured no better within this VM's
    noise, and the optimisation switch is per thread, so setting it here
    would not reach the loop thread anyway.
    """
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)  # the live module only infers; autograd bookkeeping costs ~10 us
    with warnings.catch_warnings():
        # torch 2.x marks TorchScript deprecated; it is still the one way to a mutable,
        # parameter-sharing graph without Python in the loop
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(module)
    if scripted.flat.data_ptr() != module.flat.data_ptr():  # pragma: no cover - torch guarantee
        raise RuntimeError("scripting copied the flat buffer; hot swap would not reach it")
    for view_name, _ in getattr(module, "_views", ()):
        if getattr(scripted, view_name).data_ptr() != getattr(module, view_name).data_ptr():
            raise RuntimeError(f"scripting copied the view {view_name!r}; hot swap would not "
                               "reach it")  # pragma: no cover - torch guarantee
    infer = getattr(scripted, "infer_one", None)  # the loop's call, compiled on its own
    x, y = float(example[0, 0]), float(example[0, 1])
    for mode in (torch.no_grad, torch.inference_mode):  # the loop runs in inference mode
        with mode():
            for _ in range(max(int(warmup), 2)):
                scripted(example)
                if infer is not None:
                    infer(x, y)
    return scripted
