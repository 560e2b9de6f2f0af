"""FusableLinear: nn.Linear's parameters and maths; its compiled form is a broadcast sum."""
import pytest
import torch
from torch import nn
from torch.nn import functional as F

from glc_torchrl.models.gvm import make_mlp
from glc_torchrl.models.small_matmul import SMALL_MATMUL_MACS, FusableLinear
from numerics import assert_close_across_paths


def test_fusable_linear_has_nn_linear_s_parameters_and_state_dict():
    torch.manual_seed(0)
    a = FusableLinear(48, 64)
    torch.manual_seed(0)
    b = nn.Linear(48, 64)
    assert isinstance(a, nn.Linear)
    assert list(a.state_dict()) == list(b.state_dict())
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k])  # the same initialisation, the same draws
    mlp = make_mlp(64, 64, 2, 1)
    assert all(isinstance(m, FusableLinear) for m in mlp if isinstance(m, nn.Linear))
    assert list(mlp.state_dict()) == ["0.weight", "0.bias", "2.weight", "2.bias", "4.weight", "4.bias"]


def test_fusable_linear_is_f_linear_eagerly():
    torch.manual_seed(1)
    lin, x = FusableLinear(16, 8), torch.randn(3, 16)
    assert torch.equal(lin(x), F.linear(x, lin.weight, lin.bias))  # the same call


@pytest.mark.parametrize("shape", [(1, 64), (3, 64), (2, 5, 64)])
@pytest.mark.parametrize("bias", [True, False])
def test_the_compiled_form_equals_the_gemm_with_its_gradients(monkeypatch, shape, bias):
    """The broadcast sum the layer takes inside torch.compile (``is_compiling`` True here, so the
    branch runs eagerly): the GEMM's output and gradients, to the tolerance rule."""
    torch.manual_seed(2)
    lin = FusableLinear(64, 32, bias=bias)
    x = torch.randn(*shape, requires_grad=True)
    ref = F.linear(x, lin.weight, lin.bias)
    g_ref = torch.autograd.grad(ref.square().sum(), [x, *lin.parameters()])
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    out = lin(x)
    g = torch.autograd.grad(out.square().sum(), [x, *lin.parameters()])
    assert_close_across_paths(out, ref, steps=1, dtype=torch.float32)
    for a, b in zip(g, g_ref):
        assert_close_across_paths(a, b, steps=3, dtype=torch.float32)


def test_a_large_product_stays_a_gemm_when_compiling(monkeypatch):
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    calls = []
    real = F.linear
    monkeypatch.setattr(F, "linear", lambda *a: calls.append(1) or real(*a))
    lin = FusableLinear(64, 64)
    lin(torch.randn(SMALL_MATMUL_MACS // (64 * 64), 64))  # exactly at the threshold: fused
    assert calls == []
    lin(torch.randn(SMALL_MATMUL_MACS // (64 * 64) + 1, 64))
    assert calls == [1]
