"""The fused additive-attention scoring (osil/nn/scoring.py) against the plain torch
composition it replaces: values, gradients, the small-input path and its scratch memory; the
softmax over short axes against torch's."""

from __future__ import annotations

import pytest
import torch

from osil.nn import scoring
from osil.nn.scoring import additive_logits, fast_tanh, softmax_last

# (q shape, c shape): the neighbourhood attention (every block i against every block j), the
# temporal attention over observations grouped per demonstration, a plain same-shape pair
SHAPES = [((3, 5, 4, 1, 8), (3, 5, 1, 4, 8)), ((3, 2, 1, 4, 8), (3, 1, 9, 4, 8)),
          ((6, 7, 8), (6, 7, 8))]


def _inputs(qs, cs, seed=0, H=2):
    g = torch.Generator().manual_seed(seed)
    q = (torch.randn(qs, generator=g) * 1.5).requires_grad_()
    c = (torch.randn(cs, generator=g) * 1.5).requires_grad_()
    v = torch.randn(H, qs[-1], generator=g).requires_grad_()
    return q, c, v


@pytest.fixture(autouse=True)
def _fused_everywhere(monkeypatch):
    monkeypatch.setattr(scoring, "_FUSED_MIN_ELEMENTS", 0)  # test inputs are small


@pytest.mark.parametrize("qs,cs", SHAPES)
@pytest.mark.parametrize("H", [1, 2, 3])
def test_fused_scoring_equals_the_reference_values_and_gradients(qs, cs, H):
    q, c, v = _inputs(qs, cs, H=H)
    grad = torch.randn(torch.broadcast_shapes(qs, cs)[:-1] + (H,),
                       generator=torch.Generator().manual_seed(1))
    got = additive_logits(q, c, v)
    want = additive_logits(q, c, v, fused=False)
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=0, atol=2e-6)
    g_got = torch.autograd.grad(got, (q, c, v), grad)
    g_want = torch.autograd.grad(want, (q, c, v), grad)
    for a, b in zip(g_got, g_want, strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_fused_scoring_without_autograd_equals_the_reference():
    q, c, v = _inputs(*SHAPES[0])
    with torch.no_grad():
        got = additive_logits(q, c, v)
        want = additive_logits(q, c, v, fused=False)
    torch.testing.assert_close(got, want, rtol=0, atol=2e-6)


def test_scratch_memory_never_aliases_a_returned_gradient_or_logit():
    """Values computed in scratch memory die inside their call: two calls in a row keep their
    own outputs, and an input of the full shape (whose gradient would be a view) gets its own
    memory."""
    q1, c1, v = _inputs(*SHAPES[0], seed=2)
    q2, c2, _ = _inputs(*SHAPES[0], seed=3)
    with torch.no_grad():
        a = additive_logits(q1, c1, v)
        a_copy = a.clone()
        additive_logits(q2, c2, v)
    torch.testing.assert_close(a, a_copy, rtol=0, atol=0)
    q, c, v = _inputs(*SHAPES[2], seed=4)  # same shapes: gq and gc are the whole gradient
    grad = torch.randn(6, 7, 2)
    gq, gc, _ = torch.autograd.grad(additive_logits(q, c, v), (q, c, v), grad)
    gq_copy = gq.clone()
    q3, c3, _ = _inputs(*SHAPES[0], seed=5)
    torch.autograd.grad(additive_logits(q3, c3, v).sum(), (q3, c3))
    torch.testing.assert_close(gq, gq_copy, rtol=0, atol=0)
    torch.testing.assert_close(gq, gc, rtol=0, atol=0)  # d/dq = d/dc for q + c


def test_small_inputs_take_the_plain_path(monkeypatch):
    monkeypatch.setattr(scoring, "_FUSED_MIN_ELEMENTS", 10**9)
    q, c, v = _inputs(*SHAPES[0])
    out = additive_logits(q, c, v)
    assert out.grad_fn is not None and "AdditiveLogits" not in type(out.grad_fn).__name__
    monkeypatch.setattr(scoring, "_FUSED_MIN_ELEMENTS", 0)
    assert "AdditiveLogits" in type(additive_logits(q, c, v).grad_fn).__name__


def test_fast_tanh_is_tanh_to_float32_rounding():
    x = torch.linspace(-12, 12, 100_001)
    err = (fast_tanh(x).double() - torch.tanh(x.double())).abs()
    assert float(err.max()) < 3e-7
    assert float(fast_tanh(torch.tensor([0.0]))) == 0.0


@pytest.mark.parametrize("n", [1, 2, 7, 9, 15])
def test_the_short_axis_softmax_equals_torchs_values_and_gradients(n):
    """Masked logits (-1e9, as the attentions write them) included, and a row with every
    element masked (uniform weights, as torch gives)."""
    g = torch.Generator().manual_seed(n)
    x = torch.randn(4, 3, 2, n, generator=g) * 4.0
    x[0, 0, :, n // 2] = -1e9
    x[1, 2, 1, :] = -1e9
    x.requires_grad_()
    grad = torch.randn(x.shape, generator=g)
    got, want = softmax_last(x), torch.softmax(x, -1)
    assert "ShortSoftmax" in type(got.grad_fn).__name__
    torch.testing.assert_close(got, want, rtol=0, atol=3e-7)
    g_got, = torch.autograd.grad(got, x, grad)
    g_want, = torch.autograd.grad(want, x, grad)
    torch.testing.assert_close(g_got, g_want, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        torch.testing.assert_close(softmax_last(x), want, rtol=0, atol=3e-7)


def test_a_long_axis_takes_torchs_softmax():
    x = torch.randn(3, scoring._SHORT_SOFTMAX_MAX + 1, requires_grad=True)
    assert "SoftmaxBackward" in type(softmax_last(x).grad_fn).__name__
