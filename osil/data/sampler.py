"""The paired sampler of section 3.3, shared by every task family.

Each minibatch samples ``batch_tasks`` tasks with replacement; for each task it takes one
demonstration to condition on and ``pairs_per_demo`` observation-action pairs from *another*
demonstration of the same task. The family's model code turns the conditioning demonstrations
into tensors (padding and masking as it needs).

Interface between the data side and the method side:

* ``batch.cond``: list of ``B`` :class:`~osil.data.hdf5.StoredDemo` (the conditioning
  demonstrations);
* ``batch.obs[key]``: ``(B * K, ...)`` observations, ``batch.actions``: ``(B * K, A)``;
* ``batch.demo_index``: ``(B * K,)`` which conditioning demonstration each pair belongs to;
* ``batch.extras[key]``: ``(B * K, ...)`` per-step extras of the pairs (e.g. discretised actions).
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from osil.data.hdf5 import StoredDemo


@dataclass
class PairedBatch:
    tasks: list[str]
    cond: list[StoredDemo]
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    demo_index: np.ndarray
    extras: dict[str, np.ndarray]


class PairedSampler:
    """Samples (demonstration of task t, observation-action pairs of another demo of t).

    Args:
        demos: ``{task: [StoredDemo, ...]}``, at least two demonstrations per task.
        batch_tasks: conditioning demonstrations per batch (tasks drawn with replacement).
        pairs_per_demo: observation-action pairs per conditioning demonstration.
        rng: the generator every random choice is drawn from (or pass one to each
            :meth:`sample` call, as a trainer that owns its generator does).
        step_extras: names of per-step extras (``(T, ...)`` arrays) to gather with the pairs.
        extra: further trajectories per task (e.g. DAgger rollouts labelled by the expert) that
            the pairs may come from; the conditioning demonstration is always from ``demos``.
            Without extras the draws are exactly those of the plain sampler.
        pad: zero-pad observation arrays to a common shape (tasks with different numbers of
            blocks); the padded entries are the method side's to mask.
        obs_keys: the observation keys to gather (default: all of them).
        groups: ``{task: group}`` (any hashable, e.g. the task's number of stages): each batch
            then draws all its tasks from one group, chosen with probability proportional to
            its number of tasks, then tasks uniformly within it. Every task keeps the plain
            sampler's chance ``1 / len(demos)`` at every slot of a batch; only which tasks share
            a batch changes (similar lengths pad less). ``None``: the plain sampler.
    """

    def __init__(
        self,
        demos: Mapping[str, Sequence[StoredDemo]],
        batch_tasks: int,
        pairs_per_demo: int,
        rng: np.random.Generator | None = None,
        step_extras: Sequence[str] = (),
        extra: Mapping[str, Sequence[StoredDemo]] | None = None,
        pad: bool = False,
        obs_keys: Sequence[str] | None = None,
        groups: Mapping[str, Hashable] | None = None,
    ):
        short = [t for t, d in demos.items() if len(d) < 2]
        if short:
            raise ValueError(
                f"tasks {short[:5]} have fewer than 2 demonstrations; the paired sampler needs "
                "two per task (one to condition on, another to imitate): collect more"
            )
        if not demos:
            raise ValueError("no demonstrations to sample from")
        self.demos = demos
        self.tasks = sorted(demos)
        self.batch_tasks = batch_tasks
        self.pairs_per_demo = pairs_per_demo
        self.rng = rng
        self.step_extras = tuple(step_extras)
        self.extra = {t: list(v) for t, v in (extra or {}).items() if len(v)}
        self.pad = pad
        self.obs_keys = tuple(obs_keys) if obs_keys is not None else None
        self.group_members: list[np.ndarray] | None = None  # task indices per group
        self.group_p: np.ndarray | None = None  # a group's chance to fill a batch
        if groups is not None:
            missing = [t for t in self.tasks if t not in groups]
            if missing:
                raise ValueError(f"groups has no group for tasks {missing[:5]}: give every task "
                                 "of demos a group (or pass groups=None)")
            by: dict = {}
            for i, t in enumerate(self.tasks):
                by.setdefault(groups[t], []).append(i)
            order = sorted(by, key=repr)  # a fixed order whatever the mapping's
            self.group_members = [np.asarray(by[g]) for g in order]
            sizes = np.array([len(m) for m in self.group_members], float)
            self.group_p = sizes / sizes.sum()

    def _stack(self, arrays: list[np.ndarray]) -> np.ndarray:
        if not self.pad:
            return np.concatenate(arrays)
        shape = np.max([a.shape for a in arrays], axis=0)
        out = np.zeros((sum(len(a) for a in arrays), *shape[1:]), dtype=arrays[0].dtype)
        row = 0
        for a in arrays:
            out[(slice(row, row + len(a)), *(slice(0, k) for k in a.shape[1:]))] = a
            row += len(a)
        return out

    def sample(self, rng: np.random.Generator | None = None) -> PairedBatch:
        rng = rng if rng is not None else self.rng
        if rng is None:
            raise ValueError("PairedSampler.sample needs a generator: pass rng here or at init")
        B, K = self.batch_tasks, self.pairs_per_demo
        if self.group_members is None:
            task_ids = rng.integers(len(self.tasks), size=B)
        else:
            members = self.group_members[int(rng.choice(len(self.group_members),
                                                        p=self.group_p))]
            task_ids = members[rng.integers(len(members), size=B)]
        tasks, cond, pairs = [], [], []
        for t in task_ids:
            task = self.tasks[t]
            n = len(self.demos[task])
            extra = self.extra.get(task, [])
            i = int(rng.integers(n))
            j = int(rng.integers(n - 1 + len(extra)))
            if j < n - 1:
                other = self.demos[task][j + (j >= i)]  # another demonstration of the task
            else:
                other = extra[j - (n - 1)]
            steps = rng.integers(other.num_steps, size=K)
            tasks.append(task)
            cond.append(self.demos[task][i])
            pairs.append((other, steps))
        keys = self.obs_keys or tuple(pairs[0][0].obs)
        obs = {key: self._stack([d.obs[key][s] for d, s in pairs]) for key in keys}
        actions = np.concatenate([d.actions[s] for d, s in pairs])
        extras = {
            key: self._stack([d.extras[key][s] for d, s in pairs]) for key in self.step_extras
        }
        demo_index = np.repeat(np.arange(B), K)
        return PairedBatch(tasks, cond, obs, actions, demo_index, extras)
