"""CCMINN's batch-1 inference path (``infer_one`` and ``forward`` at batch 1 without autograd):
same numbers as the general path, fewer ops, hot swap reaching it, autograd untouched."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from controller.models import CCMINN, FNN, FlatSwapper, script_and_warm

S, D = 200.0, 8.0
REL = 1e-5  # the brief: outputs within 1e-5 relative (mm) of the general path


def _tips(n: int, seed: int, r_max: float = 115.0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    r = r_max * np.sqrt(rng.uniform(0.0, 1.0, n))
    a = rng.uniform(-np.pi, np.pi, n)
    return torch.tensor(np.column_stack([r * np.cos(a), r * np.sin(a)]), dtype=torch.float32)


def _model(seed: int, scale: float = 1.0) -> CCMINN:
    m = CCMINN(S, D, seed=seed)
    with torch.no_grad():  # larger weights drive the tanh layers into their non-linear part
        m.flat.mul_(scale)
        m.flat.add_(0.05 * torch.randn(m.n_params, generator=torch.Generator().manual_seed(seed)))
    return m


def _general_one(m: torch.nn.Module, tip: torch.Tensor) -> torch.Tensor:
    """The batch-1 output of the general path (autograd on: the fast path is not taken)."""
    with torch.enable_grad():
        return m(tip).detach()


def _rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest difference relative to the size of the reference lengths (mm / mm)."""
    return float((a.double() - b.double()).abs().max() / b.double().abs().max())


@pytest.mark.learned
@pytest.mark.parametrize("seed,scale", [(0, 1.0), (1, 3.0), (2, 0.3)])
def test_fast_path_equals_general_path(seed, scale):
    m = _model(seed, scale)
    tips = _tips(200, seed)
    worst = 0.0
    with torch.no_grad():
        for i in range(tips.shape[0]):
            tip = tips[i:i + 1]
            fast = m(tip)
            assert fast.shape == (1, 4) and fast.dtype == torch.float32
            worst = max(worst, _rel_err(fast, _general_one(m, tip)))
    assert worst <= REL


def test_fast_path_under_inference_mode_and_at_the_origin():
    m = _model(3, 2.0)
    for tip in (torch.zeros(1, 2), torch.tensor([[1e-4, -1e-4]]), torch.tensor([[110.0, 0.0]])):
        ref = _general_one(m, tip)
        with torch.inference_mode():
            assert _rel_err(m(tip), ref) <= REL


def test_scripted_fast_path_follows_a_hot_swap():
    live, other = _model(4, 2.0), _model(5, 2.0)
    ref_live = CCMINN(S, D)
    ref_live.set_flat(live.get_flat())
    tips = _tips(20, 6)
    scripted = script_and_warm(live, tips[:1], warmup=3)
    swapper = FlatSwapper(scripted)
    with torch.no_grad():
        before = [scripted(tips[i:i + 1]) for i in range(20)]
        for i in range(20):
            assert _rel_err(before[i], _general_one(ref_live, tips[i:i + 1])) <= REL
        swapper.adopt(other.get_flat())  # the loop's copy into the live buffer
        for i in range(20):
            after = scripted(tips[i:i + 1])
            assert _rel_err(after, _general_one(other, tips[i:i + 1])) <= REL
            assert not torch.allclose(after, before[i])
            assert after.data_ptr() != before[i].data_ptr()  # fresh output, not a reused buffer
            x, y = (float(v) for v in tips[i])
            one = torch.tensor([scripted.infer_one(x, y)])  # the loop's call follows it too
            assert _rel_err(one, _general_one(other, tips[i:i + 1])) <= REL


def test_fast_path_has_fewer_tensor_ops_than_the_general_path():
    scripted = script_and_warm(CCMINN(S, D), torch.zeros(1, 2), warmup=2)

    def tensor_ops(graph: torch.Graph) -> int:
        n = 0
        for node in graph.nodes():
            if node.kind().startswith("aten::") and any(
                    o.type().kind() == "TensorType" for o in node.outputs()):
                n += 1
            for block in node.blocks():
                n += tensor_ops(block)  # type: ignore[arg-type]
        return n

    fast = tensor_ops(scripted.infer_one.graph)
    assert fast <= 14
    assert fast < tensor_ops(scripted.forward.graph) - 4  # the general path's ops are more


@pytest.mark.parametrize("make", [lambda: CCMINN(S, D, seed=10), lambda: FNN(S, D, seed=11)],
                         ids=["ccminn", "fnn"])
def test_infer_one_gives_floats_equal_to_forward(make):
    m = make()
    scripted = script_and_warm(m, torch.zeros(1, 2), warmup=2)
    tips = _tips(50, 12)
    with torch.inference_mode():
        for i in range(tips.shape[0]):
            x, y = (float(v) for v in tips[i])
            one = scripted.infer_one(x, y)
            assert isinstance(one, list) and len(one) == 4
            assert all(isinstance(v, float) for v in one)
            assert _rel_err(torch.tensor([one]), _general_one(m, tips[i:i + 1])) <= REL


def test_autograd_still_takes_the_general_path():
    m = _model(7)
    tip = _tips(1, 8)
    out = m(tip)  # grad mode: batch-1 training (the CC pretraining runs at batch 1)
    assert out.requires_grad
    out.sum().backward()
    g = m.grad_vector()
    assert np.isfinite(g).all() and np.count_nonzero(g) > 0.5 * g.size


def test_transposed_views_alias_the_flat_buffer():
    m = CCMINN(S, D, seed=9)
    m.check_aliasing()
    assert m.fe2_w_t.data_ptr() == m.fe2_w.data_ptr()
    assert torch.equal(m.fe2_w_t, m.fe2_w.t())
    assert "fe2_w_t" not in m.state_dict()  # not saved: the weights file holds ``flat`` only
    with pytest.raises(ValueError, match="needs 2-D"):
        m.register_transposed_view("fe1_b")
    m.fe2_w_t = m.fe2_w.detach().t().clone()  # a copy no longer follows the buffer
    with pytest.raises(RuntimeError, match="view 'fe2_w_t'"):
        m.check_aliasing()
