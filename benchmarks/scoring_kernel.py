"""A candidate for the attention's scoring: ``v . tanh(q + c)`` as one C++ loop (one run, ratios).

    python benchmarks/scoring_kernel.py [--rounds 3] [--mixed-demos 3]

The network's default scoring (``osil.nn.scoring.additive_logits``) is a handful of whole-tensor
torch ops: forward the broadcast add and a sigmoid over the ``(..., D)`` shape, saved for the
backward; backward the gradient's multiply-adds, ``sigmoid_backward`` and two reductions, each a
pass over that shape in fresh memory. The candidate here computes the same function in one loop
over the rows of the broadcast shape, forward and backward, never storing it: the forward writes
only the ``(..., H)`` logits, the backward recomputes ``tanh`` per row and accumulates the
gradients of ``q``, ``c`` and ``v`` directly (``tanh(x) = 1 - 2 / (exp(2x) + 1)``, the loop
vectorised by the compiler, ``-O3 -ffast-math -march=native``).

It is built at the first run with ``torch.utils.cpp_extension`` (a C++ compiler and ``ninja``
on the ``PATH``; ~50 s, then cached under ``cache/build/``). The network does not use it: this
script patches it in for its own measurements. Prints, measured in this run:

* its values and gradients against the float64 composition ``tanh(q + c) @ v.T``, beside the
  default scoring's (max relative error), on the network's shapes;
* one training step's loss with it and with the default (relative difference);
* ms per call, forward + backward and forward alone, at three shapes of the ``small`` network
  (interleaved calls, medians);
* a ``small`` training step (mixed-length batches of scripted demonstrations through the real
  sampler, as ``stacking_policy.py`` makes them; 1 thread) with the candidate and with the
  default scoring, steps interleaved, medians, and the policy ms per environment step of the
  10-copy ensemble at 16 environments, calls interleaved.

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

# the rows of the broadcast shape (..., D): q and c are views expanded to it (last stride 1), so
# a row's offsets in them are also the offsets of its gradient in q's and c's own storage
_SOURCE = r"""
#include <torch/extension.h>
#include <cmath>
#include <vector>

namespace {
constexpr int64_t MAX_D = 256;
constexpr int64_t MAX_H = 8;

struct Rows {
  std::vector<int64_t> sizes, sq, sc;  // the leading dims, q's and c's strides in them
  int64_t R = 1;
};

Rows rows_of(const torch::Tensor& qe, const torch::Tensor& ce) {
  Rows r;
  for (int64_t i = 0; i + 1 < qe.dim(); ++i) {
    r.sizes.push_back(qe.size(i));
    r.sq.push_back(qe.stride(i));
    r.sc.push_back(ce.stride(i));
    r.R *= qe.size(i);
  }
  return r;
}

// the next row's offsets (an odometer over the leading dims)
inline void advance(const Rows& r, std::vector<int64_t>& idx, int64_t& oq, int64_t& oc) {
  for (int64_t i = (int64_t)r.sizes.size() - 1; i >= 0; --i) {
    if (++idx[i] < r.sizes[i]) { oq += r.sq[i]; oc += r.sc[i]; return; }
    oq -= (r.sizes[i] - 1) * r.sq[i];
    oc -= (r.sizes[i] - 1) * r.sc[i];
    idx[i] = 0;
  }
}

inline void tanh_row(const float* a, const float* c, float* t, int64_t D) {
#pragma omp simd
  for (int64_t d = 0; d < D; ++d) t[d] = 1.0f - 2.0f / (std::exp(2.0f * (a[d] + c[d])) + 1.0f);
}

void check(const torch::Tensor& qe, const torch::Tensor& v) {
  TORCH_CHECK(qe.scalar_type() == torch::kFloat && qe.stride(-1) == 1, "float32, last stride 1");
  TORCH_CHECK(qe.size(-1) <= MAX_D && v.size(0) <= MAX_H, "D <= 256 and H <= 8");
}
}  // namespace

// (R, H) logits = tanh(q + c) @ v.T
torch::Tensor forward(torch::Tensor qe, torch::Tensor ce, torch::Tensor v) {
  check(qe, v);
  Rows r = rows_of(qe, ce);
  const int64_t D = qe.size(-1), H = v.size(0);
  auto out = torch::empty({r.R, H}, qe.options());
  const float *qp = qe.data_ptr<float>(), *cp = ce.data_ptr<float>(), *vp = v.data_ptr<float>();
  float* op = out.data_ptr<float>();
  std::vector<int64_t> idx(r.sizes.size(), 0);
  int64_t oq = 0, oc = 0;
  float t[MAX_D];
  for (int64_t row = 0; row < r.R; ++row) {
    tanh_row(qp + oq, cp + oc, t, D);
    for (int64_t h = 0; h < H; ++h) {
      const float* vh = vp + h * D;
      float s = 0.f;
#pragma omp simd reduction(+ : s)
      for (int64_t d = 0; d < D; ++d) s += vh[d] * t[d];
      op[row * H + h] = s;
    }
    advance(r, idx, oq, oc);
  }
  return out;
}

// grad (R, H) -> the gradients of q and c (their own contiguous storage) and of v (H, D)
std::vector<torch::Tensor> backward(torch::Tensor qe, torch::Tensor ce, torch::Tensor v,
                                    torch::Tensor grad, int64_t nq, int64_t nc) {
  check(qe, v);
  Rows r = rows_of(qe, ce);
  const int64_t D = qe.size(-1), H = v.size(0);
  auto gq = torch::zeros({nq}, qe.options()), gc = torch::zeros({nc}, qe.options());
  auto gv = torch::zeros({H, D}, qe.options());
  const float *qp = qe.data_ptr<float>(), *cp = ce.data_ptr<float>(), *vp = v.data_ptr<float>();
  const float* gp = grad.data_ptr<float>();
  float *gqp = gq.data_ptr<float>(), *gcp = gc.data_ptr<float>(), *gvp = gv.data_ptr<float>();
  std::vector<int64_t> idx(r.sizes.size(), 0);
  int64_t oq = 0, oc = 0;
  float t[MAX_D], gy[MAX_D];
  for (int64_t row = 0; row < r.R; ++row) {
    tanh_row(qp + oq, cp + oc, t, D);
    const float* g = gp + row * H;
#pragma omp simd
    for (int64_t d = 0; d < D; ++d) gy[d] = 0.f;
    for (int64_t h = 0; h < H; ++h) {
      const float gh = g[h], *vh = vp + h * D;
      float* gvh = gvp + h * D;
#pragma omp simd
      for (int64_t d = 0; d < D; ++d) { gy[d] += gh * vh[d]; gvh[d] += gh * t[d]; }
    }
    float *gqr = gqp + oq, *gcr = gcp + oc;
#pragma omp simd
    for (int64_t d = 0; d < D; ++d) {  // gq and gc are separate buffers
      const float p = gy[d] * (1.0f - t[d] * t[d]);
      gqr[d] += p;
      gcr[d] += p;
    }
    advance(r, idx, oq, oc);
  }
  return {gq, gc, gv};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward);
  m.def("backward", &backward);
}
"""


def build():
    """The compiled candidate (built once into ``cache/build/``), or exit with what is
    missing."""
    import shutil

    from torch.utils.cpp_extension import load_inline

    from osil.io import cache_dir

    missing = [tool for tool in ("c++", "ninja") if shutil.which(tool) is None]
    if missing:
        sys.exit(f"scoring_kernel.py builds a C++ extension and needs {' and '.join(missing)} on "
                 f"the PATH (ninja: `pip install ninja`; a compiler: your system's g++)")
    where = cache_dir() / "build" / "scoring_kernel"
    where.mkdir(parents=True, exist_ok=True)
    tic = time.perf_counter()
    ext = load_inline("osil_scoring_kernel", cpp_sources=[_SOURCE], build_directory=str(where),
                      extra_cflags=["-O3", "-ffast-math", "-march=native", "-fopenmp-simd"])
    print(f"built / loaded in {time.perf_counter() - tic:.1f} s ({where})")
    return ext


class _Kernel(torch.autograd.Function):
    @staticmethod
    def forward(ctx, ext, q, c, v):
        shape = torch.broadcast_shapes(q.shape, c.shape)
        qc, cc, vc = q.contiguous(), c.contiguous(), v.contiguous()
        ctx.save_for_backward(qc, cc, vc)
        ctx.ext, ctx.shape = ext, shape
        out = ext.forward(qc.expand(shape), cc.expand(shape), vc)  # (R, H)
        return out.view(*shape[:-1], v.shape[0])  # (..., H)

    @staticmethod
    def backward(ctx, grad):
        qc, cc, vc = ctx.saved_tensors
        gq, gc, gv = ctx.ext.backward(qc.expand(ctx.shape), cc.expand(ctx.shape), vc,
                                      grad.reshape(-1, vc.shape[0]).contiguous(),
                                      qc.numel(), cc.numel())
        return None, gq.view(qc.shape), gc.view(cc.shape), gv


def kernel_logits(ext, q, c, v):
    """``tanh(q + c) @ v.T`` by the candidate (float32 on a CPU)."""
    if torch.is_grad_enabled() and (q.requires_grad or c.requires_grad or v.requires_grad):
        return _Kernel.apply(ext, q, c, v)
    shape = torch.broadcast_shapes(q.shape, c.shape)
    out = ext.forward(q.contiguous().expand(shape), c.contiguous().expand(shape), v.contiguous())
    return out.view(*shape[:-1], v.shape[0])


# the broadcast shapes of the small network's largest scorings (a long training batch's
# neighbourhood and temporal attentions; the 10-copy ensemble's temporal attention when acting)
_SHAPES = [((8, 97, 9, 1, 32), (8, 97, 1, 9, 32)), ((8, 8, 1, 9, 32), (8, 1, 97, 9, 32)),
           ((160, 1, 1, 6, 32), (160, 1, 26, 6, 32))]


def accuracy(ext) -> None:
    from osil.nn.scoring import additive_logits

    g = torch.Generator().manual_seed(0)
    print("max relative error against float64 (values; gradients of q, c, v):")
    for qs, cs in _SHAPES[:2] + [((6, 32), (5, 6, 32))]:
        q64 = torch.randn(qs, generator=g, dtype=torch.float64, requires_grad=True)
        c64 = torch.randn(cs, generator=g, dtype=torch.float64, requires_grad=True)
        v64 = torch.randn(2, qs[-1], generator=g, dtype=torch.float64, requires_grad=True)
        ref = torch.tanh(q64 + c64) @ v64.t()
        up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
        want = (ref, *torch.autograd.grad(ref, (q64, c64, v64), up))
        for name, f in (("default", additive_logits),
                        ("candidate", lambda q, c, v: kernel_logits(ext, q, c, v))):
            q, c, v = (x.detach().float().requires_grad_() for x in (q64, c64, v64))
            out = f(q, c, v)
            got = (out, *torch.autograd.grad(out, (q, c, v), up.float()))
            errs = [float((a.double() - b).abs().max() / b.abs().max()) for a, b in zip(got, want)]
            print(f"  {str(qs):20s} + {str(cs):20s} {name:9s} "
                  + " ".join(f"{e:.1e}" for e in errs))


def _median_ms(calls: list) -> list[float]:
    return [1e3 * float(np.median(c)) for c in calls]


def per_call(ext, rounds: int) -> None:
    from osil.nn.scoring import additive_logits

    print("ms per call (median of interleaved calls): forward + backward, forward alone")
    g = torch.Generator().manual_seed(0)
    for qs, cs in _SHAPES:
        q = torch.randn(qs, generator=g, requires_grad=True)
        c = torch.randn(cs, generator=g, requires_grad=True)
        v = torch.randn(2, qs[-1], generator=g, requires_grad=True)
        up = torch.randn(*torch.broadcast_shapes(qs, cs)[:-1], 2, generator=g)
        fs = {"default": additive_logits,
              "candidate": lambda q, c, v: kernel_logits(ext, q, c, v)}
        both = {k: [] for k in fs}
        fwd = {k: [] for k in fs}
        for _ in range(10 * rounds):
            for k, f in fs.items():
                tic = time.perf_counter()
                f(q, c, v).backward(up)
                both[k].append(time.perf_counter() - tic)
                with torch.no_grad():
                    tic = time.perf_counter()
                    f(q, c, v)
                    fwd[k].append(time.perf_counter() - tic)
        (bd, bk), (fd, fk) = _median_ms(list(both.values())), _median_ms(list(fwd.values()))
        print(f"  {str(qs):20s} + {str(cs):20s} default {bd:.2f} / {fd:.2f}, candidate "
              f"{bk:.2f} / {fk:.2f}: {bd / bk:.2f}x / {fd / fk:.2f}x")


def in_the_network(ext, demos: dict, rounds: int) -> None:
    from stacking_policy import _Workload

    import osil.nn.scoring as S
    import osil.stacking.learning.network as N

    default = N.additive_logits
    use = {"candidate": False}

    def patched(q, c, v, fused=True):
        if use["candidate"] and fused and S._broadcast_numel(q, c) >= S._FUSED_MIN_ELEMENTS:
            return kernel_logits(ext, q, c, v)
        return default(q, c, v, fused=fused)

    N.additive_logits = patched
    try:
        torch.set_num_threads(1)
        w = _Workload(demos, {}, 0)
        from osil.stacking.learning.policy import loss_fn

        steps = {False: [], True: []}
        for m in (False, True):  # warm-up
            use["candidate"] = m
            w.step("small", w.batches[0])
        for r in range(rounds):
            for batch in w.batches:
                for m in ((False, True) if r % 2 == 0 else (True, False)):
                    use["candidate"] = m
                    tic = time.perf_counter()
                    w.step("small", batch)
                    steps[m].append(time.perf_counter() - tic)
        d, k = _median_ms([steps[False], steps[True]])
        print(f"small training step, mixed lengths, 1 thread: default {d:.1f} ms "
              f"({w.samples / d * 1e3:.0f} samples/s), candidate {k:.1f} ms "
              f"({w.samples / k * 1e3:.0f} samples/s): {d / k:.2f}x "
              f"({len(steps[False])} steps each)")
        # every batch's loss (short batches' scorings are below the fused size and run the
        # default's composition in both)
        w.nets["small"].train()
        rel = []
        for batch in w.batches:
            losses = []
            for m in (False, True):
                use["candidate"] = m
                with torch.no_grad():
                    losses.append(float(loss_fn(w.nets["small"], batch)))
            rel.append(abs(losses[1] / losses[0] - 1))
        print(f"the loss of each of the {len(rel)} batches, candidate against default: relative "
              f"difference at most {max(rel):.1e}")
        acts = {False: [], True: []}
        for m in (False, True):
            use["candidate"] = m
            w.policy.act(w.obs)
        for _ in range(10 * rounds):
            for m in (False, True):
                use["candidate"] = m
                tic = time.perf_counter()
                w.policy.act(w.obs)
                acts[m].append((time.perf_counter() - tic) / len(w.obs))
        d, k = _median_ms([acts[False], acts[True]])
        print(f"policy ms per environment step, 16 environments, 10 copies: default {d:.2f}, "
              f"candidate {k:.2f}: {d / k:.2f}x")
    finally:
        N.additive_logits = default


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds of each measurement")
    p.add_argument("--mixed-demos", type=int, default=3,
                   help="demonstrations per layout for the training step's batches")
    args = p.parse_args(argv)
    from stacking_policy import mixed_length_demos

    torch.set_num_threads(1)
    ext = build()
    accuracy(ext)
    per_call(ext, args.rounds)
    tic = time.perf_counter()
    demos = mixed_length_demos(args.mixed_demos)
    print(f"(scripted demonstrations: {time.perf_counter() - tic:.0f} s)")
    in_the_network(ext, demos, args.rounds)


if __name__ == "__main__":
    main()
