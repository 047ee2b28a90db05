"""Convolution weight gradients as matrix multiplies, for bfloat16 training on small feature maps.

The trainable trunk runs on cached stem features, so its maps are small (5x8 in layer3, 3x4 in
layer4 at the default 128x96 input). On such maps oneDNN's bfloat16 weight-gradient kernel
(``brgconv_bwd_w``) runs at a fraction of its own forward convolution's rate: for the 512-channel
3x3 convolution at batch 128, 34.8 ms against 10.5 ms forward (``benchmarks/train_speed.py``
prints the whole step). The same gradient written as one matrix multiply per kernel offset,

    dW[:, :, i, j] = dY^T  X[:, i::stride, j::stride]   (batch x rows x columns folded into one axis),

ran in 10.7 ms, and faster than oneDNN for every convolution of the trunk. Within
:func:`matmul_weight_grads` the trainable convolutions of a model compute their forward pass and
their input gradient with oneDNN as before and only the weight gradient this way.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn


def conv_weight_grad(x: torch.Tensor, grad_out: torch.Tensor, kernel: tuple[int, int], stride: tuple[int, int],
                     padding: tuple[int, int]) -> torch.Tensor:
    """The gradient of an ungrouped, undilated 2-D convolution's weight, (out, in, kh, kw), in ``x``'s dtype."""
    n, c_in = x.shape[:2]
    c_out, oh, ow = grad_out.shape[1:]
    (kh, kw), (sh, sw), (ph, pw) = kernel, stride, padding
    xp = F.pad(x, (pw, pw, ph, ph)).permute(0, 2, 3, 1)  # (N, H, W, C_in), a view
    g = grad_out.permute(1, 0, 2, 3).reshape(c_out, n * oh * ow)
    out = torch.empty(c_out, kh, kw, c_in, dtype=x.dtype)
    for i in range(kh):
        for j in range(kw):
            shifted = xp[:, i:i + sh * (oh - 1) + 1:sh, j:j + sw * (ow - 1) + 1:sw, :].reshape(n * oh * ow, c_in)
            torch.mm(g, shifted, out=out[:, i, j, :])
    return out.permute(0, 3, 1, 2)


class _Conv2dMatmulWeightGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding):
        ctx.save_for_backward(x, weight)
        ctx.stride, ctx.padding, ctx.has_bias = stride, padding, bias is not None
        return F.conv2d(x, weight, bias, stride, padding)

    @staticmethod
    def backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad_out, x, weight, None, list(ctx.stride), list(ctx.padding), [1, 1], False, [0, 0], 1,
                [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            grad_w = conv_weight_grad(x, grad_out, tuple(weight.shape[2:]), ctx.stride, ctx.padding)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = grad_out.sum((0, 2, 3))
        return grad_x, grad_w, grad_b, None, None


def _supported(m: nn.Module) -> bool:
    return (type(m) is nn.Conv2d and m.weight.requires_grad and m.groups == 1 and m.dilation == (1, 1)
            and m.padding_mode == "zeros" and isinstance(m.padding, tuple))


def _forward(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    bias = None if conv.bias is None else conv.bias.to(dtype)
    with torch.autocast("cpu", enabled=False):
        return _Conv2dMatmulWeightGrad.apply(x.to(dtype), conv.weight.to(dtype), bias, conv.stride, conv.padding)


@contextmanager
def matmul_weight_grads(model: nn.Module) -> Iterator[int]:
    """Within, every trainable plain ``nn.Conv2d`` of ``model`` gets its weight gradient from
    :func:`conv_weight_grad` (yields how many); outside, the modules are untouched (export, the
    inference runtimes and checkpoints see ordinary convolutions)."""
    convs = [m for m in model.modules() if _supported(m)]
    for m in convs:
        m.forward = _forward.__get__(m)
    try:
        yield len(convs)
    finally:
        for m in convs:
            del m.forward
