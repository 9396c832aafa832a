"""Block-stacking policy network of One-Shot Imitation Learning (Duan et al. 2017, section 4 and
Appendix B.1, Modules 1-3): demonstration network -> context network -> manipulation network.

The three modules and the frame selection in front of them stay in one module (~900 lines,
most of it the shape contracts and the paper's choices written beside the code): they share
the padded batch types and their masks, and the architecture reads in one place against
Appendix B.1.

Interface
---------
Demonstration (:class:`DemoBatch`), ``B`` demonstrations padded to ``T`` steps and ``N`` blocks:

    blocks      (B, T, N, 3) float  each block's (x, y, z) relative to the gripper, in label
                                    order (block slot i = label i)
    robot       (B, T, 2)    float  gripper state
    mask        (B, T)       bool   real time steps (left aligned: real steps first)
    block_mask  (B, N)       bool   real blocks (a batch mixes block counts: pad + mask)

Current observation (:class:`Observation`), ``B_obs`` states over the same ``N`` block slots
(block i in the observation is block i of its demonstration; the block mask comes from it):

    blocks      (B_obs, N, 3)
    robot       (B_obs, 2)

``demo_index (B_obs,)`` long: the demonstration (embedding row) of each observation, so one
demonstration embedding serves many observations (e.g. 64 observations over 8 demonstrations);
``None`` means ``B_obs == B`` and observation b uses demonstration b.

Action ``(B_obs, 4)`` = (dx, dy, dz, grip). Output of :meth:`StackingPolicyNet.forward`:

    "discrete"    logits (B_obs, 4, max(bins)); bins past a dimension's own count are -1e9
    "continuous"  mean   (B_obs, 4)

Use
---
    net = StackingPolicyNet(StackingNetConfig())
    data_dependent_init(net, demo, obs, demo_index)            # weight-norm init, one batch
    out = net(demo, obs, demo_index, generator=g)              # temporal dropout inside
    net.loss(out, target_actions).backward()
    emb = net.embed_demo(demo, generator=g, copies=10)         # cache once per demonstration
    action = net.act(emb, obs)                                 # (B_obs, 4), 10-way ensemble
    net.attention_maps()                                       # name -> weights of last pass

Frame selection (``config.conditioning``): ``"full"`` = temporal dropout (:func:`downsample`, also
at test time: the network is trained on ~T/20 steps), ``"final_state"`` = last real frame only,
``"snapshot"`` = the frames given as ``stage_ends`` (the last frame of each stage).
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from osil.nn.attention import SoftAttention, soft_attention
from osil.nn.scoring import additive_logits, attention_weights, fast_tanh, softmax_last
from osil.nn.weightnorm import WNConv1d, WNLinear

_NEG = -1e9  # logit of a bin a dimension does not have

# The implementation of the attentions' hot path. "fused": the scoring of
# osil.nn.scoring.additive_logits (a C++ kernel on the CPU), the short-axis softmax of
# osil.nn.scoring.softmax_last, two layers on one input as one product (_two_linears),
# observations grouped per demonstration row, step 0's temporal read once per row
# (ContextNetwork), the demonstration network on the real time steps only
# (DemonstrationNetwork._forward_packed); "reference": the plain torch composition these
# replace (torch.tanh and torch.softmax under autograd, one product per layer, the embedding
# copied per observation, every padded step computed), the same function up to float32
# rounding at every step a later layer reads. Only tests and benchmarks/stacking_policy.py
# switch to the reference (:func:`reference_implementation`).
_IMPL = {"fused": True}


@contextlib.contextmanager
def reference_implementation():
    """Run the network's reference implementation inside the ``with`` block (see ``_IMPL``)."""
    before = _IMPL["fused"]
    _IMPL["fused"] = False
    try:
        yield
    finally:
        _IMPL["fused"] = before


# ----------------------------------------------------------------------------------------------
# config


@dataclass
class StackingNetConfig:
    D: int = 64
    """per-block embedding size D of the demonstration and context networks"""
    heads: int = 2
    """H: query heads of the context network's temporal, spatial and final attention"""
    nbr_heads: int = 2
    """query heads of the neighbourhood attention in the demonstration network"""
    separate_head_queries: bool = False
    """False (as Modules 1-2): a query layer outputs one D-vector shared by the H heads, which
    differ by their own scoring vector v; True: it outputs H*D, one query per head"""
    t_lstm: int = 4
    """steps of the context LSTM (untied weights: own cell and attention layers per step)"""
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    """dilations of the residual blocks of the demonstration network (one block each)"""
    conv_kernel: int = 2
    """kernel size of the temporal convolutions (1 = the plain Linear of section 4.1)"""
    conv_padding: Literal["causal", "same"] = "causal"
    """temporal convolution padding: "causal" (WaveNet: step t sees t-dilation and t) or "same"
    (PyTorch's split: kernel 2 sees t - dilation//2 and t + dilation - dilation//2)"""
    dropout_p: float = 0.95
    """temporal dropout: share of demonstration steps thrown away (ceil(T(1-p)) kept)"""
    max_frames_per_stage: int = 0
    """temporal dropout per stage when > 0: each stage keeps ``min(ceil(L_s(1-p)), this)``
    (>= 1) of its ``L_s`` steps, drawn within the stage (needs ``stage_ends``), so a
    demonstration keeps at most this many frames a stage however slowly it was recorded;
    0 = the paper's rule over the whole demonstration"""
    conditioning: Literal["full", "final_state", "snapshot"] = "full"
    """what the policy sees of a demonstration: all of it (temporal dropout), its last frame, or
    the last frame of each stage (``stage_ends``)"""
    action_head: Literal["discrete", "continuous"] = "discrete"
    """"discrete": per-dimension bins + cross-entropy; "continuous": mean + l2"""
    action_dim: int = 4
    """(dx, dy, dz, grip)"""
    attention_init_scale: float = 1.0
    """initialisation only: the scoring vectors ``v`` of every soft attention start at this
    multiple of their default draw (N(0, 1/D), ||v|| ~ 1, i.e. nearly uniform weights over a
    handful of blocks); > 1 lets the attention start (and become) sharp sooner"""
    grip_loss: Literal["l2", "logistic"] = "l2"
    """continuous head only: "l2" regresses the grip like the other dimensions; "logistic"
    treats the binary grip (>= 0 opens, < 0 closes) as a classification: the last output is a
    logit trained with binary cross-entropy on (target >= 0), and the greedy action is +-1 by its
    sign (ensembles average the logits)"""
    grip_switch_weight: float = 1.0
    """loss weight of the samples whose grip label differs in sign from the last grip command
    in the observation (``robot[:, 1]``): the single close / release step of each grasp, rare
    (~2% of the states) yet decisive; 1.0 = unweighted. Used when :meth:`loss` gets
    ``last_grip``; the batch loss is then the weighted mean."""
    bins: tuple[int, ...] = (15, 15, 15, 2)
    """points per action dimension of the discrete head's grid (:class:`ActionGrid`), evenly
    spaced over [action_low, action_high] with both ends; 15 is the smallest grid measured
    through which the demonstrator still stacks (``docs/methods.md#the-action-grid``)"""
    action_low: tuple[float, ...] = (-1.0, -1.0, -1.0, -1.0)
    """lowest bin centre per action dimension"""
    action_high: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    """highest bin centre per action dimension"""
    hidden: tuple[int, ...] = (256, 256)
    """manipulation network MLP widths (Module 3)"""
    robot_dim: int = 2
    """gripper state size"""
    pos_scale: float = 1.0
    """input preprocessing: block positions (metres, ~0.005-0.5) are multiplied by this before
    the demonstration and context networks (1.0 = raw; 10.0 puts 10 cm at 1.0). Everything
    downstream (attention reads of positions included) sees the scaled values."""
    robot_scale: tuple[float, ...] = (1.0, 1.0)
    """input preprocessing: per-component factor of the gripper state (finger opening in m
    ~0.002-0.085, last grip command +-1); e.g. (20, 1) puts the opening at ~0.04-1.7"""

    def __post_init__(self):
        if self.conditioning not in ("full", "final_state", "snapshot"):
            raise ValueError(f"unknown conditioning {self.conditioning!r}")
        if self.action_head not in ("discrete", "continuous"):
            raise ValueError(f"unknown action_head {self.action_head!r}")
        if self.grip_loss not in ("l2", "logistic"):
            raise ValueError(f"unknown grip_loss {self.grip_loss!r}")
        if self.conv_padding not in ("causal", "same"):
            raise ValueError(f"unknown conv_padding {self.conv_padding!r}")
        if not 0.0 <= self.dropout_p < 1.0:
            raise ValueError(f"dropout_p must be in [0, 1), got {self.dropout_p}")
        if int(self.max_frames_per_stage) != self.max_frames_per_stage or \
                self.max_frames_per_stage < 0:
            raise ValueError("max_frames_per_stage must be an int >= 0 (0: off), got "
                             f"{self.max_frames_per_stage!r}")
        for name in ("bins", "action_low", "action_high"):
            if len(getattr(self, name)) != self.action_dim:
                raise ValueError(f"{name} needs {self.action_dim} entries")
        if min(self.bins) < 2:
            raise ValueError("every action dimension needs at least 2 bins")
        if len(self.robot_scale) != self.robot_dim:
            raise ValueError(f"robot_scale needs {self.robot_dim} entries")
        self.robot_scale = tuple(float(x) for x in self.robot_scale)

    @property
    def context_dim(self) -> int:
        """size of the context embedding: robot state + 2 queries x H heads x xyz = 2 + 6H"""
        return self.robot_dim + 2 * self.heads * 3


# ----------------------------------------------------------------------------------------------
# the action representation


class ActionGrid:
    """The discrete head's action grid, its one definition: ``bins[a]`` points per dimension,
    evenly spaced over ``[low[a], high[a]]`` with both ends included (an odd count has an exact
    0). A continuous action maps to its nearest point (``to_bins``, ties to the even index);
    :meth:`represent` is the best a perfectly trained discrete head can do for a label, which
    is what the ceiling of ``osil.stacking.learning.ceiling`` acts with."""

    def __init__(self, bins: Sequence[int], low: Sequence[float], high: Sequence[float]):
        self.bins, self.low, self.high = tuple(int(n) for n in bins), tuple(low), tuple(high)
        if min(self.bins) < 2:
            raise ValueError("every action dimension needs at least 2 bins")
        self._centers = torch.zeros(len(self.bins), max(self.bins))  # (A, max_bins)
        for a, (n, lo, hi) in enumerate(zip(self.bins, self.low, self.high, strict=True)):
            self._centers[a, :n] = lo + (hi - lo) * torch.arange(n) / (n - 1)

    @classmethod
    def of(cls, cfg: StackingNetConfig) -> ActionGrid:
        return cls(cfg.bins, cfg.action_low, cfg.action_high)

    def centers(self) -> Tensor:
        """(A, max bins): the points of each dimension, zero-padded to the longest (a copy)."""
        return self._centers.clone()

    def boundaries(self, dim: int) -> np.ndarray:
        """The ``bins[dim] - 1`` values halfway between neighbouring points of ``dim``: a label
        there is a tie."""
        n, lo, hi = self.bins[dim], self.low[dim], self.high[dim]
        return lo + (hi - lo) * (np.arange(n - 1) + 0.5) / (n - 1)

    def to_bins(self, actions: Tensor) -> Tensor:
        """Continuous actions (B, A) -> index of the nearest point per dimension (B, A) long."""
        lo = actions.new_tensor(self.low)  # (A,)
        hi = actions.new_tensor(self.high)  # (A,)
        n = actions.new_tensor(self.bins)  # (A,)
        idx = torch.round((actions - lo) / (hi - lo) * (n - 1))  # (B, A)
        return torch.minimum(idx.clamp(min=0), n - 1).long()  # (B, A)

    def represent(self, actions: np.ndarray) -> np.ndarray:
        """Actions (..., A) -> the nearest grid points (..., A), float32."""
        a = torch.as_tensor(np.asarray(actions, np.float32)).reshape(-1, len(self.bins))
        idx = self.to_bins(a)  # (B, A)
        out = self._centers.gather(1, idx.t()).t()  # (B, A) computed once, at construction
        return out.numpy().reshape(np.shape(actions))


def head_representation(cfg: StackingNetConfig):
    """``f(actions (..., A)) -> actions (..., A)``: what the head of ``cfg`` can output closest
    to a label. Discrete: the nearest grid point per dimension; continuous: the label itself
    (clipped to the action bounds), the grip as +-1 by its sign with ``grip_loss="logistic"``
    (the environment reads the grip by its sign either way)."""
    if cfg.action_head == "discrete":
        return ActionGrid.of(cfg).represent
    low, high = np.asarray(cfg.action_low, np.float32), np.asarray(cfg.action_high, np.float32)

    def continuous(actions: np.ndarray) -> np.ndarray:
        out = np.clip(np.asarray(actions, np.float32), low, high)
        if cfg.grip_loss == "logistic":
            out[..., -1] = np.where(out[..., -1] >= 0, 1.0, -1.0)
        return out

    return continuous


# ----------------------------------------------------------------------------------------------
# data


@dataclass
class DemoBatch:
    """A padded batch of demonstrations (see module docstring); masks default to all real."""

    blocks: Tensor  # (B, T, N, 3)
    robot: Tensor  # (B, T, 2)
    mask: Tensor | None = None  # (B, T) bool
    block_mask: Tensor | None = None  # (B, N) bool

    def __post_init__(self):
        B, T, N, _ = self.blocks.shape
        dev = self.blocks.device
        if self.mask is None:
            self.mask = torch.ones(B, T, dtype=torch.bool, device=dev)  # (B, T)
        if self.block_mask is None:
            self.block_mask = torch.ones(B, N, dtype=torch.bool, device=dev)  # (B, N)

    def repeat(self, copies: int) -> DemoBatch:
        """``copies`` stacked copies, copy-major: row ``k*B + b`` is demonstration b."""
        return DemoBatch(
            self.blocks.repeat(copies, 1, 1, 1),
            self.robot.repeat(copies, 1, 1),
            self.mask.repeat(copies, 1),
            self.block_mask.repeat(copies, 1),
        )


@dataclass
class Observation:
    """Current states over the block slots of their demonstrations (see module docstring)."""

    blocks: Tensor  # (B_obs, N, 3)
    robot: Tensor  # (B_obs, 2)

    def repeat(self, copies: int) -> Observation:
        return Observation(self.blocks.repeat(copies, 1, 1), self.robot.repeat(copies, 1))


@dataclass
class DemoEmbedding:
    """Output of the demonstration network, cacheable: acting needs only context + manipulation.

    ``copies`` > 1: an ensemble of downsampled copies, copy-major (row ``k*B + b``).
    """

    h: Tensor  # (copies*B, T', N, D)
    time_mask: Tensor  # (copies*B, T') bool
    block_mask: Tensor  # (copies*B, N) bool
    copies: int = 1
    first_read: tuple[Tensor, Tensor] | None = None
    """the context network's step-0 temporal attention of each row, (weights (R, 1, H, T'),
    read (R, 1, N, H*D)), when computed once for many passes (``ContextNetwork.first_read``:
    it does not depend on the observation); ``None``: each pass computes it"""

    @property
    def num_demos(self) -> int:
        return self.h.shape[0] // self.copies

    def detach(self) -> DemoEmbedding:
        first = None if self.first_read is None else tuple(x.detach() for x in self.first_read)
        return DemoEmbedding(self.h.detach(), self.time_mask, self.block_mask, self.copies, first)

    def crop(self, frames: int, blocks: int) -> DemoEmbedding:
        """The first ``frames`` frames and ``blocks`` blocks of every row (views), for passes
        whose rows use no more: padding carries weight 0."""
        first = None
        if self.first_read is not None:
            w, r = self.first_read  # (R, 1, H, T'), (R, 1, N, H*D)
            first = (w[..., :frames], r[:, :, :blocks])
        return DemoEmbedding(self.h[:, :frames, :blocks], self.time_mask[:, :frames],
                             self.block_mask[:, :blocks], self.copies, first)


# ----------------------------------------------------------------------------------------------
# frame selection: temporal dropout, final state, snapshot


def select_frames(demo: DemoBatch, frames: Tensor, frame_mask: Tensor | None = None) -> DemoBatch:
    """Demo made of the given frames, in the given order.

    Args:
        frames: ``(B, S)`` long time indices into ``demo``; entries where ``frame_mask`` is False
            are padding (any value). Real entries must come first in each row and be real steps.
        frame_mask: ``(B, S)`` bool, ``None`` = all real.
    """
    B, T, N, C = demo.blocks.shape
    if frame_mask is None:
        frame_mask = torch.ones_like(frames, dtype=torch.bool)  # (B, S)
    idx = frames.clamp(0, T - 1)  # (B, S)
    if not bool((demo.mask.gather(1, idx) | ~frame_mask).all()):
        raise ValueError("select_frames: a selected frame is a padded time step")
    S = idx.shape[1]
    blocks = demo.blocks.gather(1, idx[:, :, None, None].expand(B, S, N, C))  # (B, S, N, 3)
    robot = demo.robot.gather(1, idx[:, :, None].expand(B, S, demo.robot.shape[-1]))  # (B, S, 2)
    return DemoBatch(blocks, robot, frame_mask.clone(), demo.block_mask.clone())


def temporal_dropout_frames(
    mask: Tensor, p: float, generator: torch.Generator | None = None, copies: int = 1
) -> tuple[Tensor, Tensor]:
    """Frames kept by temporal dropout: per row, ``ceil(L(1-p))`` (>= 1) of its ``L`` real steps,
    drawn uniformly without replacement and returned in time order.

    Args:
        mask: ``(B, T)`` bool real steps. ``copies``: independent draws, copy-major rows.
        generator: source of randomness (its device is used for the draw).
    Returns:
        ``frames (copies*B, S)`` long and ``frame_mask (copies*B, S)`` bool, ``S`` = max kept.
    """
    B, T = mask.shape
    dev = mask.device
    lengths = mask.sum(1)  # (B,)
    # the small slack keeps e.g. 1000 * 0.05 from rounding up to 51
    keep = torch.ceil(lengths.double() * (1.0 - p) - 1e-9).long().clamp(min=1)  # (B,)
    keep = torch.minimum(keep, lengths.clamp(min=1)).repeat(copies)  # (K*B,)
    real = mask.repeat(copies, 1)  # (K*B, T)
    gen_dev = generator.device if generator is not None else dev
    scores = torch.rand(copies * B, T, generator=generator, device=gen_dev).to(dev)  # (K*B, T)
    scores = scores.masked_fill(~real, 2.0)  # padded steps rank last
    rank = scores.argsort(1).argsort(1)  # (K*B, T) rank of each step among its row
    chosen = rank < keep[:, None]  # (K*B, T)
    pos = torch.arange(T, device=dev).expand(copies * B, T)  # (K*B, T)
    S = int(keep.max())
    frames = torch.where(chosen, pos, pos + T).argsort(1)[:, :S]  # (K*B, S) chosen, in order
    frame_mask = torch.arange(S, device=dev)[None, :] < keep[:, None]  # (K*B, S)
    return frames, frame_mask


def stage_dropout_frames(
    mask: Tensor, stage_ends: Tensor, p: float, max_per_stage: int,
    generator: torch.Generator | None = None, copies: int = 1,
) -> tuple[Tensor, Tensor]:
    """Temporal dropout within stages: per row and stage, ``min(ceil(L_s(1-p)), max_per_stage)``
    (>= 1) of the stage's ``L_s`` real steps, drawn uniformly without replacement; all rows'
    frames returned in time order.

    Stage ``s`` of a row is the steps after stage end ``s-1`` up to and including stage end ``s``
    (the first starts at step 0); steps after the last stage end belong to the last stage.

    Args:
        mask: ``(B, T)`` bool real steps. ``stage_ends``: ``(B, S)`` long frame indices, padded
            with -1 after the real entries (at least one per row). ``copies``: independent
            draws, copy-major rows. ``generator``: source of randomness (its device is used).
    Returns:
        ``frames (copies*B, F)`` long and ``frame_mask (copies*B, F)`` bool, ``F`` = max kept.
    """
    B, T = mask.shape
    dev = mask.device
    ends = stage_ends.to(dev).long()  # (B, S)
    real_end = ends >= 0  # (B, S)
    if not bool(real_end[:, 0].all()):
        raise ValueError("every demonstration needs at least one stage end")
    num_stages = real_end.sum(1)  # (B,)
    pos = torch.arange(T, device=dev)  # (T,)
    # stage of each step: how many real stage ends lie strictly before it, capped at the last
    before = (ends[:, None, :] < pos[None, :, None]) & real_end[:, None, :]  # (B, T, S)
    stage = torch.minimum(before.sum(2), (num_stages - 1)[:, None])  # (B, T)
    S = ends.shape[1]
    onehot = F.one_hot(stage, S) & mask[:, :, None]  # (B, T, S) real steps per stage
    lengths = onehot.sum(1)  # (B, S) real steps per stage
    keep = torch.ceil(lengths.double() * (1.0 - p) - 1e-9).long().clamp(min=1)  # (B, S)
    keep = torch.minimum(torch.minimum(keep, lengths), torch.tensor(max_per_stage, device=dev))
    start = torch.cumsum(lengths, 1) - lengths  # (B, S) rank of each stage's first step
    gen_dev = generator.device if generator is not None else dev
    scores = torch.rand(copies * B, T, generator=generator, device=gen_dev).to(dev)  # (K*B, T)
    real = mask.repeat(copies, 1)  # (K*B, T)
    stage_k = stage.repeat(copies, 1)  # (K*B, T)
    # sort by (stage, random score), padded steps last: a step's rank minus its stage's start is
    # its rank within the stage
    key = torch.where(real, stage_k.double() + scores.double(), torch.full_like(scores, 1e9,
                      dtype=torch.float64))  # (K*B, T)
    rank = key.argsort(1).argsort(1)  # (K*B, T)
    within = rank - start.repeat(copies, 1).gather(1, stage_k)  # (K*B, T)
    chosen = real & (within < keep.repeat(copies, 1).gather(1, stage_k))  # (K*B, T)
    counts = chosen.sum(1)  # (K*B,)
    Fk = int(counts.max())
    frames = torch.where(chosen, pos, pos + T).argsort(1)[:, :Fk]  # (K*B, F) chosen, in order
    frame_mask = torch.arange(Fk, device=dev)[None, :] < counts[:, None]  # (K*B, F)
    return frames, frame_mask


def downsample(
    demo: DemoBatch, p: float, generator: torch.Generator | None = None, copies: int = 1,
    stage_ends: Tensor | None = None, max_per_stage: int = 0,
) -> DemoBatch:
    """Temporal dropout (section 4.1): ``copies`` independently downsampled copies of ``demo``
    (copy-major rows ``k*B + b``), each keeping ``ceil(L(1-p))`` steps in order; with
    ``max_per_stage > 0``, at most that many per stage (:func:`stage_dropout_frames`)."""
    if max_per_stage:
        if stage_ends is None:
            raise ValueError("temporal dropout with max_frames_per_stage needs stage_ends")
        frames, frame_mask = stage_dropout_frames(demo.mask, stage_ends, p, max_per_stage,
                                                  generator, copies)
    else:
        frames, frame_mask = temporal_dropout_frames(demo.mask, p, generator, copies)
    return select_frames(demo.repeat(copies), frames, frame_mask)


def final_state(demo: DemoBatch) -> DemoBatch:
    """The last real frame of each demonstration (the "final state" conditioning)."""
    T = demo.mask.shape[1]
    pos = torch.arange(T, device=demo.mask.device)  # (T,)
    last = torch.where(demo.mask, pos, -1).max(1).values  # (B,)
    return select_frames(demo, last[:, None])


def stage_end_frames(
    stage_ends: Sequence[Sequence[int]] | Tensor, device: torch.device | str | None = None
) -> tuple[Tensor, Tensor]:
    """``stage_ends`` per demonstration (ragged lists, or ``(B, S)`` long padded with -1) ->
    ``frames (B, S)`` long and ``frame_mask (B, S)`` bool."""
    if isinstance(stage_ends, Tensor):
        frames = stage_ends.long().to(device)  # (B, S)
    else:
        S = max(len(s) for s in stage_ends)
        frames = torch.full((len(stage_ends), S), -1, dtype=torch.long)  # (B, S)
        for b, s in enumerate(stage_ends):
            frames[b, : len(s)] = torch.as_tensor(list(s), dtype=torch.long)
        frames = frames.to(device)
    frame_mask = frames >= 0  # (B, S)
    if not bool(frame_mask[:, 0].all()):
        raise ValueError("every demonstration needs at least one stage end")
    if not bool((frame_mask[:, :-1] | ~frame_mask[:, 1:]).all()):
        raise ValueError("stage_ends padding (-1) must come after the real entries")
    return frames, frame_mask


def snapshot(demo: DemoBatch, stage_ends: Sequence[Sequence[int]] | Tensor) -> DemoBatch:
    """The "snapshot" conditioning: the given stage-end frames (last frame of each stage)."""
    frames, frame_mask = stage_end_frames(stage_ends, demo.mask.device)
    return select_frames(demo, frames, frame_mask)


# ----------------------------------------------------------------------------------------------
# building blocks


def _heads(q: Tensor, heads: int, dim: int) -> Tensor:
    """Query layer output ``(..., D)`` (shared by the heads) or ``(..., H*D)`` ->
    ``(..., H, D)``."""
    if q.shape[-1] == dim:
        return q.unsqueeze(-2).expand(*q.shape[:-1], heads, dim)  # (..., H, D)
    return q.unflatten(-1, (heads, dim))  # (..., H, D)


def _shared_query_attention(
    attn: SoftAttention, q: Tensor, context: Tensor, memory: Tensor, mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """:func:`soft_attention` for one query shared by the ``H`` heads (they differ only by their
    scoring vector ``v``): ``tanh(q + c_j)`` is computed once instead of once per head and
    scored with one matmul (same values; 2-3x faster than the expanded per-head form), by
    :func:`osil.nn.scoring.additive_logits`.

    q ``(..., D)``, context ``(..., N, D)``, memory ``(..., N, M)``, mask ``(..., N)`` (all
    broadcastable) -> output ``(..., H, M)``, weights ``(..., H, N)``.
    """
    weights = attention_weights(q.unsqueeze(-2), context, attn.v, mask,
                                fused=_IMPL["fused"])  # (..., H, N)
    attn.last_weights = weights.detach()
    if memory.dim() >= 3 and memory.shape[-3] == 1 and weights.dim() >= 3:
        # memory shared by the queries of axis -3 (every block reads the same blocks): one
        # (Q*H, N) @ (N, M) product per batch row instead of broadcasting memory to every query
        Q, H = weights.shape[-3], weights.shape[-2]
        out = weights.flatten(-3, -2) @ memory.squeeze(-3)  # (..., Q*H, M)
        return out.unflatten(-2, (Q, H)), weights  # (..., Q, H, M), (..., Q, H, N)
    return weights @ memory, weights  # (..., H, M), (..., H, N)


def _two_linears(a: WNLinear, b: WNLinear, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """``a(x), b(x)`` for two layers on the same input, as one product with their weights side by
    side (one pass over ``x`` instead of two; the same function up to float rounding); the layers'
    own calls under the reference implementation, in data-dependent init and when either layer
    has forward hooks (which a fused product would skip)."""
    if (not _IMPL["fused"] or a.ddi_pending or b.ddi_pending or a.bias is None
            or b.bias is None or any(m._forward_hooks or m._forward_pre_hooks for m in (a, b))):
        return a(x, mask=mask), b(x, mask=mask)
    y = F.linear(x, torch.cat([a.weight, b.weight]), torch.cat([a.bias, b.bias]))  # (.., A+B)
    return y.split([a.out_features, b.out_features], -1)


def _pack_steps(mask: Tensor, offsets: set[int]) -> tuple[Tensor, dict[int, Tensor]]:
    """The real steps of ``mask (B, T)`` packed row-major into one axis of ``P`` rows, and for
    each time offset ``o`` the row each packed step's ``t + o`` is (``P`` where that step is
    padded or past the row's ends: the zero a convolution reads there).

    -> index ``(P,)`` long, ``b * T + t`` of each packed step; sources ``{o: (P,) long}`` for
    every nonzero ``o`` in ``offsets`` (offset 0 reads the step itself)."""
    B, T = mask.shape
    index = mask.reshape(-1).nonzero().squeeze(1)  # (P,)
    P = index.shape[0]
    row = torch.full((B * T,), P, dtype=torch.long, device=mask.device)  # (B*T,)
    row[index] = torch.arange(P, device=mask.device)
    row = row.view(B, T)  # (B, T) packed row of each step, P if padded
    sources = {}
    for o in offsets - {0}:
        shifted = torch.full_like(row, P)  # (B, T) the packed row of step t + o
        if o > 0 and o < T:
            shifted[:, : T - o] = row[:, o:]
        elif o < 0 and -o < T:
            shifted[:, -o:] = row[:, : T + o]
        sources[o] = shifted.view(-1).index_select(0, index)  # (P,)
    return index, sources


class TemporalConv(nn.Module):
    """:class:`WNConv1d` over the time axis of each block: ``(B, T, N, C) -> (B, T, N, C_out)``;
    ``forward(x, mask (B, T, N))``: masked steps read as zero padding."""

    def __init__(self, c_in: int, c_out: int, kernel: int, dilation: int, padding: str):
        super().__init__()
        self.conv = WNConv1d(c_in, c_out, kernel, dilation=dilation, padding=padding)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        return self.conv(x, mask=mask, time_axis=1)  # (B, T, N, C_out)


class NeighbourhoodAttention(nn.Module):
    """Section 4.1: per block i, ``q_i = Linear(h_i)``, ``c_i = Linear(h_i)``,
    ``result_i = SoftAttn(q_i, {c_j}, {(xyz_j, h_j)})`` over the real blocks j of the same time
    step (i included), ``output_i = out(concat(h_i, result_i, xyz_i, s_robot))``.

    ``out`` is the layer that combines them: in Module 1 the dilated temporal convolution
    (a Linear across 2 time steps); a :class:`WNLinear` gives section 4.1's Linear literally.
    """

    def __init__(self, dim: int, heads: int, out: nn.Module, separate_queries: bool = False):
        super().__init__()
        self.dim, self.heads = dim, heads
        self.query = WNLinear(dim, dim * heads if separate_queries else dim)
        self.context = WNLinear(dim, dim)
        self.attn = SoftAttention(dim, heads)
        self.out = out

    def forward(
        self, h: Tensor, xyz: Tensor, robot: Tensor, time_mask: Tensor, block_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """h (B, T, N, D), xyz (B, T, N, 3), robot (B, T, N, 2), time_mask (B, T),
        block_mask (B, N) -> output (B, T, N, D_out), weights (B, T, N, H, N)."""
        valid = time_mask[:, :, None] & block_mask[:, None, :]  # (B, T, N)
        x, w = self._conv_input(h, xyz, robot, block_mask[:, None, None, :], valid)
        return self.out(x, valid), w  # (B, T, N, D_out), (B, T, N, H, N)

    def forward_packed(
        self, h: Tensor, xyz: Tensor, robot: Tensor, block_mask: Tensor,
        sources: Sequence[Tensor | None],
    ) -> tuple[Tensor, Tensor]:
        """:meth:`forward` on the real time steps packed along axis 0 (one row per step, ``out``
        a :class:`TemporalConv` whose taps read ``sources``: :meth:`WNConv1d.forward_packed`):
        h (P, N, D), xyz (P, N, 3), robot (P, N, 2), block_mask (P, N) -> output
        (P, N, D_out), weights (P, N, H, N)."""
        x, w = self._conv_input(h, xyz, robot, block_mask[:, None, :], None)
        conv = self.out.conv
        y = conv.forward_packed(x, sources)  # (P, N, D_out)
        # padded blocks get what forward gives them, the convolution of zeros (the bias), so
        # that their embedding, which the context network reads at its padded blocks, stays
        # the same; cheaper than zeroing the wider input
        fill = conv.bias if conv.bias is not None else y.new_zeros(())
        return torch.where(block_mask.unsqueeze(-1), y, fill), w  # (P, N, D_out)

    def _conv_input(
        self, h: Tensor, xyz: Tensor, robot: Tensor, key_mask: Tensor, valid: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """``concat(h_i, result_i, xyz_i, s_robot)`` and the attention weights, for any leading
        axes ``...`` (padded ``B, T`` or packed ``P``): h (..., N, D), xyz (..., N, 3), robot
        (..., N, 2), key_mask (..., 1, N) the real blocks each query reads, valid (..., N) the
        rows data-dependent init counts (None: all) -> (..., N, D+H(3+D)+3+2), (..., N, H, N).
        """
        # (..., N, D) shared by the heads, or (..., N, H*D); (..., N, D)
        q, c = _two_linears(self.query, self.context, h, valid)
        mem = torch.cat([xyz, h], dim=-1)  # (..., N, 3+D)
        if q.shape[-1] == self.dim:
            result, w = _shared_query_attention(
                self.attn, q, c.unsqueeze(-3), mem.unsqueeze(-3), key_mask
            )  # (..., N, H, 3+D), (..., N, H, N)
        else:
            result, w = self.attn(
                _heads(q, self.heads, self.dim), c.unsqueeze(-3), mem.unsqueeze(-3), key_mask
            )  # (..., N, H, 3+D), (..., N, H, N)
        return torch.cat([h, result.flatten(-2), xyz, robot], dim=-1), w


class WNLSTMCell(nn.Module):
    """LSTM cell whose gates are one weight-normalised dense layer on ``concat(x, h)``."""

    def __init__(self, input_size: int, hidden_size: int):
        super().__init__()
        self.gates = WNLinear(input_size + hidden_size, 4 * hidden_size)
        # sigmoid of all four gates in one op, the cell input g doubled: tanh(g) = 2 sig(2g) - 1
        scale = torch.ones(4, hidden_size)
        scale[2] = 2.0
        self.register_buffer("_gate_scale", scale.reshape(-1), persistent=False)  # (4D,)

    def forward(self, x: Tensor | Sequence[Tensor], state: tuple[Tensor, Tensor],
                mask: Tensor | None = None):
        """``x (..., input_size)``, or its pieces along the last axis (concatenated once, with
        ``h``); ``state`` = (h, c), each ``(..., D)``."""
        h, c = state  # (..., D), (..., D)
        pieces = [x] if isinstance(x, Tensor) else list(x)
        z = self.gates(torch.cat([*pieces, h], -1), mask=mask)  # (..., 4D) gates i, f, g, o
        if not _IMPL["fused"]:
            i, f, g, o = z.chunk(4, -1)  # 4 x (..., D)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)  # (..., D)
            h = torch.sigmoid(o) * torch.tanh(c)  # (..., D)
            return h, (h, c)
        i, f, g2, o = torch.sigmoid(z * self._gate_scale).chunk(4, -1)  # 4 x (..., D)
        c = f * c + i * (g2 * 2.0 - 1.0)  # (..., D)
        h = o * fast_tanh(c)  # (..., D)
        return h, (h, c)


# ----------------------------------------------------------------------------------------------
# Module 1: demonstration network


class DemonstrationNetwork(nn.Module):
    """Module 1: 1x1 projection, then per dilation a residual block
    ``h += ReLU(TemporalConv(concat(h', NbrAttn(h'), block_state, robot_state)))`` with
    ``h' = ReLU(h)``.
    """

    def __init__(self, cfg: StackingNetConfig):
        super().__init__()
        D, Hn = cfg.D, cfg.nbr_heads
        self.proj = WNLinear(3, D)  # the 1x1 convolution over block states
        conv_in = D + Hn * (3 + D) + 3 + cfg.robot_dim
        self.blocks = nn.ModuleList(
            NeighbourhoodAttention(
                D,
                Hn,
                TemporalConv(conv_in, D, cfg.conv_kernel, a, cfg.conv_padding),
                cfg.separate_head_queries,
            )
            for a in cfg.dilations
        )

    def forward(self, demo: DemoBatch) -> tuple[Tensor, list[Tensor]]:
        """-> embedding (B, T, N, D), neighbourhood weights per block [(B, T, N, H, N)]."""
        if self._packs(demo):
            return self._forward_packed(demo)
        xyz = demo.blocks  # (B, T, N, 3)
        B, T, N, _ = xyz.shape
        robot = demo.robot[:, :, None, :].expand(B, T, N, demo.robot.shape[-1])  # (B, T, N, 2)
        valid = demo.mask[:, :, None] & demo.block_mask[:, None, :]  # (B, T, N)
        h = self.proj(xyz, mask=valid)  # (B, T, N, D)
        weights = []
        for block in self.blocks:
            hr = F.relu(h)  # (B, T, N, D)
            out, w = block(hr, xyz, robot, demo.mask, demo.block_mask)  # (B, T, N, D), (.., H, N)
            h = h + F.relu(out)  # (B, T, N, D)
            weights.append(w)
        return h, weights

    def _packs(self, demo: DemoBatch) -> bool:
        """Whether :meth:`forward` computes on the real time steps only
        (:meth:`_forward_packed`): under the fused implementation, for a batch with padded
        steps, outside data-dependent init and without forward hooks (both see the padded
        layout)."""
        if not _IMPL["fused"] or bool(demo.mask.all()):
            return False
        return not any(getattr(m, "ddi_pending", False) or m._forward_hooks
                       or m._forward_pre_hooks for m in self.modules())

    def _forward_packed(self, demo: DemoBatch) -> tuple[Tensor, list[Tensor]]:
        """:meth:`forward` on the real time steps packed into one axis: every layer but the
        temporal convolution works on one step at a time, and the convolution's taps read
        their steps by index (:func:`_pack_steps`), so the padded steps (up to half of a
        mixed-length training batch after temporal dropout) cost nothing. The real steps'
        embedding and weights are the padded computation's up to float rounding; at padded
        steps both are zero, where the padded computation leaves values that every later read
        masks."""
        B, T, N, _ = demo.blocks.shape
        convs = [block.out.conv for block in self.blocks]
        index, sources = _pack_steps(demo.mask, {o for c in convs for o in c.tap_offsets()})
        P = index.shape[0]
        xyz = demo.blocks.reshape(B * T, N, 3).index_select(0, index)  # (P, N, 3)
        robot = demo.robot.reshape(B * T, -1).index_select(0, index)  # (P, 2)
        robot = robot[:, None, :].expand(P, N, robot.shape[-1])  # (P, N, 2)
        block_mask = demo.block_mask.index_select(0, index // T)  # (P, N)
        h = self.proj(xyz)  # (P, N, D)
        weights = []
        for block, conv in zip(self.blocks, convs, strict=True):
            taps = [sources.get(o) for o in conv.tap_offsets()]
            out, w = block.forward_packed(F.relu(h), xyz, robot, block_mask, taps)
            h = h + F.relu(out)  # (P, N, D)
            w = w.detach()  # (P, N, H, N)
            weights.append(w.new_zeros(B * T, *w.shape[1:]).index_copy_(0, index, w)
                           .view(B, T, *w.shape[1:]))  # (B, T, N, H, N)
        h = h.new_zeros(B * T, N, h.shape[-1]).index_copy(0, index, h)  # (B*T, N, D)
        return h.view(B, T, N, -1), weights


# ----------------------------------------------------------------------------------------------
# Module 2: context network


class ContextNetwork(nn.Module):
    """Module 2: ``t_lstm`` steps of [temporal attention over the demonstration embedding,
    spatial attention over the current blocks, one LSTM step (per block, own weights per step)],
    then attention with 2 fixed learned queries over the current block positions.

    Observations are processed in groups of ``P`` per demonstration row when ``demo_index``
    lists each row ``P`` times in a row (training: ``pairs_per_demo`` observations per
    demonstration; acting: ``P = 1``): the temporal attention then broadcasts the embedding over
    the group instead of copying it per observation. Step 0's temporal read does not depend on
    the observation (the LSTM state starts at zero, so its query is the query layer's bias): it
    is computed once per demonstration row, and :meth:`first_read` lets an actor compute it once
    per episode (:attr:`DemoEmbedding.first_read`).
    """

    def __init__(self, cfg: StackingNetConfig):
        super().__init__()
        D, H, L = cfg.D, cfg.heads, cfg.t_lstm
        self.D, self.H, self.L = D, H, L
        self.separate = cfg.separate_head_queries
        qd = H * D if cfg.separate_head_queries else D
        self.temporal_query = nn.ModuleList(WNLinear(D, qd) for _ in range(L))
        self.temporal_attn = nn.ModuleList(SoftAttention(D, H) for _ in range(L))
        self.spatial_context = nn.ModuleList(WNLinear(D + H * D, D) for _ in range(L))
        self.spatial_query = nn.ModuleList(WNLinear(D + H * D, qd) for _ in range(L))
        self.spatial_attn = nn.ModuleList(SoftAttention(D, H) for _ in range(L))
        lstm_in = cfg.robot_dim + 3 + H * (H * D + 3) + H * D
        self.cells = nn.ModuleList(WNLSTMCell(lstm_in, D) for _ in range(L))
        self.final_query = nn.Parameter(torch.randn(2, H if cfg.separate_head_queries else 1, D))
        self.final_attn = SoftAttention(D, H)

    def temporal_attention(self, step: int, q: Tensor, hd: Tensor, elem_mask: Tensor) -> Tensor:
        """Weights over demonstration steps, shared by all blocks.

        Logit of (time t, block j) for head k: ``v_k . tanh(q_j + h_in[t, j])`` (current block j
        queries demonstration block j); softmax over all real (t, j); summed over j.
        q (Bd, P, N, H, D) (``P`` observations per demonstration row), hd (Bd, T, N, D),
        elem_mask (Bd, T*N) -> (Bd, P, H, T).
        """
        Bd, T, N, D = hd.shape
        P = q.shape[1]
        v = self.temporal_attn[step].v  # (H, D)
        if not self.separate:  # one shared query: tanh once, all heads in one product
            logits = additive_logits(q[:, :, None, :, 0], hd[:, None], v,
                                     fused=_IMPL["fused"])  # (Bd, P, T, N, H)
            logits = logits.permute(0, 1, 4, 2, 3).reshape(Bd, P, self.H, T * N)
            logits = logits.masked_fill(~elem_mask[:, None, None, :], _NEG)
            a = torch.softmax(logits, -1).view(Bd, P, self.H, T, N)  # (Bd, P, H, T, N)
            return a.sum(-1)  # (Bd, P, H, T)
        empty = hd.new_zeros(Bd, P, T * N, 0)  # (Bd, P, T*N, 0) only the weights are needed
        ws = []
        for k in range(self.H):
            ctx = (q[:, :, None, :, k] + hd[:, None]).reshape(Bd, P, T * N, D)  # q_j + h_tj
            zero_q = hd.new_zeros(Bd, P, 1, D)  # (Bd, P, 1, D) the query is folded into ctx
            _, a = soft_attention(zero_q, ctx, empty, v[k : k + 1],
                                  elem_mask[:, None])  # (Bd, P, 1, T*N)
            ws.append(a)
        a = torch.cat(ws, 2).view(Bd, P, self.H, T, N)  # (Bd, P, H, T, N)
        return a.sum(-1)  # (Bd, P, H, T)

    @staticmethod
    def temporal_read(w: Tensor, hd: Tensor) -> Tensor:
        """Block i reads demonstration block i: w (Bd, P, H, T), hd (Bd, T, N, D) ->
        (Bd, P, N, H*D), one (P*H, T) @ (T, N*D) product per demonstration row."""
        Bd, P, H, T = w.shape
        N, D = hd.shape[2:]
        r = torch.bmm(w.reshape(Bd, P * H, T), hd.reshape(Bd, T, N * D))  # (Bd, P*H, N*D)
        return r.view(Bd, P, H, N, D).transpose(2, 3).reshape(Bd, P, N, H * D)

    def first_read(self, emb: DemoEmbedding) -> tuple[Tensor, Tensor]:
        """Step 0's temporal attention of every embedding row: its query is the query layer's
        output for the zero initial LSTM state, the same for every observation and block.
        -> weights (Bd, 1, H, T), read (Bd, 1, N, H*D)."""
        hd = emb.h  # (Bd, T, N, D)
        Bd, T, N, D = hd.shape
        zero = hd.new_zeros(1, 1, 1, D)  # the initial LSTM output of any block
        q = _heads(self.temporal_query[0](zero), self.H, D)  # (1, 1, 1, H, D)
        elem_mask = (emb.time_mask[:, :, None] & emb.block_mask[:, None, :]).reshape(Bd, T * N)
        w = self.temporal_attention(0, q.expand(Bd, 1, N, self.H, D), hd, elem_mask)
        return w, self.temporal_read(w, hd)  # (Bd, 1, H, T), (Bd, 1, N, H*D)

    def _groups(self, emb: DemoEmbedding, demo_index: Tensor) -> tuple[DemoEmbedding, int]:
        """The embedding rows the observations read, and ``P``: observations per row (see the
        class docstring); an arbitrary ``demo_index`` copies the rows it names, ``P = 1``."""
        Bo, Bd = demo_index.shape[0], emb.h.shape[0]
        dev = demo_index.device
        if Bo % Bd == 0:
            P = Bo // Bd
            grouped = torch.arange(Bd, device=dev).repeat_interleave(P)  # (B_obs,)
            if (P == 1 or _IMPL["fused"]) and torch.equal(demo_index, grouped):
                return emb, P
        rows = DemoEmbedding(emb.h[demo_index], emb.time_mask[demo_index],
                             emb.block_mask[demo_index])  # (B_obs, T, N, D) per observation
        if emb.first_read is not None:
            w0, r0 = emb.first_read
            rows.first_read = (w0[demo_index], r0[demo_index])
        return rows, 1

    def forward(
        self, emb: DemoEmbedding, obs: Observation, demo_index: Tensor
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """-> context embedding (B_obs, 2 + 6H), attention weights by name."""
        D, H = self.D, self.H
        emb, P = self._groups(emb, demo_index)
        hd = emb.h  # (Bd, T, N, D)
        Bd, T, N, _ = hd.shape
        B = Bd * P  # observations
        block = obs.blocks  # (B, N, 3)
        robot = obs.robot[:, None, :].expand(B, N, obs.robot.shape[-1])  # (B, N, 2)
        bmask = emb.block_mask.repeat_interleave(P, 0) if P > 1 else emb.block_mask  # (B, N)
        elem_mask = (emb.time_mask[:, :, None] & emb.block_mask[:, None, :]).reshape(Bd, T * N)
        out = hd.new_zeros(B, N, D)  # (B, N, D) LSTM output
        state = (out, hd.new_zeros(B, N, D))  # 2 x (B, N, D)
        maps: dict[str, Tensor] = {}
        for s in range(self.L):
            x = out if s == 0 else F.relu(out)  # (B, N, D)
            # temporal attention: every block reads the same demonstration steps
            if s == 0 and _IMPL["fused"]:
                w, temp = emb.first_read if emb.first_read is not None else self.first_read(emb)
                w = w.expand(Bd, P, H, T)  # (Bd, P, H, T)
                temp = temp.expand(Bd, P, N, H * D).reshape(B, N, H * D)  # (B, N, H*D)
            else:
                q = _heads(self.temporal_query[s](x, mask=bmask), H, D)  # (B, N, H, D)
                w = self.temporal_attention(s, q.view(Bd, P, N, H, D), hd, elem_mask)
                temp = self.temporal_read(w, hd).view(B, N, H * D)  # (B, N, H*D)
            # spatial attention: each block attends over the current blocks
            x = torch.cat([x, temp], -1)  # (B, N, D + H*D)
            # (B, N, D); (B, N, D) shared by the heads, or (B, N, H*D)
            ctx, q = _two_linears(self.spatial_context[s], self.spatial_query[s], x, bmask)
            mem = torch.cat([block, temp], -1)  # (B, N, 3 + H*D)
            if self.separate:
                spatial, sw = self.spatial_attn[s](
                    _heads(q, H, D), ctx[:, None], mem[:, None], bmask[:, None]
                )  # (B, N, H, 3+H*D), (B, N, H, N)
            else:
                spatial, sw = _shared_query_attention(
                    self.spatial_attn[s], q, ctx[:, None], mem[:, None], bmask[:, None]
                )  # (B, N, H, 3+H*D), (B, N, H, N)
            inp = [robot, block, spatial.flatten(-2), temp]  # (B, N, 5+H(HD+3)+HD) in pieces
            out, state = self.cells[s](inp, state, mask=bmask)  # (B, N, D)
            maps[f"temporal/{s}"] = w.detach().reshape(B, H, T)
            maps[f"spatial/{s}"] = sw.detach()
        if self.separate or not _IMPL["fused"]:
            q = self.final_query.unsqueeze(0).expand(B, 2, H, D)  # (B, 2, H, D) learned queries
            r, fw = self.final_attn(
                q, out[:, None], block[:, None], bmask[:, None]
            )  # (B, 2, H, 3), (B, 2, H, N)
        else:  # the 2 fixed learned queries, each shared by the H heads
            r, fw = _shared_query_attention(
                self.final_attn, self.final_query[:, 0], out[:, None], block[:, None],
                bmask[:, None],
            )  # (B, 2, H, 3), (B, 2, H, N)
        maps["final"] = fw.detach()
        return torch.cat([obs.robot, r.flatten(1)], -1), maps  # (B, 2 + 6H)


# ----------------------------------------------------------------------------------------------
# Module 3 + the policy


class ManipulationNetwork(nn.Module):
    """Module 3: MLP (ReLU) from the context embedding to the action head's outputs."""

    def __init__(self, d_in: int, hidden: Sequence[int], d_out: int):
        super().__init__()
        dims = [d_in, *hidden]
        self.hidden = nn.ModuleList(WNLinear(a, b) for a, b in itertools.pairwise(dims))
        self.head = WNLinear(dims[-1], d_out)

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.hidden:
            x = F.relu(layer(x))  # (B, hidden)
        return self.head(x)  # (B, d_out)


class StackingPolicyNet(nn.Module):
    """The block-stacking policy pi(a | o, d) of section 4 (see module docstring)."""

    def __init__(self, config: StackingNetConfig | None = None):
        super().__init__()
        self.config = cfg = config or StackingNetConfig()
        self.demo_net = DemonstrationNetwork(cfg)
        self.context_net = ContextNetwork(cfg)
        A = cfg.action_dim
        if cfg.action_head == "discrete":
            self.grid = ActionGrid.of(cfg)
            nb = max(cfg.bins)
            flat = [a * nb + j for a, n in enumerate(cfg.bins) for j in range(n)]
            self.register_buffer("bin_centers", self.grid.centers(), persistent=False)  # (A, nb)
            self.register_buffer("bin_slots", torch.tensor(flat), persistent=False)  # (sum bins,)
            d_out = sum(cfg.bins)
        else:
            d_out = A
        self.manip_net = ManipulationNetwork(cfg.context_dim, cfg.hidden, d_out)
        self._maps: dict[str, Tensor] = {}
        if cfg.attention_init_scale != 1.0:
            with torch.no_grad():
                for m in self.modules():
                    if isinstance(m, SoftAttention):
                        m.v.mul_(cfg.attention_init_scale)

    # -- input preprocessing -------------------------------------------------------------------

    def _scaled(self, x: DemoBatch | Observation) -> DemoBatch | Observation:
        """Inputs in network units: positions x ``pos_scale``, gripper state x ``robot_scale``
        (identity, same object, at the defaults)."""
        cfg = self.config
        if cfg.pos_scale == 1.0 and all(r == 1.0 for r in cfg.robot_scale):
            return x
        rs = x.robot.new_tensor(cfg.robot_scale)  # (robot_dim,)
        if isinstance(x, DemoBatch):
            return DemoBatch(x.blocks * cfg.pos_scale, x.robot * rs, x.mask, x.block_mask)
        return Observation(x.blocks * cfg.pos_scale, x.robot * rs)

    # -- demonstration side ------------------------------------------------------------------

    def prepare_demo(
        self,
        demo: DemoBatch,
        generator: torch.Generator | None = None,
        copies: int = 1,
        stage_ends: Sequence[Sequence[int]] | Tensor | None = None,
    ) -> DemoBatch:
        """Frames the configured conditioning shows the network (``copies`` only for "full")."""
        cond = self.config.conditioning
        if cond == "full":
            ends = None
            if self.config.max_frames_per_stage and stage_ends is not None:
                ends = stage_end_frames(stage_ends, demo.mask.device)[0]  # (B, S)
            return downsample(demo, self.config.dropout_p, generator, copies, ends,
                              self.config.max_frames_per_stage)
        if cond == "final_state":
            return final_state(demo)
        if stage_ends is None:
            raise ValueError('conditioning="snapshot" needs stage_ends')
        return snapshot(demo, stage_ends)

    def embed_demo(
        self,
        demo: DemoBatch,
        *,
        generator: torch.Generator | None = None,
        copies: int = 1,
        stage_ends: Sequence[Sequence[int]] | Tensor | None = None,
        select: bool = True,
    ) -> DemoEmbedding:
        """Demonstration network on the frames of ``config.conditioning`` (``copies``
        downsampled copies for "full", one otherwise).

        ``select=False``: ``demo`` already holds the frames to embed (real steps first); then
        ``copies`` says how many copy-major copies it stacks.
        """
        if select:
            demo = self.prepare_demo(demo, generator, copies, stage_ends)
            copies = copies if self.config.conditioning == "full" else 1
        h, weights = self.demo_net(self._scaled(demo))  # (K*B, T', N, D)
        for i, w in enumerate(weights):
            self._maps[f"neighbourhood/{i}"] = w.detach()  # (K*B, T', N, Hn, N)
        return DemoEmbedding(h, demo.mask, demo.block_mask, copies)

    # -- policy --------------------------------------------------------------------------------

    def forward(
        self,
        demo: DemoBatch | DemoEmbedding,
        obs: Observation,
        demo_index: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
        stage_ends: Sequence[Sequence[int]] | Tensor | None = None,
    ) -> Tensor:
        """Action output for each observation: logits (B_obs, A, max_bins) or mean (B_obs, A).

        ``demo``: a raw :class:`DemoBatch` (frames selected per ``config.conditioning``, one
        copy) or
        a :class:`DemoEmbedding`, whose rows ``demo_index`` indexes directly.
        """
        emb = (
            demo
            if isinstance(demo, DemoEmbedding)
            else self.embed_demo(demo, generator=generator, stage_ends=stage_ends)
        )
        if demo_index is None:
            if emb.h.shape[0] != obs.blocks.shape[0]:
                raise ValueError("demo_index is needed when #observations != #demonstrations")
            demo_index = torch.arange(obs.blocks.shape[0], device=obs.blocks.device)
        context, maps = self.context_net(emb, self._scaled(obs), demo_index)  # (B_obs, 2 + 6H)
        self._maps.update(maps)
        y = self.manip_net(context)  # (B_obs, sum(bins)) or (B_obs, A)
        if self.config.action_head == "continuous":
            return y  # (B_obs, A)
        B, A, nb = y.shape[0], self.config.action_dim, self.bin_centers.shape[1]
        logits = y.new_full((B, A * nb), _NEG)  # (B_obs, A*max_bins)
        logits = logits.scatter(1, self.bin_slots.expand(B, -1), y)  # (B_obs, A*max_bins)
        return logits.view(B, A, nb)  # (B_obs, A, max_bins)

    def action_to_bins(self, actions: Tensor) -> Tensor:
        """Continuous actions (B, A) -> index of the nearest bin per dimension (B, A) long
        (:meth:`ActionGrid.to_bins`)."""
        return self.grid.to_bins(actions)

    def loss(self, output: Tensor, target: Tensor, last_grip: Tensor | None = None) -> Tensor:
        """Mean over the batch of the per-dimension losses summed over dimensions:
        cross-entropy (target: bin indices (B, A) long, or actions (B, A) float, binned to the
        nearest bin) or squared error (target: actions (B, A)); with ``grip_loss="logistic"``
        the grip term is the binary cross-entropy of its logit against ``target >= 0``.

        ``last_grip (B,)``: the observations' last grip command; with ``grip_switch_weight`` != 1
        the samples whose grip label switches it weigh that much (weighted mean)."""
        per = self._per_sample_loss(output, target)  # (B,)
        w_switch = self.config.grip_switch_weight
        if last_grip is None or w_switch == 1.0:
            return per.mean()
        grip = target[:, -1] if target.is_floating_point() else None
        if grip is None:  # bin indices: the upper half of the grip bins opens
            grip = target[:, -1].to(per.dtype) - (self.config.bins[-1] - 1) / 2
        switch = (grip >= 0) != (last_grip.to(per.device) >= 0)  # (B,)
        w = torch.where(switch, w_switch, 1.0).to(per.dtype)  # (B,)
        return (w * per).sum() / w.sum()

    def _per_sample_loss(self, output: Tensor, target: Tensor) -> Tensor:
        if self.config.action_head == "continuous":
            if self.config.grip_loss == "logistic":
                l2 = ((output[:, :-1] - target[:, :-1]) ** 2).sum(-1)  # (B,)
                bce = F.binary_cross_entropy_with_logits(
                    output[:, -1], (target[:, -1] >= 0).to(output.dtype), reduction="none"
                )  # (B,)
                return l2 + bce  # (B,)
            return ((output - target) ** 2).sum(-1)  # (B,)
        if target.is_floating_point():
            target = self.action_to_bins(target)  # (B, A)
        B, A, nb = output.shape
        ce = F.cross_entropy(
            output.reshape(B * A, nb), target.reshape(B * A), reduction="none"
        )  # (B*A,)
        return ce.view(B, A).sum(-1)  # (B,)

    def predict(
        self,
        demo: DemoBatch | DemoEmbedding,
        obs: Observation,
        demo_index: Tensor | None = None,
        *,
        copies: int = 1,
        generator: torch.Generator | None = None,
        stage_ends: Sequence[Sequence[int]] | Tensor | None = None,
    ) -> Tensor:
        """Ensemble-averaged prediction: per-dimension bin probabilities (B_obs, A, max_bins)
        or mean (B_obs, A), averaged over the K copies of the embedding (``copies`` when a raw
        demonstration is given)."""
        emb = (
            demo
            if isinstance(demo, DemoEmbedding)
            else self.embed_demo(demo, generator=generator, copies=copies, stage_ends=stage_ends)
        )
        K, Bd = emb.copies, emb.num_demos
        Bo = obs.blocks.shape[0]
        if demo_index is None:
            if Bd != Bo:
                raise ValueError("demo_index is needed when #observations != #demonstrations")
            demo_index = torch.arange(Bo, device=obs.blocks.device)  # (B_obs,)
        shift = torch.arange(K, device=demo_index.device)[:, None] * Bd  # (K, 1)
        index = (shift + demo_index[None, :]).reshape(-1)  # (K*B_obs,) copy-major
        out = self.forward(emb, obs.repeat(K), index)  # (K*B_obs, ...)
        if self.config.action_head == "discrete":
            out = softmax_last(out) if _IMPL["fused"] else out.softmax(-1)  # (K*B_obs, A, nb)
        return out.view(K, Bo, *out.shape[1:]).mean(0)  # (B_obs, ...)

    @torch.no_grad()
    def act(
        self,
        demo: DemoBatch | DemoEmbedding,
        obs: Observation,
        demo_index: Tensor | None = None,
        **kwargs,
    ) -> Tensor:
        """Greedy action (B_obs, A): per dimension the centre of the most probable bin of the
        ensemble-averaged probabilities, or the averaged mean. ``kwargs`` as :meth:`predict`."""
        pred = self.predict(demo, obs, demo_index, **kwargs)
        if self.config.action_head == "continuous":
            if self.config.grip_loss == "logistic":  # logit -> open (+1) / close (-1)
                grip = torch.where(pred[:, -1:] >= 0, 1.0, -1.0).to(pred.dtype)  # (B_obs, 1)
                pred = torch.cat([pred[:, :-1], grip], -1)  # (B_obs, A)
            return pred  # (B_obs, A)
        idx = pred.argmax(-1)  # (B_obs, A)
        return self.bin_centers.gather(1, idx.t()).t()  # (B_obs, A)

    def attention_maps(self) -> dict[str, Tensor]:
        """Attention weights (detached) of the latest passes:

        ``neighbourhood/{i}`` (B_demo, T', N, Hn, N) per residual block (latest embed_demo),
        ``temporal/{s}`` (B_obs, H, T') per LSTM step, ``spatial/{s}`` (B_obs, N, H, N),
        ``final`` (B_obs, 2, H, N) (latest forward).
        """
        return dict(self._maps)


__all__ = [
    "ActionGrid",
    "ContextNetwork",
    "DemoBatch",
    "DemoEmbedding",
    "DemonstrationNetwork",
    "ManipulationNetwork",
    "NeighbourhoodAttention",
    "Observation",
    "StackingNetConfig",
    "StackingPolicyNet",
    "TemporalConv",
    "WNLSTMCell",
    "downsample",
    "final_state",
    "head_representation",
    "select_frames",
    "snapshot",
    "stage_end_frames",
    "temporal_dropout_frames",
    "stage_dropout_frames",
]
