"""A small trainer for behavioural cloning (minGPT-style), shared by every task family.

* Adamax with learning rate 1e-3 (the paper's optimiser in every experiment).
* ``batch_fn(rng) -> batch`` and ``loss_fn(model, batch) -> scalar tensor`` are the family's;
  the trainer owns the generator that draws batches, so a resumed run draws the same batches.
* Training is divided into epochs of ``iterations_per_epoch``; after each epoch every callback's
  ``on_epoch_end(trainer, row)`` may add metrics to the epoch's row (a notebook draws live
  curves from them); ``trainer.history`` is the per-epoch DataFrame.
* Checkpoints (model, optimiser, generator states, history, metadata) are written atomically
  after every ``checkpoint_every`` epochs and at the end; ``fit`` resumes from one if present.
  A checkpoint whose metadata (architecture, model config) differs is refused with
  :class:`CheckpointError`.
* A checkpoint is a checked file (:func:`osil.io.atomic_write_checked`: a header with its
  length and sha256, then the ``torch.save`` bytes). A truncated or altered one, one without the
  header (an older osil's format) or one torch cannot load raises
  :class:`osil.io.CorruptFileError` naming the file; it is never loaded.
"""

from __future__ import annotations

import copy
import io
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from osil.io import CorruptFileError, atomic_write_checked, read_checked


class CheckpointError(ValueError):
    """A checkpoint that does not belong to the model being trained or loaded."""


class Callback:
    """Base class; override what you need."""

    def on_epoch_end(self, trainer: Trainer, row: dict[str, Any]) -> None:  # noqa: D401
        pass

    def on_fit_end(self, trainer: Trainer) -> None:
        pass


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (``torch.save``-able) atomically as a checked file."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_checked(path, buf.getbuffer())


def load_checkpoint(path: str | Path, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """Load a checkpoint, checking its digest (:class:`osil.io.CorruptFileError` if it fails)
    and that its metadata matches ``meta`` key by key (:class:`CheckpointError` if not)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"no checkpoint at {path}: train the policy first (run its notebook or the "
            "training function), or point to an existing checkpoint"
        )
    data = read_checked(path)
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
        found = payload.get("meta", {})
    except Exception as exc:  # intact bytes this torch/osil cannot load: a stale checkpoint
        raise CorruptFileError(
            path, f"cannot be loaded by this torch/osil ({type(exc).__name__}: {exc})") from exc
    for key, want in (meta or {}).items():
        if found.get(key) != want:
            raise CheckpointError(
                f"checkpoint {path} was written for {key}={found.get(key)!r}, but this model has "
                f"{key}={want!r}. Load it with the matching architecture/config, or delete it to "
                "train from scratch."
            )
    return payload


class Trainer:
    """Behavioural cloning loop with resumable checkpoints and epoch callbacks.

    Args:
        model: the ``torch.nn.Module`` to train.
        batch_fn: ``batch_fn(rng)`` draws one minibatch with the trainer's generator.
        loss_fn: ``loss_fn(model, batch)`` returns the scalar loss.
        seed: seeds the batch generator (torch's own seed is the caller's business).
        meta: identifies the model (architecture, config); stored in and checked against
            checkpoints.
        checkpoint_path: where to write checkpoints (``None``: none).
        iterations_per_epoch: iterations per epoch (one row of ``history`` each).
        checkpoint_every: epochs between checkpoints.
        callbacks: :class:`Callback` objects.
        lr: Adamax learning rate.
        ema_decay: > 0 keeps an exponential moving average of the weights
            (``ema = decay * ema + (1 - decay) * weights`` after every step; Polyak averaging):
            :attr:`eval_model`, what callbacks evaluate and what a caller should act with, is
            then the average. Training itself is unchanged. 0 = off.
        device: ``"cpu"`` or ``"cuda"``; ``None`` picks CUDA when present.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        batch_fn: Callable[[np.random.Generator], Any],
        loss_fn: Callable[[torch.nn.Module, Any], torch.Tensor],
        *,
        seed: int,
        meta: dict[str, Any] | None = None,
        checkpoint_path: str | Path | None = None,
        iterations_per_epoch: int = 100,
        checkpoint_every: int = 5,
        callbacks: Sequence[Callback] = (),
        lr: float = 1e-3,
        ema_decay: float = 0.0,
        device: str | None = None,
    ):
        if not 0.0 <= ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {ema_decay}")
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model = model.to(self.device)
        self.batch_fn = batch_fn
        self.loss_fn = loss_fn
        self.rng = np.random.default_rng(seed)
        self.meta = dict(meta or {})
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path else None
        self.iterations_per_epoch = iterations_per_epoch
        self.checkpoint_every = checkpoint_every
        self.callbacks = list(callbacks)
        # foreach: one fused update over all parameters (same arithmetic; ~2x faster step on
        # CPU, where torch's default is the per-parameter loop)
        self.optimizer = torch.optim.Adamax(self.model.parameters(), lr=lr, foreach=True)
        self.ema_decay = float(ema_decay)
        self.ema_model: torch.nn.Module | None = None
        if self.ema_decay > 0:
            self.ema_model = copy.deepcopy(self.model).eval().requires_grad_(False)
            # the tensors stay the same objects (state dicts load in place): pair them once
            self._ema_params = (list(self.ema_model.parameters()), list(self.model.parameters()))
            self._ema_buffers = list(zip(self.ema_model.buffers(), self.model.buffers()))
        self.iteration = 0
        self.rows: list[dict[str, Any]] = []
        self.train_seconds = 0.0
        if self.checkpoint_path is not None and self.checkpoint_path.exists():
            self._restore(load_checkpoint(self.checkpoint_path, self.meta))

    @property
    def eval_model(self) -> torch.nn.Module:
        """The model to act with: the weight average when ``ema_decay`` > 0, else the model."""
        return self.ema_model if self.ema_model is not None else self.model

    def reset_ema(self, state: dict | None = None) -> None:
        """Restart the average from ``state`` (a state dict), or from the current weights."""
        if self.ema_model is not None:
            self.ema_model.load_state_dict(state if state is not None else self.model.state_dict())

    @property
    def history(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows)

    @property
    def epoch(self) -> int:
        return self.iteration // self.iterations_per_epoch

    def state(self) -> dict[str, Any]:
        return {
            "meta": self.meta,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "iteration": self.iteration,
            "rows": self.rows,
            "train_seconds": self.train_seconds,
            "ema": None if self.ema_model is None else self.ema_model.state_dict(),
        }

    def _restore(self, payload: dict[str, Any]) -> None:
        self.model.load_state_dict(payload["model"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.rng.bit_generator.state = payload["rng"]
        torch.set_rng_state(payload["torch_rng"])
        self.iteration = payload["iteration"]
        self.rows = list(payload["rows"])
        self.train_seconds = payload.get("train_seconds", 0.0)
        self.reset_ema(payload.get("ema"))  # a checkpoint without an average starts one here

    def save(self) -> None:
        if self.checkpoint_path is not None:
            save_checkpoint(self.checkpoint_path, self.state())

    def step(self) -> float:
        """One optimisation step on a fresh batch; returns the loss."""
        self.model.train()
        batch = self.batch_fn(self.rng)
        loss = self.loss_fn(self.model, batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.ema_model is not None:
            with torch.no_grad():
                torch._foreach_lerp_(*self._ema_params, 1.0 - self.ema_decay)
                for eb, b in self._ema_buffers:
                    eb.copy_(b)
        self.iteration += 1
        return float(loss.detach())

    def fit(self, iterations: int, progress: bool = True, desc: str = "train") -> pd.DataFrame:
        """Train until ``iterations`` in total (resumed runs continue where they stopped)."""
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, initial=min(self.iteration, iterations), desc=desc,
                   disable=not progress, leave=False)
        losses: list[float] = []
        tic = time.perf_counter()
        while self.iteration < iterations:
            losses.append(self.step())
            bar.update(1)
            if self.iteration % self.iterations_per_epoch == 0 or self.iteration == iterations:
                self.train_seconds += time.perf_counter() - tic
                row = {
                    "epoch": self.epoch,
                    "iteration": self.iteration,
                    "loss": float(np.mean(losses)),
                    "train_seconds": self.train_seconds,
                }
                losses = []
                for cb in self.callbacks:
                    cb.on_epoch_end(self, row)
                self.rows.append(row)
                bar.set_postfix(loss=f"{row['loss']:.4f}")
                if self.epoch % self.checkpoint_every == 0 or self.iteration == iterations:
                    self.save()
                tic = time.perf_counter()
        bar.close()
        for cb in self.callbacks:
            cb.on_fit_end(self)
        return self.history
