"""From stored block-stacking demonstrations to the network and back to actions.

* :func:`collate_demos` / :func:`collate_obs`: :class:`osil.data.hdf5.StoredDemo` (``obs/block_rel``
  ``(T+1, N, 3)``, ``obs/gripper_state`` ``(T+1, 2)``) -> the network's padded
  :class:`~.network.DemoBatch` / :class:`~.network.Observation`. The block
  axis stays in label order in both (slot i = block i of the layout), so the current state and
  the demonstration are aligned block by block; a batch mixing block counts is padded and masked.
* :class:`PairSampler`: the paired sampling of section 3.3 (tasks with replacement; one
  demonstration to condition on, observation-action pairs from *another* trajectory of the same
  task). Conditioning always uses expert demonstrations; the pairs may also come from DAgger
  rollouts (``extra``).
* :func:`make_batch_fn` / :func:`loss_fn`: what :class:`osil.train.Trainer` needs. The regression
  target is ``actions_clean`` (the demonstrator's noise-free action in the visited state), binned
  for the discrete head. Temporal dropout draws from a generator seeded by the batch, so a resumed
  run sees the same frames.
* :class:`LearnedPolicy`: acts in environments; embeds each conditioning demonstration once
  (``copies`` downsampled copies = the K-ensemble), then every step is one context+manipulation
  forward for all the environments it is given (greedy action; ensembles average the bin
  distributions or the means).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from osil.config import seed_for
from osil.data.hdf5 import StoredDemo
from osil.data.sampler import PairedBatch, PairedSampler
from osil.stacking.data.dataset import (
    BLOCK_KEY,
    DEMO_EXTRAS,
    DEMO_OBS_KEYS,
    ROBOT_KEY,
    TARGET_KEY,
    policy_view,
)
from osil.stacking.learning import network

# ------------------------------------------------------------------------------ collation

def collate_demos(
    demos: Sequence[StoredDemo], num_blocks: int | None = None, device=None
) -> tuple[network.DemoBatch, torch.Tensor]:
    """Pad ``B`` stored demonstrations to ``T = max frames`` and ``N = max blocks``.

    Returns the network's :class:`~.network.DemoBatch` (all ``T+1`` frames of each,
    real frames first) and ``stage_ends (B, S)`` long padded with -1 (frame indices).
    """
    B = len(demos)
    T = max(d.obs[BLOCK_KEY].shape[0] for d in demos)
    n = max(d.obs[BLOCK_KEY].shape[1] for d in demos)
    n = max(n, num_blocks or 0)
    blocks = np.zeros((B, T, n, 3), np.float32)
    robot = np.zeros((B, T, 2), np.float32)
    mask = np.zeros((B, T), bool)
    bmask = np.zeros((B, n), bool)
    S = max(len(d.extras.get("stage_ends", ())) for d in demos)
    ends = np.full((B, max(S, 1)), -1, np.int64)
    for b, d in enumerate(demos):
        x = d.obs[BLOCK_KEY]
        t, k = x.shape[:2]
        blocks[b, :t, :k] = x
        robot[b, :t] = d.obs[ROBOT_KEY]
        mask[b, :t] = True
        bmask[b, :k] = True
        se = np.asarray(d.extras.get("stage_ends", ()), np.int64)
        se = np.minimum(se, t - 1)  # a stage may end at the last frame
        ends[b, : len(se)] = se
        if len(se) == 0:
            ends[b, 0] = t - 1  # no recorded stage end: the final frame
    dev = torch.device(device) if device is not None else torch.device("cpu")
    demo = network.DemoBatch(
        torch.from_numpy(blocks).to(dev), torch.from_numpy(robot).to(dev),
        torch.from_numpy(mask).to(dev), torch.from_numpy(bmask).to(dev),
    )
    return demo, torch.from_numpy(ends).to(dev)


def collate_obs(
    block_rel: Sequence[np.ndarray] | np.ndarray,
    gripper_state: Sequence[np.ndarray] | np.ndarray,
    num_blocks: int,
    device=None,
) -> network.Observation:
    """Current states (each ``(n_i, 3)`` blocks, ``(2,)`` gripper) padded to ``num_blocks``
    slots (the padded slots are masked by their demonstration's block mask)."""
    B = len(block_rel)
    blocks = np.zeros((B, num_blocks, 3), np.float32)
    for i, x in enumerate(block_rel):
        blocks[i, : len(x)] = x
    robot = np.asarray(np.stack(gripper_state), np.float32).reshape(B, 2)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    return network.Observation(torch.from_numpy(blocks).to(dev), torch.from_numpy(robot).to(dev))


# ------------------------------------------------------------------------------ sampling

# How a batch's tasks are drawn: "none" = uniformly with replacement (the paper's sampler);
# "stages" = all from tasks of one number of stages (osil.data.sampler.PairedSampler's groups):
# a batch pads its demonstrations to the longest, and the length of a demonstration grows with
# its stages (~50-65 control steps each), so batches of one stage count pad little.
GROUPINGS = ("none", "stages")


class PairSampler(PairedSampler):
    """Section 3.3's paired sampler with the stacking defaults: pairs may also come from extra
    (DAgger) trajectories, block counts are zero-padded, and only what the network reads is
    gathered. The conditioning demonstration is always an expert one; the draws are those of
    :class:`osil.data.sampler.PairedSampler`. Call ``sample(rng)`` with the trainer's generator.
    ``grouping="stages"``: each batch's tasks share their number of stages (:data:`GROUPINGS`).
    """

    def __init__(
        self,
        demos: Mapping[str, Sequence[StoredDemo]],
        batch_tasks: int,
        pairs_per_demo: int,
        extra: Mapping[str, Sequence[StoredDemo]] | None = None,
        step_extras: Sequence[str] = (TARGET_KEY,),
        grouping: str = "none",
    ):
        if grouping not in GROUPINGS:
            raise ValueError(f"unknown batch grouping {grouping!r}: choose one of {GROUPINGS}")
        groups = None
        if grouping == "stages":
            from osil.stacking.world.layouts import Layout

            groups = {t: Layout.parse(t.replace("_", " ")).num_stages for t in demos}
        super().__init__(demos, batch_tasks, pairs_per_demo, step_extras=step_extras,
                         extra=extra, pad=True, obs_keys=DEMO_OBS_KEYS, groups=groups)


@dataclass
class TrainBatch:
    demo: network.DemoBatch
    stage_ends: torch.Tensor
    obs: network.Observation
    demo_index: torch.Tensor
    target: torch.Tensor  # (B_obs, 4) float: noise-free actions
    seed: int  # temporal dropout generator seed

    def to(self, device) -> TrainBatch:
        d = self.demo
        return TrainBatch(
            network.DemoBatch(d.blocks.to(device), d.robot.to(device), d.mask.to(device),
                   d.block_mask.to(device)),
            self.stage_ends.to(device),
            network.Observation(self.obs.blocks.to(device), self.obs.robot.to(device)),
            self.demo_index.to(device), self.target.to(device), self.seed,
        )


def to_train_batch(batch: PairedBatch, seed: int) -> TrainBatch:
    demo, ends = collate_demos(batch.cond)
    n = demo.blocks.shape[2]
    obs = collate_obs(batch.obs[BLOCK_KEY], batch.obs[ROBOT_KEY], n)
    target = batch.extras.get(TARGET_KEY, batch.actions)
    return TrainBatch(demo, ends, obs, torch.from_numpy(batch.demo_index).long(),
                      torch.from_numpy(np.asarray(target, np.float32)), seed)


def make_batch_fn(sampler: PairSampler):
    """``batch_fn(rng)`` for :class:`osil.train.Trainer` (draws everything from ``rng``).

    Pairs of one batch mix block counts across tasks: observations of different tasks are
    concatenated after padding per task.
    """

    def batch_fn(rng: np.random.Generator) -> TrainBatch:
        b = sampler.sample(rng)
        return to_train_batch(b, int(rng.integers(2**62)))

    return batch_fn


def loss_fn(model: network.StackingPolicyNet, batch: TrainBatch) -> torch.Tensor:
    """The head's loss (CE over bins of the clean action, or l2) on one batch; the
    observations' last grip command goes along for ``grip_switch_weight``."""
    dev = next(model.parameters()).device
    batch = batch.to(dev)
    g = torch.Generator().manual_seed(batch.seed)  # CPU generator: device-independent frames
    out = model(batch.demo, batch.obs, batch.demo_index, generator=g,
                stage_ends=batch.stage_ends)
    return model.loss(out, batch.target, last_grip=batch.obs.robot[:, 1])


# ------------------------------------------------------------------------------ acting

@torch.no_grad()
def embed_each(net: network.StackingPolicyNet, demos: Sequence[StoredDemo], copies: int,
               seeds: Sequence[int], device=None) -> network.DemoEmbedding:
    """The demonstration embeddings of ``demos``, each computed on its own (unpadded) with its
    ``copies`` downsamplings drawn from a generator seeded by its own seed, then stacked
    copy-major (row ``k*B + b``) and padded to the most frames and blocks among them.

    One demonstration's embedding therefore depends on that demonstration and its seed alone,
    never on which other episodes share a worker or a lockstep batch: an evaluation gives the
    same episodes whatever its number of workers or ``batch_envs``.
    """
    parts = []
    for d, s in zip(demos, seeds):
        demo, ends = collate_demos([d], device=device)
        g = torch.Generator().manual_seed(int(s))  # CPU generator: device-independent frames
        parts.append(net.embed_demo(demo, generator=g, copies=copies, stage_ends=ends))
    K, B = parts[0].copies, len(parts)
    T = max(p.h.shape[1] for p in parts)
    n = max(p.h.shape[2] for p in parts)
    h = parts[0].h.new_zeros((K * B, T, n, parts[0].h.shape[3]))  # (K*B, T', N, D)
    time_mask = torch.zeros((K * B, T), dtype=torch.bool, device=h.device)  # (K*B, T')
    block_mask = torch.zeros((K * B, n), dtype=torch.bool, device=h.device)  # (K*B, N)
    for b, p in enumerate(parts):
        t, k = p.h.shape[1:3]
        rows = torch.arange(K, device=h.device) * B + b  # (K,) this demonstration's rows
        h[rows, :t, :k] = p.h
        time_mask[rows, :t] = p.time_mask
        block_mask[rows, :k] = p.block_mask
    return network.DemoEmbedding(h, time_mask, block_mask, K)


# The l2 head acts in float64 and rounds its action to float32 at the end. A batched forward's
# float32 rounding depends on the batch around a row (how many rows a matrix product has, how
# far the frames are padded): measured up to 2.6e-4 on an l2 action within an episode between 1
# and 8 environments in lockstep, which moves that episode; in float64 the differences are
# ~1e-15, below float32's resolution. The discrete head's greedy bin absorbs float32 rounding
# (tested across batching) and keeps float32: float64 acting costs ~1.8x policy time at the
# paper's network (benchmarks/stacking_policy.py).
ACT_DTYPE = {"continuous": torch.float64, "discrete": torch.float32}


class LearnedPolicy:
    """Greedy policy of a trained network, conditioned on one demonstration per environment.

    Args:
        net: the trained :class:`~.network.StackingPolicyNet` (put in eval mode).
        demos: the conditioning demonstrations (one per environment slot).
        copies: ensemble size K for temporal dropout ("full" conditioning; 1 otherwise).
        seed: seeds the K downsamplings of slot i with ``seed_for(seed, "slot", i)``, unless
            ``seeds`` gives each slot's seed (the evaluation passes one per episode).
        act_dtype: the precision of the per-step forward (None: :data:`ACT_DTYPE` of the head:
            float64 for l2, so that batching cannot change an action; float32 for the discrete
            head). The embedding is computed in the network's own.

    :meth:`act` takes the observations of any subset of the slots and returns their actions
    from ONE forward pass; the demonstration embeddings are computed once, here, each on its own
    (:func:`embed_each`), then padded to the longest demonstration and the most blocks; each
    :meth:`act` reads only the frames and blocks that its slots' demonstrations use (padding
    carries weight 0, so the actions are those of the padded pass, up to float rounding): an
    evaluation mixes 2- and 10-block tasks and 1- and 2-stage demonstrations.
    """

    def __init__(self, net: network.StackingPolicyNet, demos: Sequence[StoredDemo],
                 copies: int = 10,
                 seed: int = 0, seeds: Sequence[int] | None = None,
                 act_dtype: torch.dtype | None = None):
        self.net = net.eval()
        self.device = next(net.parameters()).device
        if seeds is None:
            seeds = [seed_for(seed, "slot", i) for i in range(len(demos))]
        if not len(demos):
            raise ValueError("LearnedPolicy needs at least one demonstration to condition on")
        if len(seeds) != len(demos):
            raise ValueError(f"{len(seeds)} seeds for {len(demos)} demonstrations: pass one "
                             "seed per demonstration slot")
        e = embed_each(net, demos, copies, seeds, self.device)  # exact per demonstration
        self.act_dtype = act_dtype = act_dtype or ACT_DTYPE[net.config.action_head]
        # the network of the per-step passes, in ``act_dtype`` (its attention maps are the
        # last step's)
        self.acting_net = (net if act_dtype == next(net.parameters()).dtype
                         else copy.deepcopy(net).to(act_dtype).eval())
        self.embedding = network.DemoEmbedding(e.h.to(act_dtype), e.time_mask, e.block_mask,
                                               e.copies)
        # the context network's step-0 read depends on the embedding alone: once per episode
        with torch.no_grad():
            self.embedding.first_read = self.acting_net.context_net.first_read(self.embedding)
        self.num_blocks = self.embedding.h.shape[2]
        e = self.embedding
        # per embedding row: 1 + the last real frame / block (what a slot's pass must keep)
        self._frames = _extent(e.time_mask)  # (K*B,)
        self._blocks = _extent(e.block_mask)  # (K*B,)

    def __len__(self) -> int:
        return self.embedding.num_demos

    @torch.no_grad()
    def act(self, observations: Sequence[Mapping[str, np.ndarray]],
            index: Sequence[int] | None = None) -> np.ndarray:
        """Actions ``(len(observations), 4)`` float32; ``index[i]``: the demonstration slot of
        observation i (default: 0..n-1)."""
        if index is None:
            index = range(len(observations))
        di = torch.as_tensor(list(index), dtype=torch.long, device=self.device)
        e = self.embedding
        rows = (torch.arange(e.copies, device=self.device)[:, None] * len(self)
                + di[None, :]).reshape(-1)  # (K*n,) the embedding rows these slots read
        t, nb = int(self._frames[rows].max()), int(self._blocks[rows].max())
        emb = e.crop(t, nb)  # (K*B, t, nb, D) views: only what these slots use
        too_many = [i for i, o in enumerate(observations) if len(o[BLOCK_KEY]) > nb]
        if too_many:
            i = too_many[0]
            raise ValueError(f"observation {i} has {len(observations[i][BLOCK_KEY])} blocks but "
                             f"the demonstrations of these slots have at most {nb}: pass each "
                             "observation with the slot (index) of its own demonstration")
        obs = collate_obs([o[BLOCK_KEY] for o in observations],
                          [o[ROBOT_KEY] for o in observations], nb, self.device)
        obs = network.Observation(obs.blocks.to(self.act_dtype), obs.robot.to(self.act_dtype))
        a = self.acting_net.act(emb, obs, di)  # (n, 4)
        return np.clip(a.cpu().numpy().astype(np.float32), -1.0, 1.0)


def _extent(mask: torch.Tensor) -> torch.Tensor:
    """``(R, L)`` bool -> ``(R,)`` 1 + the index of each row's last True (0 for none)."""
    pos = torch.arange(1, mask.shape[1] + 1, device=mask.device)  # (L,)
    return (mask * pos).amax(1)  # (R,)


def build_net(config: network.StackingNetConfig, demos: Mapping[str, Sequence[StoredDemo]],
              seed: int, batch_tasks: int = 8, pairs_per_demo: int = 8
              ) -> network.StackingPolicyNet:
    """A fresh network with the data-dependent weight-norm init on one training batch."""
    from osil.nn.weightnorm import data_dependent_init

    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = network.StackingPolicyNet(config)
    rng = np.random.default_rng(seed)
    batch = make_batch_fn(PairSampler(demos, batch_tasks, pairs_per_demo))(rng)
    g = torch.Generator().manual_seed(seed)
    data_dependent_init(net, batch.demo, batch.obs, batch.demo_index, generator=g,
                        stage_ends=batch.stage_ends)
    return net


__all__ = [
    "DEMO_EXTRAS", "DEMO_OBS_KEYS", "LearnedPolicy", "PairSampler", "TrainBatch", "build_net",
    "embed_each",
    "collate_demos", "collate_obs", "loss_fn", "make_batch_fn", "policy_view", "to_train_batch",
]
