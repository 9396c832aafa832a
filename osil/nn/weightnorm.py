"""Weight normalisation with data-dependent initialisation (Salimans & Kingma, 2016).

Appendix B.1 of the paper: "We use weight normalization with data-dependent initialization for all
dense and convolution operations." Each layer's weight is reparameterised per output unit as

    w = g * v / ||v||

and :func:`data_dependent_init` runs one forward pass on example data in which every layer, when
first reached, sets ``g = init_scale / std(t)`` and ``b = -mean(t) * g`` where ``t = x @ (v/||v||)``
is its pre-activation; its output (which the next layer sees) then has zero mean and unit variance
per output unit over the example batch. Layers are initialised in call order, so each one is
normalised on the statistics of the already initialised layers before it.

Masking: every ``forward`` takes an optional bool ``mask`` (``True`` = real position). Masked
positions are left out of the init statistics. :class:`WNConv1d` also zeroes its input at masked
time steps, so padded steps behave exactly like the zero padding beyond the sequence end.

Without :func:`data_dependent_init` a layer starts as the matching ``torch.nn`` layer (same default
init, ``g = ||v||``).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

_MIN_STD = 1e-6  # units whose init pre-activation is (numerically) constant keep their gain


class _WeightNorm(nn.Module):
    """Shared parameters ``v``, ``g``, ``bias`` and the init-mode statistics."""

    _norm_dims: tuple[int, ...]  # the dims of ``v`` that ||v|| is taken over

    def _setup(self, v: torch.Tensor, bias: torch.Tensor | None, init_scale: float) -> None:
        self.v = nn.Parameter(v)  # (out, ...)
        self.g = nn.Parameter(v.detach().flatten(1).norm(dim=1))  # (out,)
        self.bias = nn.Parameter(bias) if bias is not None else None  # (out,)
        self.init_scale = init_scale
        self.ddi_pending = False  # set by data_dependent_init

    def direction(self) -> torch.Tensor:
        """``v / ||v||`` per output unit, same shape as ``v``."""
        norm = self.v.flatten(1).norm(dim=1).clamp_min(1e-12)  # (out,)
        return self.v / norm.view(-1, *([1] * (self.v.dim() - 1)))

    def _compute_weight(self) -> torch.Tensor:
        # torch's fused weight-norm kernel (the one behind torch.nn.utils.weight_norm): one op
        # forward and backward instead of norm, divide and multiply (measured ~3-7x faster
        # per layer with its backward); same values as direction() * g
        return torch._weight_norm(self.v, self.g.view(-1, *([1] * (self.v.dim() - 1))), 0)

    @property
    def weight(self) -> torch.Tensor:
        if torch.is_grad_enabled() or self.ddi_pending:
            return self._compute_weight()
        # without autograd (acting, evaluation) reuse the weight while v and g are unchanged:
        # an in-place update (optimizer step, load_state_dict) bumps their version counters
        key = (self.v.data_ptr(), self.v._version, self.g.data_ptr(), self.g._version)
        cached = self.__dict__.get("_weight_cache")
        if cached is None or cached[0] != key:
            cached = self.__dict__["_weight_cache"] = (key, self._compute_weight())
        return cached[1]

    @torch.no_grad()
    def _init_from(self, t: torch.Tensor, valid: torch.Tensor | None) -> None:
        """Set ``g`` and ``bias`` from pre-activations ``t`` (rows, out) of the valid rows."""
        if valid is not None:
            t = t[valid]  # (rows_valid, out)
        if t.shape[0] == 0:
            raise ValueError("data-dependent init got no valid (unmasked) positions")
        mean = t.mean(0)  # (out,)
        std = t.var(0, unbiased=False).sqrt()  # (out,)
        ok = std > _MIN_STD
        g = torch.where(ok, self.init_scale / std.clamp_min(_MIN_STD), self.g)  # (out,)
        self.g.copy_(g)
        if self.bias is not None:
            self.bias.copy_(-mean * g)
        self.ddi_pending = False


class WNLinear(_WeightNorm):
    """Weight-normalised dense layer on the last axis: ``(..., in) -> (..., out)``.

    ``forward(x, mask=None)``: ``mask`` is bool, broadcastable to ``x.shape[:-1]``; it only matters
    in init mode (masked rows are left out of the statistics).
    """

    def __init__(
        self, in_features: int, out_features: int, bias: bool = True, init_scale: float = 1.0
    ):
        super().__init__()
        ref = nn.Linear(in_features, out_features, bias=bias)  # torch default init
        self.in_features, self.out_features = in_features, out_features
        self._setup(
            ref.weight.detach().clone(), ref.bias.detach().clone() if bias else None, init_scale
        )

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        if self.ddi_pending:
            t = F.linear(x, self.direction()).reshape(-1, self.out_features)  # (rows, out)
            valid = None
            if mask is not None:
                valid = mask.expand(x.shape[:-1]).reshape(-1)  # (rows,)
            self._init_from(t, valid)
        return F.linear(x, self.weight, self.bias)  # (..., out)

    def extra_repr(self) -> str:
        return f"{self.in_features}, {self.out_features}, bias={self.bias is not None}"


class WNConv1d(_WeightNorm):
    """Weight-normalised 1-D convolution ``(B, C_in, L) -> (B, C_out, L)`` (length preserved).

    Args:
        padding: ``"causal"`` (output ``t`` sees inputs ``t - (k-1)·dilation .. t``) or ``"same"``
            (``(k-1)·dilation`` zeros split as PyTorch's ``padding="same"``: ``total // 2`` on the
            left, the rest on the right; for kernel 2 this looks ``dilation - dilation//2`` ahead).

    ``forward(x, mask=None)``: ``mask (B, L)`` bool, real time steps; the input is zeroed at masked
    steps and the init statistics use only the outputs at real steps.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        dilation: int = 1,
        padding: str = "causal",
        bias: bool = True,
        init_scale: float = 1.0,
    ):
        super().__init__()
        if padding not in ("causal", "same"):
            raise ValueError(f"padding must be 'causal' or 'same', got {padding!r}")
        ref = nn.Conv1d(in_channels, out_channels, kernel_size, dilation=dilation, bias=bias)
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.dilation, self.padding = kernel_size, dilation, padding
        total = (kernel_size - 1) * dilation
        self._pad = (total, 0) if padding == "causal" else (total // 2, total - total // 2)
        self._setup(
            ref.weight.detach().clone(), ref.bias.detach().clone() if bias else None, init_scale
        )

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor | None = None, time_axis: int | None = None
    ) -> torch.Tensor:
        if time_axis is not None:
            return self._forward_channels_last(x, mask, time_axis)
        if mask is not None:
            x = x * mask.unsqueeze(1).to(x.dtype)  # (B, C_in, L) padded steps -> 0
        x = F.pad(x, self._pad)  # (B, C_in, L + (k-1)·dilation)
        if self.ddi_pending:
            t = F.conv1d(x, self.direction(), dilation=self.dilation)  # (B, C_out, L)
            t = t.transpose(1, 2).reshape(-1, self.out_channels)  # (B·L, C_out)
            self._init_from(t, None if mask is None else mask.reshape(-1))
        return F.conv1d(x, self.weight, self.bias, dilation=self.dilation)  # (B, C_out, L)

    def _forward_channels_last(
        self, x: torch.Tensor, mask: torch.Tensor | None, axis: int
    ) -> torch.Tensor:
        """The same convolution on channels-last input ``(..., C_in)`` whose time axis is
        ``axis`` (e.g. ``(B, T, N, C)`` with ``axis=1``; ``mask`` shaped ``x.shape[:-1]``): one
        dense product for all taps, then each tap's output shifted along time (zeros past the
        ends, as the padding). Saves the transposes to ``(B, C, L)`` and back."""
        axis = axis % (x.dim() - 1)
        if mask is not None:
            x = x * mask.unsqueeze(-1).to(x.dtype)  # (..., C_in) padded steps -> 0
        if self.ddi_pending:
            t = self._taps(x, self.direction(), axis)  # (..., C_out)
            self._init_from(t.reshape(-1, self.out_channels),
                            None if mask is None else mask.reshape(-1))
        y = self._taps(x, self.weight, axis)  # (..., C_out)
        return y if self.bias is None else y + self.bias

    def tap_offsets(self) -> list[int]:
        """The time offset each tap reads: tap ``k`` of output step ``t`` reads input step
        ``t + tap_offsets()[k]``."""
        return [k * self.dilation - self._pad[0] for k in range(self.kernel_size)]

    def forward_packed(
        self, x: torch.Tensor, sources: Sequence[torch.Tensor | None]
    ) -> torch.Tensor:
        """The convolution on sequences whose real steps are packed along axis 0, one row per
        step: ``x (P, ..., C_in)`` -> ``(P, ..., C_out)``, the same values as the padded
        convolution at the real steps (a step past a sequence's ends, or a padded one, reads
        zero).

        ``sources[k]`` (one per tap, :meth:`tap_offsets` order): ``(P,)`` long, the row tap
        ``k`` of each output row reads, ``P`` where it reads zero; ``None`` where every row
        reads itself (offset 0). Not in init mode (its statistics need the padded layout).
        """
        if self.ddi_pending:
            raise RuntimeError("forward_packed does not do the data-dependent init; call "
                               "forward on the padded sequences for it")
        z = self._tap_products(x, self.weight)  # (P, ..., K, C_out)
        y = None
        for k, src in enumerate(sources):
            zk = z.select(-2, k)  # (P, ..., C_out)
            if src is not None:  # row P of the padded copy is the zero a far read gets
                zk = torch.cat([zk, zk.new_zeros(1, *zk.shape[1:])]).index_select(0, src)
            y = zk if y is None else y + zk
        return y if self.bias is None else y + self.bias

    def _tap_products(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """Every tap's product with ``x (..., C_in)`` in one: ``(..., K, C_out)``."""
        K, C_out = self.kernel_size, self.out_channels
        w = weight.permute(2, 0, 1).reshape(K * C_out, self.in_channels)  # (K*C_out, C_in)
        return F.linear(x, w).unflatten(-1, (K, C_out))  # (..., K, C_out)

    def _taps(self, x: torch.Tensor, weight: torch.Tensor, axis: int) -> torch.Tensor:
        L, C_out = x.shape[axis], self.out_channels
        z = self._tap_products(x, weight)  # (..., K, C_out)
        trailing = [0, 0] * (x.dim() - 1 - axis)  # F.pad spec for the axes after time
        y = None
        for k, off in enumerate(self.tap_offsets()):  # tap k reads input step t + off
            if abs(off) >= L:
                continue
            zk = z.select(-2, k)  # (..., C_out)
            if off > 0:
                zk = F.pad(zk.narrow(axis, off, L - off), [*trailing, 0, off])
            elif off < 0:
                zk = F.pad(zk.narrow(axis, 0, L + off), [*trailing, -off, 0])
            y = zk if y is None else y + zk
        return y if y is not None else z.new_zeros(*z.shape[:-2], C_out)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"dilation={self.dilation}, padding={self.padding!r}"
        )


def weightnorm_layers(model: nn.Module) -> list[tuple[str, _WeightNorm]]:
    """All weight-normalised layers of ``model`` as ``(name, module)``."""
    return [(n, m) for n, m in model.named_modules() if isinstance(m, _WeightNorm)]


def data_dependent_init(model: nn.Module, *example_inputs, **example_kwargs) -> nn.Module:
    """Data-dependent init of every :class:`WNLinear` / :class:`WNConv1d` in ``model``.

    Runs ``model(*example_inputs, **example_kwargs)`` once under ``torch.no_grad()`` (in the
    model's current train/eval mode); each layer initialises itself the first time it is called.
    Warns about layers the pass did not reach (they keep their previous ``g``/``bias``).
    Returns ``model``.
    """
    layers = weightnorm_layers(model)
    for _, m in layers:
        m.ddi_pending = True
    try:
        with torch.no_grad():
            model(*example_inputs, **example_kwargs)
    finally:
        missed = [n for n, m in layers if m.ddi_pending]
        for _, m in layers:
            m.ddi_pending = False
    if missed:
        warnings.warn(
            f"data_dependent_init: {len(missed)} layers not reached: {missed[:5]}", stacklevel=2
        )
    return model


__all__ = ["WNConv1d", "WNLinear", "data_dependent_init", "weightnorm_layers"]
