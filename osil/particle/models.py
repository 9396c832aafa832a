"""The three particle-reaching architectures of Appendix A.

Interface (task side -> method side):

* a demonstration batch is a dict of tensors ``position (B, T, 2)``, ``velocity (B, T, 2)``,
  ``landmarks (B, T, N, 2)`` and optionally ``mask (B, N)`` (bool, ``True`` = real landmark; a
  batch may be padded to more landmarks). ``T`` is whatever frames the model reads (see
  :func:`demo_tensors`);
* an observation batch is ``position (B_obs, 2)``, ``velocity (B_obs, 2)``, ``landmarks
  (B_obs, N, 2)`` (+ ``mask``), and ``demo_index (B_obs,)`` says which demonstration row each
  observation is conditioned on (several observations share one demonstration embedding);
* the output is the action ``(B_obs, 2)``, trained with an l2 loss against the demonstrator.

Architectures:

* ``plain_lstm``: an LSTM (512 units) reads the flattened observations of the demonstration;
  its last output, concatenated with the current (flattened) observation, feeds an MLP. Its
  input size depends on N, so it is built for one N and is not permutation-equivariant.
* ``lstm_attention``: one LSTM, shared by all landmarks, reads each landmark's view of the
  demonstration (its offset and distance from the agent, and the agent's velocity); a soft
  attention (section 4.1: ``w_i = v^T tanh(q + c_i)`` with a learned query ``q`` and contexts
  ``c_i`` from one shared layer on each landmark's LSTM state) turns the demonstration into a
  weighting over landmarks. The weighting blends the *current* landmark positions into one 2-D
  target, which with the agent's position and velocity feeds the MLP.
* ``final_state_attention``: the same, but the contexts come from the demonstration's final frame
  only (one shared layer on each landmark's offset and distance from the agent).

The attention models work for any N, give the same outputs for a batch padded to more landmarks,
and permuting the landmarks permutes their attention weights (tests check all three).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from osil.data.hdf5 import StoredDemo
from osil.nn.attention import SoftAttention

ARCHITECTURES = ("plain_lstm", "lstm_attention", "final_state_attention")
PRETTY_NAMES = {
    "plain_lstm": "Plain LSTM",
    "lstm_attention": "LSTM with attention",
    "final_state_attention": "Final state with attention",
}


def check_architecture(name: str) -> str:
    if name not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {name!r}: choose one of {', '.join(ARCHITECTURES)}")
    return name


def demo_frames(num_frames: int, stride: int) -> np.ndarray:
    """Indices of the frames a model reads: every ``stride``-th frame, always the last one."""
    idx = np.arange(0, num_frames, max(1, stride))
    if idx[-1] != num_frames - 1:
        idx = np.append(idx, num_frames - 1)
    return idx


def demo_tensors(demos: list[StoredDemo], frames: str | int = 1) -> dict[str, torch.Tensor]:
    """Stack demonstrations into a batch: ``frames`` is a stride, or ``"final"`` (last frame)."""
    T = demos[0].obs["position"].shape[0]
    idx = np.array([T - 1]) if frames == "final" else demo_frames(T, int(frames))
    return {
        key: torch.as_tensor(np.stack([d.obs[key][idx] for d in demos]))
        for key in ("position", "velocity", "landmarks")
    }


def obs_tensors(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(obs[k])) for k in ("position", "velocity", "landmarks")}


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
        nn.Linear(hidden, out),
    )


def _flat(obs: dict[str, torch.Tensor]) -> torch.Tensor:
    """(..., 4 + 2N): position, velocity, landmarks flattened."""
    lm = obs["landmarks"].flatten(-2)
    return torch.cat([obs["position"], obs["velocity"], lm], dim=-1)


class ParticlePolicy(nn.Module):
    """Common shape: ``encode(demo)`` once, then ``act(embedding, obs, demo_index)``."""

    architecture: str = ""
    reads: str | int = 1  # which demonstration frames the model reads: a stride or "final"

    def forward(self, demo, obs, demo_index=None):
        return self.act(self.encode(demo), obs, demo_index)

    def config(self) -> dict:
        raise NotImplementedError


class PlainLSTM(ParticlePolicy):
    architecture = "plain_lstm"

    def __init__(self, num_landmarks: int, hidden: int = 512, mlp_hidden: int = 128,
                 demo_stride: int = 5):
        super().__init__()
        self.num_landmarks = num_landmarks
        self.hidden = hidden
        self.mlp_hidden = mlp_hidden
        self.reads = demo_stride
        inp = 4 + 2 * num_landmarks
        self.lstm = nn.LSTM(inp, hidden, batch_first=True)
        self.mlp = _mlp(hidden + inp, mlp_hidden, 2)

    def config(self):
        return dict(num_landmarks=self.num_landmarks, hidden=self.hidden,
                    mlp_hidden=self.mlp_hidden, demo_stride=self.reads)

    def _check(self, x):
        n = x["landmarks"].shape[-2]
        if n != self.num_landmarks:
            raise ValueError(
                f"this plain LSTM was built for {self.num_landmarks} landmarks but got {n}; "
                "the plain LSTM reads flattened observations, so build one per N"
            )

    def encode(self, demo):
        self._check(demo)
        out, _ = self.lstm(_flat(demo))  # (B, T, hidden)
        return out[:, -1]  # (B, hidden)

    def act(self, emb, obs, demo_index=None):
        self._check(obs)
        if demo_index is not None:
            emb = emb[demo_index]
        return self.mlp(torch.cat([emb, _flat(obs)], dim=-1))  # (B_obs, 2)


class _AttentionPolicy(ParticlePolicy):
    """Shared part: per-landmark contexts -> weights over landmarks -> blended target -> MLP."""

    def __init__(self, attention_dim: int, mlp_hidden: int):
        super().__init__()
        self.attention_dim = attention_dim
        self.mlp_hidden = mlp_hidden
        self.query = nn.Parameter(torch.zeros(1, attention_dim))  # one learned query (1, D)
        self.attention = SoftAttention(attention_dim, heads=1)
        self.mlp = _mlp(6, mlp_hidden, 2)
        self.last_weights: torch.Tensor | None = None

    def contexts(self, demo) -> torch.Tensor:  # (B, N, D)
        raise NotImplementedError

    def encode(self, demo):
        """The demonstration as a weighting over landmarks ``(B, N)``."""
        ctx = self.contexts(demo)  # (B, N, D)
        mask = demo.get("mask")
        B, N, D = ctx.shape
        dummy = ctx.new_zeros(B, N, 1)
        _, w = self.attention(self.query.expand(B, 1, D), ctx, dummy, mask)  # w: (B, 1, N)
        self.last_weights = w[:, 0].detach()
        return w[:, 0]  # (B, N)

    def act(self, weights, obs, demo_index=None):
        if demo_index is not None:
            weights = weights[demo_index]  # (B_obs, N)
        target = (weights.unsqueeze(-1) * obs["landmarks"]).sum(-2)  # (B_obs, 2)
        return self.mlp(torch.cat([target, obs["position"], obs["velocity"]], dim=-1))


def _landmark_view(position, landmarks):
    """(..., N, 3): each landmark's offset from the agent and its distance."""
    rel = landmarks - position.unsqueeze(-2)  # (..., N, 2)
    return torch.cat([rel, rel.norm(dim=-1, keepdim=True)], dim=-1)


class LSTMAttention(_AttentionPolicy):
    architecture = "lstm_attention"

    def __init__(self, hidden: int = 128, attention_dim: int = 64, mlp_hidden: int = 128,
                 demo_stride: int = 5):
        super().__init__(attention_dim, mlp_hidden)
        self.hidden = hidden
        self.reads = demo_stride
        self.lstm = nn.LSTM(5, hidden, batch_first=True)
        self.context = nn.Linear(hidden, attention_dim)

    def config(self):
        return dict(hidden=self.hidden, attention_dim=self.attention_dim,
                    mlp_hidden=self.mlp_hidden, demo_stride=self.reads)

    def contexts(self, demo):
        view = _landmark_view(demo["position"], demo["landmarks"])  # (B, T, N, 3)
        B, T, N, _ = view.shape
        vel = demo["velocity"].unsqueeze(2).expand(B, T, N, 2)  # (B, T, N, 2)
        x = torch.cat([view, vel], dim=-1).transpose(1, 2).reshape(B * N, T, 5)  # (B*N, T, 5)
        out, _ = self.lstm(x)  # (B*N, T, hidden)
        return self.context(out[:, -1].reshape(B, N, self.hidden))  # (B, N, D)


class FinalStateAttention(_AttentionPolicy):
    architecture = "final_state_attention"
    reads = "final"

    def __init__(self, attention_dim: int = 64, mlp_hidden: int = 128):
        super().__init__(attention_dim, mlp_hidden)
        self.context = nn.Linear(3, attention_dim)

    def config(self):
        return dict(attention_dim=self.attention_dim, mlp_hidden=self.mlp_hidden)

    def contexts(self, demo):
        final = {k: v[:, -1] for k, v in demo.items() if k != "mask"}
        return self.context(_landmark_view(final["position"], final["landmarks"]))  # (B, N, D)


def build(architecture: str, num_landmarks: int, cfg=None, **overrides) -> ParticlePolicy:
    """Build ``architecture`` for ``num_landmarks`` from a :class:`ParticleConfig` (or defaults)."""
    check_architecture(architecture)
    kw = {}
    if cfg is not None:
        if architecture == "plain_lstm":
            kw = dict(hidden=cfg.plain_lstm_hidden, mlp_hidden=cfg.mlp_hidden,
                      demo_stride=cfg.demo_stride)
        elif architecture == "lstm_attention":
            kw = dict(hidden=cfg.attention_lstm_hidden, attention_dim=cfg.attention_dim,
                      mlp_hidden=cfg.mlp_hidden, demo_stride=cfg.demo_stride)
        else:
            kw = dict(attention_dim=cfg.attention_dim, mlp_hidden=cfg.mlp_hidden)
    kw.update(overrides)
    if architecture == "plain_lstm":
        return PlainLSTM(num_landmarks, **kw)
    if architecture == "lstm_attention":
        return LSTMAttention(**kw)
    return FinalStateAttention(**kw)
