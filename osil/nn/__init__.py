"""Network building blocks shared by the task families, and the torch settings they run under."""

from __future__ import annotations

import torch


def set_torch_threads(threads: int) -> None:
    """``threads`` intra-op threads, with denormal floats flushed to zero.

    Gradients through saturated gates reach ~1e-39 (denormal), where CPU arithmetic is two orders
    of magnitude slower: measured here, a 640x256 @ 256x459 product took 350 ms with denormal
    inputs against 1.1 ms flushed. Flushing turns values below ~1.2e-38 into 0. It is set before
    the thread count so that worker threads created for it inherit the mode.
    """
    torch.set_flush_denormal(True)
    torch.set_num_threads(int(threads))


__all__ = ["set_torch_threads"]
