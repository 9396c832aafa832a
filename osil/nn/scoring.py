"""The additive attention's scoring, ``v_h . tanh(q + c)``, fused into one autograd node.

The paper's soft attention (section 4.1, :mod:`osil.nn.attention`) scores element ``j`` for
query ``q`` as ``v^T tanh(q + c_j)``. Written with torch ops, that is a broadcast add, a tanh and
a matrix product with ``v`` (``(rows, D) @ (D, H)``, ``H`` = heads), and autograd then keeps
the tanh's output, runs ``tanh_backward`` and computes ``grad @ v``: a matrix product whose
inner dimension is ``H`` (= 2), which the CPU's BLAS runs far below its rate. The stacking
network spends most of its time there (``docs/performance.md``).

:func:`additive_logits` computes the same function from ``tanh(x) = 2 sigmoid(2x) - 1``, since
torch's CPU ``sigmoid`` runs 2.3-3.6x faster than its ``tanh``:

* forward: ``s = sigmoid(2q + 2c)`` (one pass over the broadcast shape, then one in place),
  then
  ``logits = (2v) s - sum(v)`` as one ``addmm`` into a head-major buffer;
* backward, written out: ``grad_pre = sigmoid'(.) (grad @ 4v)`` with ``grad @ 4v`` as ``H``
  broadcast multiply-adds, reduced to ``q``'s and ``c``'s own shapes (the broadcast's
  backward), and ``grad_v = 2 grad^T (s - 1/2)`` as one product over all rows.

The values are those of ``torch.tanh(q + c) @ v.T`` up to float32 rounding: ``2 sigmoid(2x) - 1``
is within ~2e-7 of ``tanh(x)`` (torch's ``tanh`` within 3e-8), so logits and gradients agree to
~1e-6 relative (``tests/test_scoring.py``). ``fused=False`` gives the plain torch composition
(``torch.tanh`` and autograd), kept as the reference the tests and
``benchmarks/stacking_policy.py`` compare against.

On CPU float32 tensors :func:`additive_logits` runs a C++ kernel instead
(:mod:`osil.nn.scoring_kernel`: one pass over the rows, the broadcast shape never stored; a
training step of the ``small`` network and its acting ~1.3x faster). :func:`implementation`
says which of the two runs: ``"kernel"``, or ``"torch"`` (the whole-tensor ops above) where
``$OSIL_SCORING=torch`` asks for them or the kernel cannot be built (no C++ compiler; a warning
says why). The two round differently (~1e-7), so a run's key holds the implementation it
trained with.

:func:`softmax_last` is the softmax that follows the scoring when it runs over a few elements (a
layout's blocks, a dimension's bins), where torch's CPU kernel is slow.
"""

from __future__ import annotations

import math
import os
import threading
import warnings

import torch
from torch import Tensor

from osil.nn import scoring_kernel

# Below this many elements of the broadcast shape the plain composition is faster: its three ops
# cost less per call than the fused node's dozen (~0.3 ms more per call at a few hundred elements)
_FUSED_MIN_ELEMENTS = 1 << 15


def _broadcast_numel(q: Tensor, c: Tensor) -> int:
    """Elements of the broadcast of ``q`` and ``c`` (without ``torch.broadcast_shapes``)."""
    n, a, b = 1, q.shape, c.shape
    for i in range(1, max(len(a), len(b)) + 1):
        n *= max(a[-i] if i <= len(a) else 1, b[-i] if i <= len(b) else 1)
    return n


# Scratch memory reused from call to call for the values that die inside one call: writing a
# few MB into memory that was just used is cheaper than into a fresh allocation (measured 16%
# of the acting time of the `small` network with its 10-copy ensemble). One per thread.
_SCRATCH = threading.local()


def _scratch(shape: torch.Size, like: Tensor) -> Tensor:
    """A tensor of ``shape`` on this thread's scratch memory for ``like``'s dtype and device;
    valid until the next call for the same dtype and device."""
    n = math.prod(shape)
    key = (like.dtype, like.device)
    pool = _SCRATCH.__dict__.setdefault("pool", {})
    buf = pool.get(key)
    if buf is None or buf.numel() < n:
        buf = pool[key] = torch.empty(n, dtype=like.dtype, device=like.device)
    return buf[:n].view(shape)


def _sigmoid_of_sum(q: Tensor, c: Tensor, scratch: bool = False) -> Tensor:
    """``sigmoid(2q + 2c)`` over the broadcast shape ``(..., D)`` (doubling is exact); in
    scratch memory when ``scratch`` (the caller uses it before the next call)."""
    small, large = (q, c) if q.numel() <= c.numel() else (c, q)
    if not scratch:
        return torch.add(small * 2.0, large, alpha=2.0).sigmoid_()  # (..., D)
    out = _scratch(torch.broadcast_shapes(q.shape, c.shape), large)  # (..., D)
    return torch.add(small * 2.0, large, alpha=2.0, out=out).sigmoid_()


def _logits(s: Tensor, v: Tensor) -> Tensor:
    """``(2v) s - sum(v)`` = ``tanh(.) @ v.T``: ``s (..., D)`` -> ``(..., H)`` (head-major memory:
    ``(H, R)`` transposed, so a caller's ``transpose(-1, -2)`` is contiguous per head)."""
    out = torch.addmm(v.sum(1, keepdim=True), v, s.view(-1, s.shape[-1]).t(), beta=-1.0,
                      alpha=2.0)  # (H, R)
    return out.t().view(*s.shape[:-1], v.shape[0])  # (..., H)


class _AdditiveLogits(torch.autograd.Function):
    """``tanh(q + c) @ v.T`` with broadcasting ``q``/``c`` (see :func:`additive_logits`)."""

    @staticmethod
    def forward(ctx, q: Tensor, c: Tensor, v: Tensor) -> Tensor:
        s = _sigmoid_of_sum(q, c)  # (..., D)
        ctx.save_for_backward(s, v)
        ctx.shapes = (q.shape, c.shape)
        return _logits(s, v)

    @staticmethod
    def backward(ctx, grad: Tensor):
        s, v = ctx.saved_tensors  # (..., D), (H, D)
        q_shape, c_shape = ctx.shapes
        H = v.shape[0]
        g = grad.reshape(-1, H)  # (R, H)
        s2 = s.view(-1, s.shape[-1])  # (R, D)
        gv = None
        if ctx.needs_input_grad[2]:  # 2 g^T (s - 1/2) = g^T tanh(.), without the cancellation
            half = torch.sub(s2, 0.5, out=_scratch(s2.shape, s2))  # (R, D) of 2 g^T s - sum(g)
            gv = torch.mm(g.t(), half).mul_(2.0)  # (H, D)
        v4 = v * 4.0  # (H, D)
        # grad @ 4v as H multiply-adds (a K = H product is slow); in scratch memory unless a
        # gradient below would be a view of it (an input of the full shape: no reduction)
        full = s.shape
        if q_shape != full and c_shape != full:
            gy = torch.mul(g[:, 0:1], v4[0], out=_scratch(s2.shape, s2))  # (R, D)
        else:
            gy = g[:, 0:1] * v4[0]  # (R, D)
        for h in range(1, H):
            gy.addcmul_(g[:, h : h + 1], v4[h])
        gpre = torch.ops.aten.sigmoid_backward.grad_input(gy, s2, grad_input=gy)  # in place
        gpre = gpre.view(s.shape)  # (..., D) d/d(q + c)
        gq = gc = None
        if ctx.needs_input_grad[0]:
            gq = gpre.sum_to_size(q_shape)  # the broadcast's backward
        if ctx.needs_input_grad[1]:
            gc = gpre.sum_to_size(c_shape)
        return gq, gc, gv


# torch's CPU softmax runs its vector loop along the softmax axis: on an axis shorter than the
# vector width (a handful of blocks, 15 bins) it falls back to scalar code, 3-5x slower than five
# whole-tensor ops (max, subtract, exp, sum, divide), forward and backward alike; from 16
# elements on (a full AVX-512 vector) torch's own kernel is faster, and on a GPU its one kernel
# beats five
_SHORT_SOFTMAX_MAX = 15


class _ShortSoftmax(torch.autograd.Function):
    """Softmax over the last axis from whole-tensor ops, with its backward written out."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        w = torch.sub(x, x.amax(-1, keepdim=True)).exp_()  # (..., N)
        w.div_(w.sum(-1, keepdim=True))  # (..., N)
        ctx.save_for_backward(w)
        return w

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (w,) = ctx.saved_tensors  # (..., N)
        gw = grad * w  # (..., N)
        return gw.sub_(w * gw.sum(-1, keepdim=True))  # w (g - <g, w>)


def softmax_last(x: Tensor) -> Tensor:
    """``torch.softmax(x, -1)``, from whole-tensor ops when the last axis is short (see
    ``_SHORT_SOFTMAX_MAX``) on a CPU; within ~2e-7 of torch's values and gradients."""
    if x.shape[-1] > _SHORT_SOFTMAX_MAX or x.device.type != "cpu":
        return torch.softmax(x, -1)
    if torch.is_grad_enabled() and x.requires_grad:
        return _ShortSoftmax.apply(x)
    w = torch.sub(x, x.amax(-1, keepdim=True)).exp_()  # (..., N)
    return w.div_(w.sum(-1, keepdim=True))


def fast_tanh(x: Tensor) -> Tensor:
    """``tanh(x)`` as ``2 sigmoid(2x) - 1`` (differentiable; within ~2e-7 of ``torch.tanh``)."""
    return torch.sigmoid(x * 2.0) * 2.0 - 1.0


IMPLEMENTATIONS = ("kernel", "torch")
_CHOSEN: dict[str, str] = {}


def implementation() -> str:
    """The scoring's implementation on CPU float32 tensors in this process: ``"kernel"`` (the
    C++ loop of :mod:`osil.nn.scoring_kernel`) or ``"torch"`` (whole-tensor torch ops). Chosen
    once per process from ``$OSIL_SCORING``: unset, the kernel where it can be built here, else
    the torch ops with a warning saying why; ``kernel``, the kernel or an error; ``torch``, the
    torch ops. Part of the stacking run key. The choice is written back to ``$OSIL_SCORING``,
    so that worker processes compute with the same implementation as the key says, or refuse."""
    impl = _CHOSEN.get("impl")
    if impl is None:
        want = os.environ.get("OSIL_SCORING", "").strip()
        if want and want not in IMPLEMENTATIONS:
            raise ValueError(f"OSIL_SCORING={want!r}: choose one of {IMPLEMENTATIONS}, or unset "
                             "it for the kernel where it can be built")
        impl = "torch" if want == "torch" else "kernel"
        if impl == "kernel":
            try:
                scoring_kernel.load()
            except scoring_kernel.KernelUnavailable as e:
                if want == "kernel":
                    raise scoring_kernel.KernelUnavailable(
                        f"OSIL_SCORING=kernel, but the attention's C++ scoring kernel is "
                        f"unavailable: {e}") from None
                impl = "torch"
                warnings.warn(
                    f"osil: the attention's C++ scoring kernel is unavailable ({e}); using torch "
                    "ops instead: slower training and acting, and results keyed apart from the "
                    "kernel's (cached and shipped policies trained with it are not reused). Set "
                    "OSIL_SCORING=torch to choose this without the warning.", stacklevel=2)
        _CHOSEN["impl"] = os.environ["OSIL_SCORING"] = impl
    return impl


def _stride_1(x: Tensor) -> Tensor:
    """``x``, or a copy whose last stride is 1 (what the kernel reads)."""
    return x if x.stride(-1) == 1 else x.clone(memory_format=torch.contiguous_format)


def _kernel_backward(ctx, q: Tensor, c: Tensor, v: Tensor, dlogits: Tensor):
    """The gradients of ``q``, ``c`` and ``v`` (those asked for) from ``dlogits (..., H)``."""
    shape = ctx.shape
    gq = torch.zeros_like(q, memory_format=torch.contiguous_format)
    gc = torch.zeros_like(c, memory_format=torch.contiguous_format)
    gv = scoring_kernel.load().backward(q.expand(shape), c.expand(shape), v, dlogits,
                                        gq.expand(shape), gc.expand(shape))
    return tuple(g if need else None for g, need in zip((gq, gc, gv), ctx.needs_input_grad[:3]))


class _KernelLogits(torch.autograd.Function):
    """``tanh(q + c) @ v.T`` by the C++ kernel; ``q`` and ``c`` are read through their expanded
    views (no copies), the gradients accumulated into buffers of their own shapes."""

    @staticmethod
    def forward(ctx, q: Tensor, c: Tensor, v: Tensor) -> Tensor:
        shape = torch.broadcast_shapes(q.shape, c.shape)  # (..., D)
        q, c, v = _stride_1(q), _stride_1(c), v.contiguous()
        ctx.save_for_backward(q, c, v)
        ctx.shape = shape
        out = scoring_kernel.load().forward(q.expand(shape), c.expand(shape), v)  # (R, H)
        return out.view(*shape[:-1], v.shape[0])  # (..., H)

    @staticmethod
    def backward(ctx, grad: Tensor):
        q, c, v = ctx.saved_tensors
        return _kernel_backward(ctx, q, c, v, grad)


class _KernelAttentionWeights(torch.autograd.Function):
    """The masked softmax over ``N`` of ``tanh(q + c) @ v.T`` by the C++ kernel (see
    :func:`attention_weights`): the logits never leave it; backward, the softmax's gradient
    (three small ops over the weights) feeds the scoring's."""

    @staticmethod
    def forward(ctx, q: Tensor, c: Tensor, v: Tensor, mask: Tensor) -> Tensor:
        shape = torch.broadcast_shapes(q.shape, c.shape)  # (..., N, D)
        q, c, v = _stride_1(q), _stride_1(c), v.contiguous()
        w = scoring_kernel.load().softmax_forward(q.expand(shape), c.expand(shape), v,
                                                  mask.expand(shape[:-1]))  # (R, H, N)
        w = w.view(*shape[:-2], v.shape[0], shape[-2])  # (..., H, N)
        ctx.save_for_backward(q, c, v, w, mask)
        ctx.shape = shape
        return w

    @staticmethod
    def backward(ctx, grad: Tensor):
        q, c, v, w, mask = ctx.saved_tensors
        shape = ctx.shape
        gw = grad * w  # (..., H, N), then w (g - <g, w>) as the short-axis softmax's backward
        dl = gw.sub_(w * gw.sum(-1, keepdim=True))  # d/d logits
        # a masked logit gets no gradient (w = 0 already, except in a row with none real)
        dl.masked_fill_(~mask.expand(shape[:-1]).unsqueeze(-2), 0.0)
        return (*_kernel_backward(ctx, q, c, v, dl.transpose(-1, -2)), None)


# A masked element's logit in the composition: its exp underflows to exactly 0
_MASKED_LOGIT = -1e9
# The kernel's softmax keeps a row's logits on its stack: axes up to this long
_KERNEL_SOFTMAX_MAX = 64


def attention_weights(q: Tensor, c: Tensor, v: Tensor, mask: Tensor | None,
                      fused: bool = True) -> Tensor:
    """The soft attention's weights ``softmax_N(tanh(q + c) @ v.T)``: ``q`` and ``c``
    broadcastable to ``(..., N, D)``, ``v (H, D)``, ``mask`` (bool, True = real) broadcastable to
    ``(..., N)`` or None -> ``(..., H, N)``; a masked element weighs 0, a row with none real
    1/N each.

    On CPU float32 tensors the C++ kernel computes the logits and the softmax in one pass (the
    logits are never stored); elsewhere, and with ``fused=False`` (the reference: plain torch
    ops), :func:`additive_logits`, a fill of the masked logits and a softmax.
    """
    shape_n = max(q.shape[-2] if q.dim() >= 2 else 1, c.shape[-2] if c.dim() >= 2 else 1)
    if fused and shape_n <= _KERNEL_SOFTMAX_MAX and _kernel_applies(q, c, v):
        if mask is None:
            mask = torch.ones(1, dtype=torch.bool, device=q.device)
        mask = mask if mask.dtype == torch.bool else mask.bool()
        if torch.is_grad_enabled() and (q.requires_grad or c.requires_grad or v.requires_grad):
            return _KernelAttentionWeights.apply(q, c, v, mask)
        shape = torch.broadcast_shapes(q.shape, c.shape)  # (..., N, D)
        w = scoring_kernel.load().softmax_forward(
            _stride_1(q).expand(shape), _stride_1(c).expand(shape), v.contiguous(),
            mask.expand(shape[:-1]))  # (R, H, N)
        return w.view(*shape[:-2], v.shape[0], shape[-2])  # (..., H, N)
    logits = additive_logits(q, c, v, fused=fused).transpose(-1, -2)  # (..., H, N)
    if mask is not None:
        logits = logits.masked_fill(~mask.unsqueeze(-2), _MASKED_LOGIT)
    return softmax_last(logits) if fused else torch.softmax(logits, -1)  # (..., H, N)


def _kernel_applies(q: Tensor, c: Tensor, v: Tensor) -> bool:
    return (q.device.type == "cpu" and q.dtype == torch.float32 and c.dtype == torch.float32
            and v.dtype == torch.float32 and c.device.type == "cpu" and v.dim() == 2
            and q.dim() >= 1 and c.dim() >= 1 and q.shape[-1] == c.shape[-1] == v.shape[1]
            and v.shape[0] <= 8 and v.shape[1] <= 256 and implementation() == "kernel")


def additive_logits(q: Tensor, c: Tensor, v: Tensor, fused: bool = True) -> Tensor:
    """Attention logits ``tanh(q + c) @ v.T``: ``q`` and ``c`` broadcastable to ``(..., D)``,
    ``v (H, D)`` one scoring vector per head -> ``(..., H)``.

    On CPU float32 tensors the C++ kernel (see :func:`implementation`); elsewhere (a GPU,
    float64, ``$OSIL_SCORING=torch``) the whole-tensor form. ``fused=False``: the reference,
    ``torch.tanh(q + c) @ v.t()`` under plain autograd (also what the whole-tensor form runs
    below ``_FUSED_MIN_ELEMENTS``, where per-op overhead dominates).
    """
    if not fused:
        return torch.tanh(q + c) @ v.t()  # (..., H)
    grad = torch.is_grad_enabled() and (q.requires_grad or c.requires_grad or v.requires_grad)
    if _kernel_applies(q, c, v):
        if grad:
            return _KernelLogits.apply(q, c, v)
        shape = torch.broadcast_shapes(q.shape, c.shape)  # (..., D)
        out = scoring_kernel.load().forward(_stride_1(q).expand(shape),
                                            _stride_1(c).expand(shape), v.contiguous())
        return out.view(*shape[:-1], v.shape[0])  # (..., H)
    if _broadcast_numel(q, c) < _FUSED_MIN_ELEMENTS:
        return torch.tanh(q + c) @ v.t()  # (..., H)
    if grad:
        return _AdditiveLogits.apply(q, c, v)
    return _logits(_sigmoid_of_sum(q, c, scratch=True), v)  # nothing to differentiate


__all__ = ["IMPLEMENTATIONS", "additive_logits", "attention_weights", "fast_tanh",
           "implementation", "softmax_last"]
