"""The additive-attention scoring (osil/nn/scoring.py) against the plain torch composition it
replaces, in both implementations (the C++ kernel of osil/nn/scoring_kernel.py and the
whole-tensor torch ops): values, gradients, strided and broadcast inputs, the distance from
float64, the small-input path and its scratch memory; how the implementation is chosen; the
softmax over short axes against torch's."""

from __future__ import annotations

import os
import shutil

import pytest
import torch

from osil.nn import scoring, scoring_kernel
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


def _need_compiler() -> None:
    """Skip where no C++ compiler exists (the kernel cannot be built); where one does, the
    kernel must build."""
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        pytest.skip(f"no C++ compiler ({compiler!r}) to build the scoring kernel")


def _use(monkeypatch, impl: str) -> None:
    """Run the scoring's ``impl`` in this test."""
    if impl == "kernel":
        _need_compiler()
        scoring_kernel.load()
    monkeypatch.setitem(scoring._CHOSEN, "impl", impl)


@pytest.fixture(params=scoring.IMPLEMENTATIONS)
def impl(request, monkeypatch):
    _use(monkeypatch, request.param)
    return request.param


def _grad_type(out) -> str:
    return type(out.grad_fn).__name__


@pytest.mark.parametrize("qs,cs", SHAPES)
@pytest.mark.parametrize("H", [1, 2, 3])
def test_fused_scoring_equals_the_reference_values_and_gradients(qs, cs, H, impl):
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


def test_fused_scoring_without_autograd_equals_the_reference(impl):
    q, c, v = _inputs(*SHAPES[0])
    with torch.no_grad():
        got = additive_logits(q, c, v)
        want = additive_logits(q, c, v, fused=False)
    torch.testing.assert_close(got, want, rtol=0, atol=2e-6)


def test_scratch_memory_never_aliases_a_returned_gradient_or_logit(impl):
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
    _use(monkeypatch, "torch")
    monkeypatch.setattr(scoring, "_FUSED_MIN_ELEMENTS", 10**9)
    q, c, v = _inputs(*SHAPES[0])
    out = additive_logits(q, c, v)
    assert out.grad_fn is not None and "AdditiveLogits" not in type(out.grad_fn).__name__
    monkeypatch.setattr(scoring, "_FUSED_MIN_ELEMENTS", 0)
    assert "AdditiveLogits" in type(additive_logits(q, c, v).grad_fn).__name__


# D = 16, 32, 64 with H = 2 are the kernel's compiled-in sizes (the ci, small and paper
# networks); 24 and H = 1 / 3 take its run-time loop
@pytest.mark.parametrize("D,H", [(16, 2), (32, 2), (64, 2), (24, 3), (32, 1)])
def test_the_kernel_equals_the_reference_at_its_compiled_and_generic_sizes(D, H, monkeypatch):
    _use(monkeypatch, "kernel")
    q, c, v = _inputs((2, 3, 5, 1, D), (2, 3, 1, 4, D), seed=D + H, H=H)
    grad = torch.randn(2, 3, 5, 4, H, generator=torch.Generator().manual_seed(7))
    got = additive_logits(q, c, v)
    assert _grad_type(got) == "_KernelLogitsBackward"
    want = additive_logits(q, c, v, fused=False)
    torch.testing.assert_close(got, want, rtol=0, atol=2e-6)
    for a, b in zip(torch.autograd.grad(got, (q, c, v), grad),
                    torch.autograd.grad(want, (q, c, v), grad), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_the_kernel_reads_strided_and_expanded_inputs_and_their_gradients(monkeypatch):
    """A query shared by the heads (an expanded view, stride 0), a context read through a
    transpose, a query whose last stride is not 1, and only some inputs needing gradients."""
    _use(monkeypatch, "kernel")
    g = torch.Generator().manual_seed(3)
    base = torch.randn(4, 6, 8, generator=g, requires_grad=True)  # (B, N, D)
    ctx_t = torch.randn(4, 8, 6, generator=g, requires_grad=True)  # (B, D, N)
    wide = torch.randn(4, 6, 16, generator=g, requires_grad=True)
    v = torch.randn(2, 8, generator=g, requires_grad=True)
    cases = {
        "expanded": lambda: (base.unsqueeze(-2).expand(4, 6, 3, 8)[:, :, :, None],
                             ctx_t.transpose(1, 2)[:, None, None]),  # (B,N,3,1,D), (B,1,1,N,D)
        "last stride 2": lambda: (wide[..., ::2].unsqueeze(2), ctx_t.transpose(1, 2)[:, None]),
    }
    grad_of = {"expanded": (base, ctx_t, v), "last stride 2": (wide, ctx_t, v)}
    for name, make in cases.items():
        q, c = make()
        got, want = additive_logits(q, c, v), additive_logits(q, c, v, fused=False)
        torch.testing.assert_close(got, want, rtol=0, atol=2e-6, msg=name)
        up = torch.randn(got.shape, generator=g)
        for a, b in zip(torch.autograd.grad(got, grad_of[name], up),
                        torch.autograd.grad(want, grad_of[name], up), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5, msg=name)
    q, c, v2 = _inputs(*SHAPES[1], seed=9)
    c = c.detach()  # no gradient asked for the context
    out = additive_logits(q, c, v2)
    gq, gv = torch.autograd.grad(out, (q, v2), torch.ones_like(out))
    wq, wv = torch.autograd.grad(additive_logits(q, c, v2, fused=False), (q, v2),
                                 torch.ones_like(out))
    torch.testing.assert_close(gq, wq, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gv, wv, rtol=1e-5, atol=1e-5)


def test_both_implementations_lie_within_float32s_distance_from_float64(monkeypatch):
    """At the small network's own shape (a neighbourhood attention of 9 blocks, D = 32): each
    implementation's values and gradients within 4e-7 of float64 (relative to the largest),
    the gradient of v (a sum over every row) within 2e-5."""
    g = torch.Generator().manual_seed(0)
    q64 = (torch.randn(4, 20, 9, 1, 32, generator=g, dtype=torch.float64) * 2).requires_grad_()
    c64 = (torch.randn(4, 20, 1, 9, 32, generator=g, dtype=torch.float64) * 2).requires_grad_()
    v64 = torch.randn(2, 32, generator=g, dtype=torch.float64, requires_grad=True)
    ref = torch.tanh(q64 + c64) @ v64.t()
    up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    want = (ref, *torch.autograd.grad(ref, (q64, c64, v64), up))
    for impl in scoring.IMPLEMENTATIONS:
        _use(monkeypatch, impl)
        q, c, v = (x.detach().float().requires_grad_() for x in (q64, c64, v64))
        out = additive_logits(q, c, v)
        got = (out, *torch.autograd.grad(out, (q, c, v), up.float()))
        errs = [float((a.detach().double() - b.detach()).abs().max() / b.abs().max())
                for a, b in zip(got, want)]
        assert max(errs[:3]) < 4e-7 and errs[3] < 2e-5, (impl, errs)


def _masked_softmax_reference(q, c, v, mask):
    logits = additive_logits(q, c, v, fused=False).transpose(-1, -2)  # (..., H, N)
    if mask is not None:
        logits = logits.masked_fill(~mask.unsqueeze(-2), -1e9)
    return torch.softmax(logits, -1)


# the neighbourhood attention (every block against the blocks of its step, a block mask per
# row), the spatial attention's shape without a query axis, a long axis (kernel past 64: the
# composition), compiled (D = 32, H = 2) and run-time sizes
@pytest.mark.parametrize("qs,cs,ms,H", [
    ((3, 5, 4, 1, 32), (3, 5, 1, 4, 32), (3, 1, 1, 4), 2),
    ((3, 4, 1, 24), (3, 1, 6, 24), (3, 1, 6), 3),
    ((2, 3, 1, 16), (2, 1, 70, 16), (2, 1, 70), 2),
])
def test_the_attention_weights_equal_the_masked_softmax_of_the_logits(qs, cs, ms, H, impl):
    """Values and gradients of ``attention_weights`` against the reference composition (fill
    the masked logits, softmax), with a row whose every element is masked (uniform weights, as
    torch's softmax gives) and without a mask."""
    q, c, v = _inputs(qs, cs, seed=len(qs) * 10 + H, H=H)
    g = torch.Generator().manual_seed(5)
    mask = torch.rand(ms, generator=g) > 0.3
    mask.view(ms[0], -1)[0] = False  # one row masked everywhere
    for m in (mask, None):
        got = scoring.attention_weights(q, c, v, m)
        if impl == "kernel" and cs[-2] <= 64:
            assert _grad_type(got) == "_KernelAttentionWeightsBackward"
        want = _masked_softmax_reference(q, c, v, m)
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
        up = torch.randn(got.shape, generator=g)
        for a, b in zip(torch.autograd.grad(got, (q, c, v), up),
                        torch.autograd.grad(want, (q, c, v), up), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        with torch.no_grad():
            torch.testing.assert_close(scoring.attention_weights(q, c, v, m), want.detach(),
                                       rtol=0, atol=1e-6)
    if mask is not None:  # masked elements weigh exactly 0; the all-masked row 1/N
        w = scoring.attention_weights(q, c, v, mask).detach()
        n = w.shape[-1]
        masked = ~mask.unsqueeze(-2).expand(w.shape)
        real_rows = mask.any(-1, keepdim=True).unsqueeze(-2).expand(w.shape)
        assert float(w[masked & real_rows].abs().max()) == 0.0
        torch.testing.assert_close(w[~real_rows], torch.full_like(w[~real_rows], 1 / n))


def test_the_implementation_follows_osil_scoring_and_falls_back_with_a_warning(monkeypatch):
    """Unset: the kernel where it builds, else the torch ops with a warning; ``kernel``: the
    kernel or an error; ``torch``; anything else refused. The choice is written back to the
    environment, which worker processes inherit."""
    monkeypatch.delitem(scoring._CHOSEN, "impl", raising=False)
    monkeypatch.setenv("OSIL_SCORING", "torch")
    assert scoring.implementation() == "torch"
    q, c, v = _inputs(*SHAPES[0])
    assert "AdditiveLogits" in _grad_type(additive_logits(q, c, v))
    monkeypatch.delitem(scoring._CHOSEN, "impl")
    monkeypatch.setenv("OSIL_SCORING", "cuda")
    with pytest.raises(ValueError, match="OSIL_SCORING='cuda'"):
        scoring.implementation()
    monkeypatch.delenv("OSIL_SCORING")
    _need_compiler()
    assert scoring.implementation() == "kernel"
    assert os.environ["OSIL_SCORING"] == "kernel"

    def unavailable():
        raise scoring_kernel.KernelUnavailable("no C++ compiler ('c++') on the PATH")

    monkeypatch.setattr(scoring_kernel, "load", unavailable)
    monkeypatch.delitem(scoring._CHOSEN, "impl")
    with pytest.raises(scoring_kernel.KernelUnavailable, match="OSIL_SCORING=kernel, but"):
        scoring.implementation()  # asked for explicitly, as workers inherit it
    monkeypatch.delenv("OSIL_SCORING")
    with pytest.warns(UserWarning, match="kernel is unavailable .no C.. compiler"):
        assert scoring.implementation() == "torch"
    assert os.environ["OSIL_SCORING"] == "torch"
    assert "AdditiveLogits" in _grad_type(additive_logits(q, c, v))


def test_a_missing_compiler_is_reported_with_what_to_install(monkeypatch):
    saved = dict(scoring_kernel._STATE)
    try:
        scoring_kernel._reset()
        monkeypatch.setenv("CXX", "osil-no-such-compiler")
        with pytest.raises(scoring_kernel.KernelUnavailable, match="install one"):
            scoring_kernel.load()
        with pytest.raises(scoring_kernel.KernelUnavailable):  # kept for the process
            scoring_kernel.load()
    finally:
        scoring_kernel._reset()
        scoring_kernel._STATE.update(saved)


def test_the_build_is_named_by_its_source_and_cpu(monkeypatch):
    """Another source or another CPU (-march=native) builds anew instead of loading a stale
    library from a cache folder."""
    tag = scoring_kernel.tag()
    monkeypatch.setattr(scoring_kernel, "SOURCE", scoring_kernel.SOURCE + "\n")
    assert scoring_kernel.tag() != tag
    monkeypatch.undo()
    monkeypatch.setattr(scoring_kernel, "_cpu_signature", lambda: "x86_64 avx2 only")
    assert scoring_kernel.tag() != tag


def test_the_run_key_holds_the_implementation(monkeypatch):
    from osil.config import load_config
    from osil.stacking.learning.runs import run_key

    cfg = load_config("stacking", "ci")
    keys = {}
    for impl in scoring.IMPLEMENTATIONS:
        monkeypatch.setitem(scoring._CHOSEN, "impl", impl)
        keys[impl] = run_key(cfg)
        assert keys[impl]["scoring"] == impl
    assert keys["kernel"] != keys["torch"]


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
