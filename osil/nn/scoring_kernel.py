"""The additive attention's scoring ``tanh(q + c) @ v.T`` as one C++ loop, built on first use.

:func:`osil.nn.scoring.additive_logits` runs this kernel on CPU float32 tensors. It computes the
logits and, backward, the gradients of ``q``, ``c`` and ``v`` in one pass over the rows of the
broadcast shape ``(..., D)`` without ever storing that shape (whole-tensor torch ops make ~10
passes over it, each into fresh memory): the forward writes only the ``(..., H)`` logits, the
backward recomputes ``tanh`` per row and accumulates the gradients in place, in registers along
the axis a gradient is broadcast over. For an attention's weights it also applies the mask and
the softmax over the logits' last axis before writing (:func:`osil.nn.scoring.attention_weights`),
so the logits are never stored either. ``tanh`` is Eigen's float rational approximation (within
~3e-7 of the true value over the real line, no ``exp``), so values and gradients lie within the
torch composition's own distance from float64 (``tests/test_scoring.py``).

It is compiled with ``torch.utils.cpp_extension`` (a C++ compiler, ``c++`` or ``$CXX``, and
``ninja``, a pinned dependency) into ``scoring-<tag>`` under ``$OSIL_BUILD_DIR`` (default
``cache_dir()/build``), where the tag hashes the source, the flags, torch's version and this
CPU's instruction set (``-march=native``), so a cache copied to another machine rebuilds
instead of loading code for the wrong CPU. The first build takes ~30-60 s; later processes load
it in well under a second. The source lives in this module, so it is part of every run key that
covers the network (``osil.provenance``). ``python -m osil.nn.scoring_kernel`` builds it now.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import sys
import threading

# -ffast-math lets the compiler vectorise the reductions over D; the rows' order (and so every
# sum) is fixed by the loop, not by the thread count: the kernel is single-threaded
FLAGS = ("-O3", "-ffast-math", "-march=native", "-fopenmp-simd")

# Rows of the broadcast shape: all leading dims but the last are walked as an odometer, the last
# (the axis a query or a context is usually broadcast over) as an inner loop. Inputs are read
# through their expanded views' strides (last stride 1); the gradients are written through the
# strides of contiguous buffers of q's and c's own shapes, expanded the same way, so a stride of
# 0 on the inner axis means "accumulate in registers, write once".
SOURCE = r"""
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace {
constexpr int64_t MAX_D = 256;
constexpr int64_t MAX_H = 8;
constexpr int64_t MAX_N = 64;  // the softmax's axis

// Eigen's float tanh: a 13/6 rational minimax on the clamped range (within ~3e-7 absolute)
inline float rtanh(float x) {
  x = std::min(7.90531110763549805f, std::max(-7.90531110763549805f, x));
  const float x2 = x * x;
  float p = x2 * -2.76076847742355e-16f + 2.00018790482477e-13f;
  p = p * x2 + -8.60467152213735e-11f;
  p = p * x2 + 5.12229709037114e-08f;
  p = p * x2 + 1.48572235717979e-05f;
  p = p * x2 + 6.37261928875436e-04f;
  p = p * x2 + 4.89352455891786e-03f;
  p = p * x;
  float q = x2 * 1.19825839466702e-06f + 1.18534705686654e-04f;
  q = q * x2 + 2.26843463243900e-03f;
  q = q * x2 + 4.89352518554385e-03f;
  return p / q;
}

struct Walk {
  std::vector<int64_t> sizes;              // the outer leading dims (all but the last)
  std::vector<std::vector<int64_t>> step;  // per operand, its stride in each outer dim
  std::vector<int64_t> inner;              // per operand, its stride along the last leading dim
  int64_t outer = 1, n = 1;
};

Walk walk_of(const std::vector<torch::Tensor>& ts) {
  Walk w;
  const int64_t L = ts[0].dim() - 1;  // leading dims
  w.step.resize(ts.size());
  w.inner.assign(ts.size(), 0);
  for (int64_t i = 0; i + 1 < L; ++i) {
    w.sizes.push_back(ts[0].size(i));
    w.outer *= ts[0].size(i);
    for (size_t k = 0; k < ts.size(); ++k) w.step[k].push_back(ts[k].stride(i));
  }
  if (L >= 1) {
    w.n = ts[0].size(L - 1);
    for (size_t k = 0; k < ts.size(); ++k) w.inner[k] = ts[k].stride(L - 1);
  }
  return w;
}

// the next outer row's offsets (an odometer over the outer dims)
inline void advance(const Walk& w, std::vector<int64_t>& idx, std::vector<int64_t>& off) {
  for (int64_t i = (int64_t)w.sizes.size() - 1; i >= 0; --i) {
    if (++idx[i] < w.sizes[i]) {
      for (size_t k = 0; k < off.size(); ++k) off[k] += w.step[k][i];
      return;
    }
    for (size_t k = 0; k < off.size(); ++k) off[k] -= (w.sizes[i] - 1) * w.step[k][i];
    idx[i] = 0;
  }
}

// D and H as template arguments for the network's sizes (loops unrolled, kept in registers);
// 0 = read them at run time

// one row's H logits v_h . tanh(a + c), written to out[h * os]
template <int64_t D_, int64_t H_>
inline void row_logits(const float* a, const float* c, const float* vp, float* out, int64_t os,
                       int64_t D, int64_t H) {
  float t[D_ ? D_ : MAX_D];
#pragma omp simd
  for (int64_t d = 0; d < D; ++d) t[d] = rtanh(a[d] + c[d]);
  for (int64_t h = 0; h < H; ++h) {
    const float* vh = vp + h * D;
    float s = 0.f;
#pragma omp simd reduction(+ : s)
    for (int64_t d = 0; d < D; ++d) s += vh[d] * t[d];
    out[h * os] = s;
  }
}

template <int64_t D_, int64_t H_>
void forward_rows(const Walk& w, const float* qp, const float* cp, const float* vp, float* op,
                  int64_t D_rt, int64_t H_rt) {
  const int64_t D = D_ ? D_ : D_rt, H = H_ ? H_ : H_rt;
  std::vector<int64_t> idx(w.sizes.size(), 0), off(2, 0);
  int64_t row = 0;
  for (int64_t o = 0; o < w.outer; ++o) {
    for (int64_t j = 0; j < w.n; ++j, ++row) {
      row_logits<D_, H_>(qp + off[0] + j * w.inner[0], cp + off[1] + j * w.inner[1], vp,
                         op + row * H, 1, D, H);
    }
    advance(w, idx, off);
  }
}

// operands: 0 q, 1 c (read), 2 gq, 3 gc (written), 4 grad (H-vectors, head stride hs)
template <int64_t D_, int64_t H_>
void backward_rows(const Walk& w, const float* qp, const float* cp, const float* vp,
                   const float* gp, int64_t hs, float* gqp, float* gcp, float* gvp, int64_t D_rt,
                   int64_t H_rt) {
  const int64_t D = D_ ? D_ : D_rt, H = H_ ? H_ : H_rt;
  std::vector<int64_t> idx(w.sizes.size(), 0), off(5, 0);
  float gv[(H_ ? H_ : MAX_H) * (D_ ? D_ : MAX_D)];
  for (int64_t k = 0; k < H * D; ++k) gv[k] = 0.f;
  const bool q_fixed = w.inner[2] == 0, c_fixed = w.inner[3] == 0;
  for (int64_t o = 0; o < w.outer; ++o) {
    float accq[D_ ? D_ : MAX_D], accc[D_ ? D_ : MAX_D];
#pragma omp simd
    for (int64_t d = 0; d < D; ++d) { accq[d] = 0.f; accc[d] = 0.f; }
    for (int64_t j = 0; j < w.n; ++j) {
      const float *a = qp + off[0] + j * w.inner[0], *c = cp + off[1] + j * w.inner[1];
      const float* g = gp + off[4] + j * w.inner[4];
      float t[D_ ? D_ : MAX_D], gy[D_ ? D_ : MAX_D];
#pragma omp simd
      for (int64_t d = 0; d < D; ++d) { t[d] = rtanh(a[d] + c[d]); gy[d] = 0.f; }
      for (int64_t h = 0; h < H; ++h) {
        const float gh = g[h * hs], *vh = vp + h * D;
        float* gvh = gv + h * D;
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) { gy[d] += gh * vh[d]; gvh[d] += gh * t[d]; }
      }
#pragma omp simd
      for (int64_t d = 0; d < D; ++d) gy[d] *= 1.0f - t[d] * t[d];  // d/d(q + c)
      if (q_fixed) {
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) accq[d] += gy[d];
      } else {
        float* r = gqp + off[2] + j * w.inner[2];
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) r[d] += gy[d];
      }
      if (c_fixed) {
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) accc[d] += gy[d];
      } else {
        float* r = gcp + off[3] + j * w.inner[3];
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) r[d] += gy[d];
      }
    }
    if (q_fixed) {
      float* r = gqp + off[2];
#pragma omp simd
      for (int64_t d = 0; d < D; ++d) r[d] += accq[d];
    }
    if (c_fixed) {
      float* r = gcp + off[3];
#pragma omp simd
      for (int64_t d = 0; d < D; ++d) r[d] += accc[d];
    }
    advance(w, idx, off);
  }
  for (int64_t k = 0; k < H * D; ++k) gvp[k] = gv[k];
}

// the weights of a masked softmax over the inner axis (n <= MAX_N) of the logits, written as
// (outer, H, n): a masked element weighs 0, a row with no real element weighs 1/n everywhere
// (as the torch composition's softmax of logits all set to -1e9 gives)
template <int64_t D_, int64_t H_>
void softmax_rows(const Walk& w, const float* qp, const float* cp, const float* vp,
                  const bool* mp, float* op, int64_t D_rt, int64_t H_rt) {
  const int64_t D = D_ ? D_ : D_rt, H = H_ ? H_ : H_rt, n = w.n;
  std::vector<int64_t> idx(w.sizes.size(), 0), off(3, 0);
  float l[(H_ ? H_ : MAX_H) * MAX_N];
  bool real[MAX_N];
  for (int64_t o = 0; o < w.outer; ++o) {
    bool any = false;
    for (int64_t j = 0; j < n; ++j) {
      real[j] = mp[off[2] + j * w.inner[2]];
      any = any || real[j];
      row_logits<D_, H_>(qp + off[0] + j * w.inner[0], cp + off[1] + j * w.inner[1], vp, l + j,
                         MAX_N, D, H);
    }
    for (int64_t h = 0; h < H; ++h) {
      float* out = op + (o * H + h) * n;
      if (!any) {
        for (int64_t j = 0; j < n; ++j) out[j] = 1.0f / (float)n;
        continue;
      }
      const float* lh = l + h * MAX_N;
      float m = -std::numeric_limits<float>::infinity();
      for (int64_t j = 0; j < n; ++j)
        if (real[j]) m = std::max(m, lh[j]);
      float sum = 0.f;
      for (int64_t j = 0; j < n; ++j) {
        out[j] = real[j] ? std::exp(lh[j] - m) : 0.f;
        sum += out[j];
      }
      for (int64_t j = 0; j < n; ++j) out[j] /= sum;
    }
    advance(w, idx, off);
  }
}

void check(const torch::Tensor& qe, const torch::Tensor& ce, const torch::Tensor& v) {
  for (const auto* t : {&qe, &ce, &v}) {
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == torch::kFloat,
                "the scoring kernel takes CPU float32 tensors");
    TORCH_CHECK(t->stride(-1) == 1, "the scoring kernel needs a last stride of 1");
  }
  TORCH_CHECK(qe.sizes() == ce.sizes() && qe.dim() >= 1, "q and c expanded to one shape");
  TORCH_CHECK(v.dim() == 2 && v.is_contiguous() && v.size(1) == qe.size(-1),
              "v is (H, D), contiguous");
  TORCH_CHECK(qe.size(-1) <= MAX_D && v.size(0) <= MAX_H, "the kernel's D <= 256 and H <= 8");
}
}  // namespace

#define DISPATCH(F, ...)                                              \
  if (D == 32 && H == 2) F<32, 2>(__VA_ARGS__, D, H);                 \
  else if (D == 64 && H == 2) F<64, 2>(__VA_ARGS__, D, H);            \
  else if (D == 16 && H == 2) F<16, 2>(__VA_ARGS__, D, H);            \
  else F<0, 0>(__VA_ARGS__, D, H);

// qe, ce: q and c expanded to the broadcast shape (..., D); v (H, D) -> logits (rows, H)
torch::Tensor forward(torch::Tensor qe, torch::Tensor ce, torch::Tensor v) {
  check(qe, ce, v);
  const int64_t D = qe.size(-1), H = v.size(0);
  Walk w = walk_of({qe, ce});
  auto out = torch::empty({w.outer * w.n, H}, qe.options());
  DISPATCH(forward_rows, w, qe.data_ptr<float>(), ce.data_ptr<float>(), v.data_ptr<float>(),
           out.data_ptr<float>())
  return out;
}

// qe, ce as forward; me: the mask (true = real) expanded to qe's leading dims (..., n) ->
// weights (outer, H, n) of the masked softmax over the last leading axis
torch::Tensor softmax_forward(torch::Tensor qe, torch::Tensor ce, torch::Tensor v,
                              torch::Tensor me) {
  check(qe, ce, v);
  const int64_t D = qe.size(-1), H = v.size(0);
  TORCH_CHECK(qe.dim() >= 2 && me.dim() == qe.dim() - 1 && me.scalar_type() == torch::kBool,
              "the mask is bool, shaped as the leading dims");
  TORCH_CHECK(qe.size(-2) <= MAX_N, "the softmax's axis is at most 64 long");
  Walk w = walk_of({qe, ce, me});
  auto out = torch::empty({w.outer, H, w.n}, qe.options());
  DISPATCH(softmax_rows, w, qe.data_ptr<float>(), ce.data_ptr<float>(), v.data_ptr<float>(),
           me.data_ptr<bool>(), out.data_ptr<float>())
  return out;
}

// gqe, gce: zeroed contiguous buffers of q's and c's shapes, expanded like qe and ce; grad
// (..., H) of the logits (any strides). Accumulates into gqe and gce; returns the gradient of v.
torch::Tensor backward(torch::Tensor qe, torch::Tensor ce, torch::Tensor v, torch::Tensor grad,
                       torch::Tensor gqe, torch::Tensor gce) {
  check(qe, ce, v);
  const int64_t D = qe.size(-1), H = v.size(0);
  TORCH_CHECK(grad.scalar_type() == torch::kFloat && grad.size(-1) == H &&
                  grad.dim() == qe.dim(),
              "grad is (..., H), float32");
  auto gv = torch::empty({H, D}, qe.options());
  Walk w = walk_of({qe, ce, gqe, gce, grad});
  DISPATCH(backward_rows, w, qe.data_ptr<float>(), ce.data_ptr<float>(), v.data_ptr<float>(),
           grad.data_ptr<float>(), grad.stride(-1), gqe.data_ptr<float>(), gce.data_ptr<float>(),
           gv.data_ptr<float>())
  return gv;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward);
  m.def("backward", &backward);
  m.def("softmax_forward", &softmax_forward);
}
"""


class KernelUnavailable(RuntimeError):
    """The kernel cannot be built or loaded here (the message says why and what to do)."""


def _cpu_signature() -> str:
    """What ``-march=native`` compiles for: the machine and its CPU's feature flags."""
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    flags = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()} {flags}"


def tag() -> str:
    """The build's name: a hash of the source, the flags, torch's version and this CPU."""
    import torch

    h = hashlib.sha256()
    for part in (SOURCE, " ".join(FLAGS), torch.__version__, _cpu_signature()):
        h.update(part.encode() + b"\0")
    return h.hexdigest()[:12]


_LOCK = threading.Lock()
_STATE: dict[str, object] = {}


def _build():
    from torch.utils.cpp_extension import load_inline

    from osil.io import cache_dir, env_path

    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        raise KernelUnavailable(f"no C++ compiler ({compiler!r}) on the PATH: install one (e.g. "
                                "g++) or set $CXX")
    try:  # the pinned `ninja` package: its binary may not be on the PATH of a bare venv python
        import ninja

        if ninja.BIN_DIR not in os.environ.get("PATH", "").split(os.pathsep):
            os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
    except ImportError:
        pass
    if shutil.which("ninja") is None:
        raise KernelUnavailable("ninja is not installed: `pip install ninja` (it is in "
                                "environment.lock)")
    where = (env_path("OSIL_BUILD_DIR") or cache_dir() / "build") / f"scoring-{tag()}"
    where.mkdir(parents=True, exist_ok=True)
    try:
        return load_inline(f"osil_scoring_{tag()}", cpp_sources=[SOURCE],
                           extra_cflags=list(FLAGS), build_directory=str(where), verbose=False)
    except Exception as e:  # a compiler error, a broken toolchain, a half-written build
        raise KernelUnavailable(f"building it in {where} failed ({type(e).__name__}: "
                                f"{str(e).strip().splitlines()[-1] if str(e).strip() else e}); "
                                "delete that folder to rebuild from scratch") from e


def load():
    """The compiled kernel (built on the first call of the machine, then loaded from the cache),
    or raise :class:`KernelUnavailable` with the reason; the outcome is kept for the process."""
    ext = _STATE.get("ext")
    if ext is not None:  # every scoring call asks: no lock once loaded
        return ext
    with _LOCK:
        if "ext" not in _STATE:
            try:
                _STATE["ext"], _STATE["why"] = _build(), ""
            except KernelUnavailable as e:
                _STATE["ext"], _STATE["why"] = None, str(e)
        if _STATE["ext"] is None:
            raise KernelUnavailable(str(_STATE["why"]))
        return _STATE["ext"]


def _reset() -> None:
    """Forget this process's outcome (tests)."""
    with _LOCK:
        _STATE.clear()


__all__ = ["FLAGS", "SOURCE", "KernelUnavailable", "load", "tag"]

if __name__ == "__main__":  # build it now: python -m osil.nn.scoring_kernel
    try:
        load()
        print(f"scoring kernel ready ({tag()})")
    except KernelUnavailable as e:
        sys.exit(f"scoring kernel unavailable: {e}")
