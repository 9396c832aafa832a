"""Soft attention of section 4.1 (Bahdanau-style additive attention), shared by every model.

Given a query ``q``, contexts ``c_j`` and memories ``m_j`` the paper defines

    w_i = v^T tanh(q + c_i),      output = sum_i m_i * softmax(w)_i

With several query heads there are as many outputs as queries. Here each head has its own ``v``
(shape ``(H, D)``); the caller computes queries and contexts with its own (shared, per-element)
layers, which is what makes the attention work for any number of elements and permutation
equivariant: nothing in it depends on an element's position in the list.

Padding: ``mask`` is ``True`` for real elements. Padded elements get weight exactly 0, so a batch
padded to more elements gives the same outputs as the unpadded one.
"""

from __future__ import annotations

import torch
from torch import nn

_NEG_INF = -1e9  # masked logits; finite so that a fully masked row gives NaN-free uniform weights


def soft_attention(
    query: torch.Tensor,
    context: torch.Tensor,
    memory: torch.Tensor,
    v: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Additive soft attention with ``H`` heads.

    Args:
        query: ``(..., H, D)`` one query per head.
        context: ``(..., N, D)`` one context per element.
        memory: ``(..., N, M)`` what is read out of each element.
        v: ``(H, D)`` the learned scoring vector of each head.
        mask: ``(..., N)`` bool, ``True`` where the element is real; ``None`` for no padding.

    Returns:
        ``(output, weights)``: output ``(..., H, M)`` and weights ``(..., H, N)`` (rows sum to 1).
    """
    # (..., H, 1, D) + (..., 1, N, D) -> (..., H, N, D)
    hidden = torch.tanh(query.unsqueeze(-2) + context.unsqueeze(-3))
    logits = (hidden * v.unsqueeze(-2)).sum(-1)  # (..., H, N)
    if mask is not None:
        logits = logits.masked_fill(~mask.unsqueeze(-2), _NEG_INF)
    weights = torch.softmax(logits, dim=-1)  # (..., H, N)
    output = weights @ memory  # (..., H, N) @ (..., N, M) -> (..., H, M)
    return output, weights


class SoftAttention(nn.Module):
    """Holds the per-head scoring vectors ``v`` and applies :func:`soft_attention`.

    ``last_weights`` keeps the weights of the latest forward pass (detached) for visualisation.
    """

    def __init__(self, dim: int, heads: int = 1):
        super().__init__()
        self.dim = dim
        self.heads = heads
        self.v = nn.Parameter(torch.randn(heads, dim) / dim**0.5)
        self.last_weights: torch.Tensor | None = None

    def forward(self, query, context, memory, mask=None):
        if query.shape[-2] != self.heads:
            raise ValueError(
                f"query has {query.shape[-2]} heads on axis -2 but this attention was built with "
                f"heads={self.heads}; shape the query as (..., {self.heads}, {self.dim})"
            )
        out, weights = soft_attention(query, context, memory, self.v, mask)
        self.last_weights = weights.detach()
        return out, weights
