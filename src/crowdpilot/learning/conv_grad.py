"""The trainable convolutions as matrix multiplies, for training on small feature maps (bfloat16 or float32).

The trainable trunk runs on cached stem features, so its maps are small (5x8 in layer3, 3x4 in
layer4 at the default 128x96 input). On such maps oneDNN's bfloat16 kernels run far below this
CPU's matmul rate: its weight gradient (``brgconv_bwd_w``) for the 512-channel 3x3 convolution of
layer4 at batch 128 took 34.8 ms against 10.5 ms for its own forward pass, and that forward pass
and the input gradient ran at about half the matmul rate on the 3x4 map (``ONEDNN_VERBOSE``).
In float32 on an AVX2 CPU the same holds on the 3x4 and 2x2 maps of a 64x48 input: the trunk
trained at 113 samples/s with oneDNN's convolutions, 161 as matmuls (2 threads, batch 128).
Within :func:`matmul_weight_grads`, the trainable convolutions of a model

- take their input and weight in channels-last layout, in bfloat16 under autocast, else in the
  input's dtype (given NCHW, oneDNN copies both on every call), and hand back the weight gradient
  in the weight's own dtype and layout in one copy;
- compute the weight gradient as one matmul of the output gradient with the input's columns
  (im2col, :func:`conv_columns`): ``dW = dY^T cols``;
- on maps of at most ``SMALL_MAP`` output positions per image, compute the forward pass and the
  input gradient as matmuls as well (``Y = cols W^T``, ``dcols = dY W`` folded back by col2im),
  keeping the columns from the forward pass for the backward; larger maps keep oneDNN's forward
  pass and input gradient, which run near the matmul rate there.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

SMALL_MAP = 16  # output positions per image at or below which the whole convolution runs as matmuls


def _padded_nhwc(x: torch.Tensor, padding: tuple[int, int]) -> torch.Tensor:
    ph, pw = padding
    xp = F.pad(x, (pw, pw, ph, ph)) if ph or pw else x  # F.pad keeps channels-last, and copies even for 0
    return xp.permute(0, 2, 3, 1)  # (N, H, W, C): a view of NHWC memory


def conv_columns(x: torch.Tensor, kernel: tuple[int, int], stride: tuple[int, int],
                 padding: tuple[int, int]) -> torch.Tensor:
    """im2col: (N * out_rows * out_cols, kh * kw * C_in), the input window of every output position,
    ordered (kernel row, kernel column, channel), which is a channels-last weight's flattening."""
    (kh, kw), (sh, sw) = kernel, stride
    win = _padded_nhwc(x, padding).unfold(1, kh, sh).unfold(2, kw, sw)  # (N, oh, ow, C, kh, kw), a view
    n, oh, ow, c = win.shape[:4]
    return win.permute(0, 1, 2, 4, 5, 3).reshape(n * oh * ow, kh * kw * c)


def conv_weight_grad(x: torch.Tensor, grad_out: torch.Tensor, kernel: tuple[int, int], stride: tuple[int, int],
                     padding: tuple[int, int]) -> torch.Tensor:
    """The gradient of an ungrouped, undilated 2-D convolution's weight, (out, in, kh, kw), in ``x``'s
    dtype (channels-last strides): one matmul of the output gradient with the input's columns."""
    return _weight_grad(conv_columns(x, kernel, stride, padding), grad_out, kernel)


def _weight_grad(cols: torch.Tensor, grad_out: torch.Tensor, kernel: tuple[int, int]) -> torch.Tensor:
    c_out = grad_out.shape[1]
    g = grad_out.permute(0, 2, 3, 1).reshape(-1, c_out)  # a view when grad_out is channels-last
    return (g.t() @ cols).view(c_out, *kernel, -1).permute(0, 3, 1, 2)


def _col2im(dcols: torch.Tensor, x_shape: torch.Size, out_hw: tuple[int, int], kernel: tuple[int, int],
            stride: tuple[int, int], padding: tuple[int, int]) -> torch.Tensor:
    """The adjoint of :func:`conv_columns`: every window's gradient added back onto the input,
    accumulated in float32 at least; (N, C, H, W) with channels-last strides."""
    n, c, h, w = x_shape
    (oh, ow), (kh, kw), (sh, sw), (ph, pw) = out_hw, kernel, stride, padding
    d = dcols.view(n, oh, ow, kh, kw, c)
    acc = torch.zeros(n, h + 2 * ph, w + 2 * pw, c, dtype=torch.promote_types(dcols.dtype, torch.float32))
    for i in range(kh):
        for j in range(kw):
            acc[:, i:i + sh * (oh - 1) + 1:sh, j:j + sw * (ow - 1) + 1:sw, :] += d[:, :, :, i, j, :]
    return acc[:, ph:ph + h, pw:pw + w, :].permute(0, 3, 1, 2)


class _Conv2dMatmul(torch.autograd.Function):
    """conv2d that casts its input and weight to ``dtype`` in channels-last layout itself (oneDNN's
    bfloat16 kernels want NHWC: given NCHW they copy the input and the weight on every call, forward
    and backward) and returns the weight gradient in the weight's own dtype and layout, so the
    cast-back and the layout copy are one copy, not three.

    Weight gradients are always a matmul on the input's columns. On small maps (at most
    ``SMALL_MAP`` output positions per image: layer4's 3x4) the forward pass and the input
    gradient are matmuls too (``columns @ W^T`` and ``dY @ W`` folded back by :func:`_col2im`),
    the columns computed once in the forward pass and kept for the backward.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, dtype):
        xc = x.to(dtype, memory_format=torch.channels_last)
        wc = weight.to(dtype, memory_format=torch.channels_last)
        bc = None if bias is None else bias.to(dtype)
        kernel = tuple(weight.shape[2:])
        n, _, h, w = x.shape
        oh = (h + 2 * padding[0] - kernel[0]) // stride[0] + 1
        ow = (w + 2 * padding[1] - kernel[1]) // stride[1] + 1
        ctx.small = oh * ow <= SMALL_MAP
        ctx.stride, ctx.padding, ctx.kernel, ctx.has_bias = stride, padding, kernel, bias is not None
        ctx.x_shape, ctx.out_hw, ctx.x_dtype, ctx.w_dtype = x.shape, (oh, ow), x.dtype, weight.dtype
        ctx.b_dtype = None if bias is None else bias.dtype
        nhwc = weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous()
        ctx.w_format = torch.channels_last if nhwc else torch.contiguous_format
        if not ctx.small:
            ctx.save_for_backward(xc, wc)
            return F.conv2d(xc, wc, bc, stride, padding)
        cols = conv_columns(xc, kernel, stride, padding)
        w2d = wc.permute(0, 2, 3, 1).reshape(wc.shape[0], -1)  # (C_out, kh*kw*C_in), a view
        y = torch.addmm(bc, cols, w2d.t()) if bc is not None else cols @ w2d.t()
        ctx.save_for_backward(cols, wc)
        return y.view(n, oh, ow, -1).permute(0, 3, 1, 2)  # NCHW shape, channels-last memory

    @staticmethod
    def backward(ctx, grad_out):
        saved, weight = ctx.saved_tensors
        grad_out = grad_out.to(weight.dtype, memory_format=torch.channels_last)
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            if ctx.small:
                g = grad_out.permute(0, 2, 3, 1).reshape(-1, weight.shape[0])
                dcols = g @ weight.permute(0, 2, 3, 1).reshape(weight.shape[0], -1)
                grad_x = _col2im(dcols, ctx.x_shape, ctx.out_hw, ctx.kernel, ctx.stride, ctx.padding)
            else:
                grad_x = torch.ops.aten.convolution_backward(
                    grad_out, saved, weight, None, list(ctx.stride), list(ctx.padding), [1, 1], False, [0, 0], 1,
                    [True, False, False])[0]
            grad_x = grad_x.to(ctx.x_dtype)
        if ctx.needs_input_grad[1]:
            cols = saved if ctx.small else conv_columns(saved, ctx.kernel, ctx.stride, ctx.padding)
            grad_w = _weight_grad(cols, grad_out, ctx.kernel).to(ctx.w_dtype, memory_format=ctx.w_format)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = grad_out.sum((0, 2, 3)).to(ctx.b_dtype)
        return grad_x, grad_w, grad_b, None, None, None


def _supported(m: nn.Module) -> bool:
    return (type(m) is nn.Conv2d and m.weight.requires_grad and m.groups == 1 and m.dilation == (1, 1)
            and m.padding_mode == "zeros" and isinstance(m.padding, tuple))


def _forward(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    with torch.autocast("cpu", enabled=False):
        return _Conv2dMatmul.apply(x, conv.weight, conv.bias, conv.stride, conv.padding, dtype)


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
