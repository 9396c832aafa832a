"""The attention scoring's two implementations side by side (one run, ratios).

    python benchmarks/scoring.py [--rounds 3] [--mixed-demos 3]

``osil.nn.scoring.additive_logits`` computes ``tanh(q + c) @ v.T`` on CPU float32 tensors with
the C++ kernel of ``osil.nn.scoring_kernel`` (one loop over the rows of the broadcast shape,
forward and backward, never storing that shape); where the kernel cannot be built, or with
``OSIL_SCORING=torch``, with whole-tensor torch ops (forward the broadcast add and a sigmoid over
the ``(..., D)`` shape, saved for the backward; backward the gradient's multiply-adds,
``sigmoid_backward`` and two reductions, each a pass over that shape). This script switches
between the two in one process. Prints, measured in this run:

* the values and gradients of each against the float64 composition (max relative error), on
  the network's shapes;
* every batch's training loss with the kernel and with the torch ops (relative difference);
* ms per call, forward + backward and forward alone, at three shapes of the ``small`` network
  (interleaved calls, medians);
* a ``small`` training step (mixed-length batches of scripted demonstrations through the real
  sampler, as ``stacking_policy.py`` makes them; 1 thread) with each and with the network's
  reference implementation, steps interleaved in this one process, medians (a finer
  interleaving than ``stacking_policy.py``'s process per variant, so the machine's swings move
  every variant alike), and the policy ms per environment step of the 10-copy ensemble at 16
  environments, calls interleaved.

On a shared CPU the numbers move with the other jobs' load: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))

def _use(impl: str) -> None:
    """Switch the scoring's implementation in this process (``osil.nn.scoring.implementation``
    is otherwise chosen once, from ``$OSIL_SCORING``)."""
    from osil.nn import scoring

    scoring._CHOSEN["impl"] = impl


def build() -> None:
    """Build or load the kernel now (not inside a timing), or exit with why it is missing."""
    from osil.nn import scoring_kernel

    tic = time.perf_counter()
    try:
        scoring_kernel.load()
    except scoring_kernel.KernelUnavailable as e:
        sys.exit(f"the scoring kernel is unavailable here: {e}")
    print(f"kernel built / loaded in {time.perf_counter() - tic:.1f} s ({scoring_kernel.tag()})")


def logits(impl: str):
    """``additive_logits`` under ``impl``."""
    from osil.nn.scoring import additive_logits

    def f(q, c, v):
        _use(impl)
        return additive_logits(q, c, v)

    return f


# the broadcast shapes of the small network's largest scorings (a long training batch's
# neighbourhood and temporal attentions; the 10-copy ensemble's temporal attention when acting)
_SHAPES = [((8, 97, 9, 1, 32), (8, 97, 1, 9, 32)), ((8, 8, 1, 9, 32), (8, 1, 97, 9, 32)),
           ((160, 1, 1, 6, 32), (160, 1, 26, 6, 32))]


_IMPLS = ("torch", "kernel")  # the first is the baseline of every ratio


def accuracy() -> None:
    g = torch.Generator().manual_seed(0)
    print("max relative error against float64 (values; gradients of q, c, v):")
    for qs, cs in _SHAPES[:2] + [((6, 32), (5, 6, 32))]:
        q64 = torch.randn(qs, generator=g, dtype=torch.float64, requires_grad=True)
        c64 = torch.randn(cs, generator=g, dtype=torch.float64, requires_grad=True)
        v64 = torch.randn(2, qs[-1], generator=g, dtype=torch.float64, requires_grad=True)
        ref = torch.tanh(q64 + c64) @ v64.t()
        up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
        want = [w.detach() for w in (ref, *torch.autograd.grad(ref, (q64, c64, v64), up))]
        for impl in _IMPLS:
            q, c, v = (x.detach().float().requires_grad_() for x in (q64, c64, v64))
            out = logits(impl)(q, c, v)
            got = [x.detach() for x in (out, *torch.autograd.grad(out, (q, c, v), up.float()))]
            errs = [float((a.double() - b).abs().max() / b.abs().max()) for a, b in zip(got, want)]
            print(f"  {str(qs):20s} + {str(cs):20s} {impl:6s} "
                  + " ".join(f"{e:.1e}" for e in errs))


def _median_ms(calls: list) -> list[float]:
    return [1e3 * float(np.median(c)) for c in calls]


def per_call(rounds: int) -> None:
    print("ms per call (median of interleaved calls): forward + backward, forward alone")
    g = torch.Generator().manual_seed(0)
    for qs, cs in _SHAPES:
        q = torch.randn(qs, generator=g, requires_grad=True)
        c = torch.randn(cs, generator=g, requires_grad=True)
        v = torch.randn(2, qs[-1], generator=g, requires_grad=True)
        up = torch.randn(*torch.broadcast_shapes(qs, cs)[:-1], 2, generator=g)
        both = {k: [] for k in _IMPLS}
        fwd = {k: [] for k in _IMPLS}
        for _ in range(10 * rounds):
            for k in _IMPLS:
                f = logits(k)
                tic = time.perf_counter()
                f(q, c, v).backward(up)
                both[k].append(time.perf_counter() - tic)
                with torch.no_grad():
                    tic = time.perf_counter()
                    f(q, c, v)
                    fwd[k].append(time.perf_counter() - tic)
        (bt, bk), (ft, fk) = _median_ms(list(both.values())), _median_ms(list(fwd.values()))
        print(f"  {str(qs):20s} + {str(cs):20s} torch ops {bt:.2f} / {ft:.2f}, kernel "
              f"{bk:.2f} / {fk:.2f}: {bt / bk:.2f}x / {ft / fk:.2f}x")


# the network's three implementations, steps interleaved in one process: the reference (plain
# torch composition), the default with the scoring in torch ops, the default (kernel)
_NETWORK = ("reference", "torch", "kernel")


def _network(name: str):
    """A context running the network as ``name``."""
    import contextlib

    from osil.stacking.learning.network import reference_implementation

    _use("torch" if name == "reference" else name)
    return reference_implementation() if name == "reference" else contextlib.nullcontext()


def in_the_network(demos: dict, rounds: int) -> None:
    from stacking_policy import _Workload

    from osil.stacking.learning.policy import loss_fn

    torch.set_num_threads(1)
    w = _Workload(demos, {}, 0)
    steps = {k: [] for k in _NETWORK}
    for k in _NETWORK:  # warm-up
        with _network(k):
            w.step("small", w.batches[0])
    for r in range(rounds):
        for batch in w.batches:
            for k in (_NETWORK if r % 2 == 0 else _NETWORK[::-1]):
                with _network(k):
                    tic = time.perf_counter()
                    w.step("small", batch)
                    steps[k].append(time.perf_counter() - tic)
    ms = dict(zip(_NETWORK, _median_ms([steps[k] for k in _NETWORK]), strict=True))
    print(f"small training step, mixed lengths, 1 thread, steps interleaved "
          f"({len(steps['kernel'])} each), median ms (samples/s, x the reference):")
    for k in _NETWORK:
        print(f"  {k:9s} {ms[k]:6.1f} ms ({w.samples / ms[k] * 1e3:4.0f} samples/s, "
              f"{ms['reference'] / ms[k]:.2f}x)")
    print(f"  the kernel against the torch ops: {ms['torch'] / ms['kernel']:.2f}x")
    w.nets["small"].train()
    rel = []
    for batch in w.batches:
        losses = []
        for i in _IMPLS:
            _use(i)
            with torch.no_grad():
                losses.append(float(loss_fn(w.nets["small"], batch)))
        rel.append(abs(losses[1] / losses[0] - 1))
    print(f"the loss of each of the {len(rel)} batches, kernel against torch ops: relative "
          f"difference at most {max(rel):.1e}")
    acts = {i: [] for i in _NETWORK}
    for i in _NETWORK:
        with _network(i):
            w.policy.act(w.obs)
    for _ in range(10 * rounds):
        for i in _NETWORK:
            with _network(i):
                tic = time.perf_counter()
                w.policy.act(w.obs)
                acts[i].append((time.perf_counter() - tic) / len(w.obs))
    a = dict(zip(_NETWORK, _median_ms([acts[i] for i in _NETWORK]), strict=True))
    print("policy ms per environment step, 16 environments, 10 copies: "
          + ", ".join(f"{k} {a[k]:.2f} ({a['reference'] / a[k]:.2f}x)" for k in _NETWORK))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds of each measurement")
    p.add_argument("--mixed-demos", type=int, default=3,
                   help="demonstrations per layout for the training step's batches")
    args = p.parse_args(argv)
    from stacking_policy import mixed_length_demos

    torch.set_num_threads(1)
    build()
    accuracy()
    per_call(args.rounds)
    tic = time.perf_counter()
    demos = mixed_length_demos(args.mixed_demos)
    print(f"(scripted demonstrations: {time.perf_counter() - tic:.0f} s)")
    in_the_network(demos, args.rounds)


if __name__ == "__main__":
    main()
