import contextlib

import pytest
import torch
from torch import nn

from crowdpilot.learning.conv_grad import SMALL_MAP, conv_weight_grad, matmul_weight_grads

CASES = [  # (in, out, H, W, kernel, stride, padding): the trunk's shapes, and odd ones
    (8, 16, 3, 4, 3, 1, 1), (8, 16, 5, 8, 3, 2, 1), (8, 16, 5, 8, 1, 2, 0), (6, 4, 7, 5, 3, 1, 0),
    (3, 5, 9, 9, (3, 1), (2, 1), (1, 0)),
]


@pytest.mark.parametrize("c_in,c_out,h,w,k,s,p", CASES)
def test_weight_gradient_equals_autograds(c_in, c_out, h, w, k, s, p):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, c_in, h, w, generator=g, dtype=torch.float64)
    conv = nn.Conv2d(c_in, c_out, k, s, p, bias=False).double()
    y = conv(x)
    grad_out = torch.randn(y.shape, generator=g, dtype=torch.float64)
    (expected,) = torch.autograd.grad(y, conv.weight, grad_out)
    got = conv_weight_grad(x, grad_out, conv.kernel_size, conv.stride, conv.padding)
    assert got.shape == conv.weight.shape
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("c_in,c_out,h,w,k,s,p", CASES + [(4, 6, 10, 12, 3, 1, 1)])
def test_the_whole_convolution_equals_autograds_on_small_and_large_maps(c_in, c_out, h, w, k, s, p):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, c_in, h, w, generator=g, dtype=torch.float64, requires_grad=True)
    conv = nn.Conv2d(c_in, c_out, k, s, p).double()
    y = conv(x)
    grad_out = torch.randn(y.shape, generator=g, dtype=torch.float64)
    expected = (y, *torch.autograd.grad(y, (x, conv.weight, conv.bias), grad_out))
    with matmul_weight_grads(conv):
        y2 = conv(x)
        got = (y2, *torch.autograd.grad(y2, (x, conv.weight, conv.bias), grad_out))
    small = y.shape[2] * y.shape[3] <= SMALL_MAP
    assert small == ((h, w) != (9, 9) and (h, w) != (10, 12))  # both paths are covered
    for a, b in zip(got, expected, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    assert conv.weight.grad is None  # autograd.grad: nothing accumulated


def _net():
    torch.manual_seed(0)  # 10x16 -> 5x8 (oneDNN's forward) -> 3x4 (matmuls throughout)
    return nn.Sequential(nn.Conv2d(8, 16, 3, 2, 1), nn.ReLU(), nn.Conv2d(16, 16, 3, 2, 1, bias=False),
                         nn.BatchNorm2d(16), nn.Conv2d(16, 4, 1, groups=2))


@pytest.mark.parametrize("bf16", [False, True])
def test_inside_the_context_gradients_match_and_outside_the_modules_are_untouched(bf16):
    x = torch.randn(6, 8, 10, 16, generator=torch.Generator().manual_seed(1), requires_grad=True)
    grads = []
    for fast in (False, True):
        net = _net()
        net[0].weight.requires_grad_(True)
        with matmul_weight_grads(net) if fast else contextlib.nullcontext(0) as n:
            assert n == (2 if fast else 0)  # the grouped convolution keeps oneDNN's path
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = net(x)
            assert out.dtype == (torch.bfloat16 if bf16 else torch.float32)
            x.grad = None
            out.float().square().sum().backward()
        grads.append([x.grad.clone()] + [p.grad.clone() for p in net.parameters()])
        assert all("forward" not in vars(m) for m in net.modules())
    for slow, fast in zip(*grads, strict=True):  # bf16: within 2% of the tensor's scale (8 bits of mantissa)
        scale = float(slow.abs().max())
        tol = dict(rtol=2e-2, atol=2e-2 * scale) if bf16 else dict(rtol=1e-5, atol=1e-5 * max(scale, 1.0))
        torch.testing.assert_close(fast, slow, **tol)


def test_frozen_convolutions_are_left_alone():
    net = _net()
    net[0].requires_grad_(False)
    with matmul_weight_grads(net) as n:
        assert n == 1
        assert "forward" not in vars(net[0]) and "forward" in vars(net[2])
