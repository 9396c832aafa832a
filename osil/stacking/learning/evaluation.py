"""Batched evaluation of block-stacking policies (section 5.1, appendix B.4 and B.5).

* Episodes: per task, ``episodes_per_task`` configurations, episode ``e`` conditioned on held-out
  demonstration ``e mod n`` of the task and started from a placement seeded by
  ``seed_for(seed, task, e, start_stage)``. Everything random in an episode derives from that
  episode seed alone: the placement, a learned policy's temporal-dropout downsamplings of its
  demonstration (``seed_for(ensemble seed, "episode", episode seed)``), the demonstrator's noise,
  DAgger's expert mixing. So the number of workers and ``batch_envs`` change speed, never the
  episodes (tested for both heads; a batched forward rounds differently with the batch around
  a row, so the l2 head acts in float64, ``policy.ACT_DTYPE``, and the discrete head's greedy
  bin absorbs float32 rounding).
* Lockstep: the episodes run in :func:`.lockstep.run_lockstep`, the one episode loop.
* Workers: the episode list is dealt round-robin into one chunk per worker, run by the
  executor (:func:`osil.executor.run_jobs`: a local spawn pool, or Ray); policies travel as
  picklable specs (:class:`NetSpec`, :class:`ScriptedSpec`, :class:`ZeroSpec`), once per call
  (Ray's object store) beside the chunks.
* Every episode's outcome class is kept (``osil.stacking.world.outcomes.Outcome`` values: success,
  recoverable failure (timed out), manipulation failure, wrong move); :func:`success_table`
  groups by split and number of stages with episode counts and 95% Wilson intervals.
* Stage-wise evaluation (appendix B.5, Figure 7): :func:`evaluate_stagewise` resets to the start
  of stage ``k`` (``start_stage=k``: the first ``k`` stackings done) and runs for at most one
  stage (``steps_per_stage`` steps); success = stage ``k+1`` completed. :class:`StagewiseCallback`
  runs it during training for the learning curves.
* Time limit: an episode spec carries ``steps_per_stage`` (:func:`make_episodes`; default the
  environment's ``STEPS_PER_STAGE``; ``StackingConfig.eval_steps_per_stage``; docs/methods.md).
"""

from __future__ import annotations

import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from osil.data.hdf5 import StoredDemo
from osil.executor import run_jobs
from osil.nn import set_torch_threads
from osil.stacking.data.dataset import layout_of, seed_for
from osil.stacking.learning import lockstep
from osil.stats import Rate
from osil.train import Callback

# What identifies one episode across evaluations of the same episode list.
EPISODE_KEY = ("task", "episode", "start_stage")


# ------------------------------------------------------------------------------ policy specs

@dataclass
class NetSpec:
    """A trained network (config + CPU state dict), acted greedily with a ``copies`` ensemble."""

    config: Any
    state: dict
    copies: int = 10
    seed: int = 0
    device: str = "cpu"

    @classmethod
    def from_net(cls, net, copies: int = 10, seed: int = 0, device: str = "cpu") -> NetSpec:
        state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        return cls(net.config, state, copies, seed, device)

    def build(self):
        from osil.stacking.learning.network import StackingPolicyNet

        net = StackingPolicyNet(self.config)
        net.load_state_dict(self.state)
        return net.to(self.device).eval()

    def actor(self, episodes: list[dict]) -> lockstep.Actor:
        return _NetActor(self, episodes)


@dataclass
class ScriptedSpec:
    """The scripted demonstrator (the paper's "Demo" policy), with injected noise."""

    noise_std: float = 0.0

    def actor(self, episodes: list[dict]) -> lockstep.Actor:
        return _ScriptedActor(self.noise_std)


@dataclass
class ZeroSpec:
    """A do-nothing policy (zero motion, gripper open): times out, a recoverable failure."""

    def actor(self, episodes: list[dict]) -> lockstep.Actor:
        return lockstep.Actor()


class _NetActor(lockstep.Actor):
    """The learned policy of a :class:`NetSpec` (``policy``: its
    :class:`~.policy.LearnedPolicy`, one demonstration slot per episode)."""

    def __init__(self, spec: NetSpec, episodes: list[dict]):
        from osil.stacking.learning.policy import LearnedPolicy

        # each episode's downsamplings from (spec seed, episode seed) alone: the same whatever
        # chunk, worker or lockstep batch the episode lands in
        self.policy = LearnedPolicy(spec.build(), [ep["demo"] for ep in episodes],
                                    copies=spec.copies,
                                    seeds=[seed_for(spec.seed, "episode", int(ep["seed"]))
                                           for ep in episodes])

    def act(self, slots, episodes, observations):
        return self.policy.act(observations, episodes)


class _ScriptedActor(lockstep.Actor):
    def __init__(self, noise_std: float):
        self.noise_std = noise_std
        self.policies: dict[int, Any] = {}

    def begin(self, slot, e, env, episode):
        from osil.stacking.world.demonstrator import ScriptedPolicy

        rng = np.random.default_rng(seed_for(episode["seed"], "noise"))
        self.policies[slot] = ScriptedPolicy.for_env(env, noise_std=self.noise_std, rng=rng)

    def act(self, slots, episodes, observations):
        return np.stack([self.policies[s](o) for s, o in zip(slots, observations)])


def _run_job(job: dict, shared: dict) -> tuple[list[dict], dict]:
    """Worker: one chunk of episodes with the call's actor (``shared``: spec and labeller)."""
    set_torch_threads(job.get("threads", 1))
    actor = shared["spec"].actor(job["episodes"])
    return lockstep.run_lockstep(actor, job["episodes"], job["batch_envs"],
                                 job.get("record", False), shared.get("labeller"),
                                 job.get("expert_beta", 0.0))


def run_episodes(spec, episodes: list[dict], *, workers: int = 1, batch_envs: int = 16,
                 record: bool = False, progress: bool = False, threads: int = 1,
                 labeller=None, expert_beta: float = 0.0,
                 ) -> tuple[pd.DataFrame | list[dict], dict]:
    """Run ``episodes`` with the policy ``spec`` over ``workers`` processes (round-robin chunks;
    results in episode order). Returns (rows, summed timing stats incl. ``wall_s``)."""
    tic = time.perf_counter()
    n = len(episodes)
    chunks = max(1, min(n, workers))
    # Round-robin chunks: every worker gets the same mix of short and long tasks (the list is
    # sorted by task, so contiguous chunks left one worker with all the long episodes).
    order = [list(range(i, n, chunks)) for i in range(chunks)]
    jobs = [{"episodes": [episodes[i] for i in idx], "batch_envs": batch_envs,
             "record": record, "threads": threads, "expert_beta": expert_beta}
            for idx in order if idx]
    shared = {"spec": spec, "labeller": labeller}
    if workers <= 1:
        torch_threads = torch.get_num_threads()
        results = [_run_job(j, shared) for j in jobs]
        torch.set_num_threads(torch_threads)
    else:
        results = run_jobs(_run_job, jobs, workers, progress, shared=shared)
    rows = [None] * n
    for idx, (chunk, _) in zip(order, results):
        for i, r in zip(idx, chunk):
            rows[i] = r  # back in episode order
    stats = {k: sum(s[k] for _, s in results) for k in ("policy_s", "env_s", "steps", "calls")}
    stats["wall_s"] = time.perf_counter() - tic
    stats["episodes"] = n
    return rows, stats


# Episodes per resumable part of a long run (:func:`run_episodes_in_parts`): a killed
# evaluation loses at most one part; at 16 environments per worker a part of 256 keeps the
# lockstep batches full for all but its last few episodes.
PART_EPISODES = 256


def run_episodes_in_parts(spec, episodes: list[dict], parts_dir: str | Path | None,
                          part_episodes: int | None = None, **kwargs
                          ) -> tuple[list[dict], dict]:
    """:func:`run_episodes` in parts of ``part_episodes`` episodes, each saved (checked pickle)
    under ``parts_dir`` as it finishes and reused on a rerun: a killed run resumes where it
    stopped. The rows are those of one call (every episode depends on its own seed alone), so
    the part size (default :data:`PART_EPISODES`) changes only what a kill loses.
    ``parts_dir=None``: one call, nothing saved.
    The caller removes ``parts_dir`` once it has stored the whole result."""
    from osil.io import load_pickle, save_pickle

    if parts_dir is None:
        return run_episodes(spec, episodes, **kwargs)
    part_episodes = part_episodes or PART_EPISODES
    parts_dir = Path(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    stats: dict = {"policy_s": 0.0, "env_s": 0.0, "steps": 0, "calls": 0, "wall_s": 0.0}
    for i, start in enumerate(range(0, len(episodes), part_episodes)):
        path = parts_dir / f"part_{i:05d}_of_{part_episodes}.pkl"
        if path.exists():
            rows += load_pickle(path)
            continue
        part, st = run_episodes(spec, episodes[start:start + part_episodes], **kwargs)
        save_pickle(path, part)
        rows += part
        for k in stats:
            stats[k] += st.get(k, 0)
    stats["episodes"] = len(episodes)
    return rows, stats


# ------------------------------------------------------------------------------ evaluations

def make_episodes(
    demos: Mapping[str, Sequence[StoredDemo]],
    episodes_per_task: int | Mapping[str, int],
    seed: int,
    split_of: Mapping[str, str] | None = None,
    start_stages: str | int = 0,
    one_stage: bool = False,
    steps_per_stage: int | None = None,
    freeze_steps: int = 0,
) -> list[dict]:
    """Episode specs: per task ``episodes_per_task`` configurations (an int, or one count per
    task), episode ``e`` conditioned on demonstration ``e mod n``. ``start_stages="all"``: one
    set per stage start ``k``. An episode's seed depends on its task, ``e`` and ``k`` only.
    ``steps_per_stage``: the time limit per stage of every episode (an int >= 1; None: the
    environment's ``STEPS_PER_STAGE``), kept in the spec and so in its result row;
    ``freeze_steps``: end an episode frozen for that many steps as its time-out (0: never;
    :mod:`.lockstep`), likewise kept."""
    from osil.stacking.world.task import OUTCOME_CHECK_EVERY, STEPS_PER_STAGE
    from osil.validate import check_int

    sps = STEPS_PER_STAGE if steps_per_stage is None else check_int(
        "steps_per_stage", steps_per_stage, min=1)
    freeze_steps = check_int("freeze_steps", freeze_steps, min=0)
    if 0 < freeze_steps < OUTCOME_CHECK_EVERY:
        # the task checks for success every OUTCOME_CHECK_EVERY steps: a shorter stop could
        # cut a settled success before its check
        raise ValueError(f"freeze_steps must be 0 (off) or >= {OUTCOME_CHECK_EVERY}, the "
                         f"steps between the task's success checks; got {freeze_steps}")
    out = []
    for task in sorted(demos):
        lay = layout_of(task)
        ks = range(lay.num_stages) if start_stages == "all" else [int(start_stages)]
        count = (episodes_per_task if isinstance(episodes_per_task, int)
                 else int(episodes_per_task.get(task, 0)))
        for k in ks:
            for e in range(count):
                d = demos[task][e % len(demos[task])]
                out.append({
                    "task": task, "layout": str(lay), "stages": lay.num_stages,
                    "blocks": lay.num_blocks, "split": (split_of or {}).get(task, "train"),
                    "episode": e, "demo": d, "demo_slot": e % len(demos[task]),
                    "seed": seed_for(seed, task, e, k), "start_stage": k,
                    "stage": k + 1, "one_stage": bool(one_stage),
                    "steps_per_stage": sps, "freeze_steps": freeze_steps,
                })
    return out


def episodes_per_cell(tasks: Sequence[str], per_task: int, min_per_cell: int,
                      split_of: Mapping[str, str] | None = None) -> dict[str, int]:
    """Episodes per task so that every cell (split x number of stages) gets at least
    ``min_per_cell``: ``max(per_task, ceil(min_per_cell / tasks in the cell))`` each."""
    cell_of = {t: ((split_of or {}).get(t, "train"), layout_of(t).num_stages) for t in tasks}
    size: dict = {}
    for c in cell_of.values():
        size[c] = size.get(c, 0) + 1
    return {t: max(per_task, -(-min_per_cell // size[c])) for t, c in sorted(cell_of.items())}


def stagewise_episodes(demos: Mapping[str, Sequence[StoredDemo]], per_stage: int, seed: int,
                       steps_per_stage: int | None = None, freeze_steps: int = 0
                       ) -> list[dict]:
    """One-stage episode specs: for each stage index ``k+1``, ``per_stage`` episodes spread
    round-robin over the tasks (sorted) that have that stage; the ``j``-th episode of a task at
    that stage is :func:`make_episodes`'s episode ``j`` (same seed and demonstration)."""
    by_stage: dict[int, list[str]] = {}
    for task in sorted(demos):
        for k in range(layout_of(task).num_stages):
            by_stage.setdefault(k, []).append(task)
    counts: dict[tuple[str, int], int] = {}
    for k, tasks in by_stage.items():
        for i in range(per_stage):
            key = (tasks[i % len(tasks)], k)
            counts[key] = counts.get(key, 0) + 1
    out = []
    for ep in make_episodes(demos, per_stage, seed, start_stages="all", one_stage=True,
                            steps_per_stage=steps_per_stage, freeze_steps=freeze_steps):
        if ep["episode"] < counts.get((ep["task"], ep["start_stage"]), 0):
            out.append(ep)
    return out


def probe_episodes(demos: Mapping[str, Sequence[StoredDemo]], split_of: Mapping[str, str],
                   per_cell: int, seed: int, steps_per_stage: int | None = None,
                   freeze_steps: int = 0) -> list[dict]:
    """Full-task episode specs of a fixed probe: ``per_cell`` episodes per cell (split x number
    of stages), spread round-robin over the cell's tasks (sorted); the ``j``-th episode of a task
    is :func:`make_episodes`'s episode ``j`` with this ``seed`` (so, with the final evaluation's
    seed, the probe is the first episodes of that evaluation)."""
    cells: dict[tuple, list[str]] = {}
    for task in sorted(demos):
        cells.setdefault((split_of.get(task, "train"), layout_of(task).num_stages),
                         []).append(task)
    counts: dict[str, int] = {}
    for tasks in cells.values():
        for i in range(per_cell):
            counts[tasks[i % len(tasks)]] = counts.get(tasks[i % len(tasks)], 0) + 1
    return make_episodes(demos, counts, seed, split_of, steps_per_stage=steps_per_stage,
                         freeze_steps=freeze_steps)


def evaluate(spec, demos: Mapping[str, Sequence[StoredDemo]],
             episodes_per_task: int | Mapping[str, int], seed: int,
             split_of: Mapping[str, str] | None = None, *, workers: int = 1,
             batch_envs: int = 16, progress: bool = False,
             parts_dir: str | Path | None = None,
             steps_per_stage: int | None = None, freeze_steps: int = 0) -> pd.DataFrame:
    """Full-episode evaluation: one row per episode (task, split, stages, outcome, success, ...);
    ``episodes_per_task``: an int or one count per task (:func:`episodes_per_cell`).
    ``parts_dir``: save the episodes in parts there as they finish and resume from them
    (:func:`run_episodes_in_parts`). ``steps_per_stage``, ``freeze_steps``: the time limit
    and the frozen-episode stop (:func:`make_episodes`)."""
    eps = make_episodes(demos, episodes_per_task, seed, split_of,
                        steps_per_stage=steps_per_stage, freeze_steps=freeze_steps)
    rows, stats = run_episodes_in_parts(spec, eps, parts_dir, workers=workers,
                                        batch_envs=batch_envs, progress=progress)
    df = pd.DataFrame(rows)
    df.attrs["stats"] = stats
    return df


def evaluate_stagewise(spec, demos: Mapping[str, Sequence[StoredDemo]],
                       episodes_per_stage: int, seed: int, *, workers: int = 1,
                       batch_envs: int = 16, max_stage: int | None = None,
                       record: bool = False, per_stage: int | None = None,
                       steps_per_stage: int | None = None, freeze_steps: int = 0
                       ) -> pd.DataFrame:
    """Appendix B.5: for every task and stage ``k+1`` (``k`` stackings pre-built), run one stage
    (at most ``steps_per_stage`` steps, :func:`make_episodes`) from ``episodes_per_stage``
    configurations; ``success`` = that stage completed. ``per_stage``: instead, that many
    episodes per stage index spread over the tasks (:func:`stagewise_episodes`)."""
    if per_stage:
        eps = stagewise_episodes(demos, per_stage, seed, steps_per_stage, freeze_steps)
    else:
        eps = make_episodes(demos, episodes_per_stage, seed, start_stages="all", one_stage=True,
                            steps_per_stage=steps_per_stage, freeze_steps=freeze_steps)
    if max_stage is not None:
        eps = [e for e in eps if e["stage"] <= max_stage]
    rows, stats = run_episodes(spec, eps, workers=workers, batch_envs=batch_envs, record=record)
    df = pd.DataFrame(rows)
    df.attrs["stats"] = stats
    return df


def success_table(df: pd.DataFrame, by: Sequence[str] = ("split", "stages")) -> pd.DataFrame:
    """Success per group: rate, 95% Wilson interval, episode count (osil.stats.Rate)."""
    rows = []
    for key, g in df.groupby(list(by)):
        key = key if isinstance(key, tuple) else (key,)
        rows.append({**dict(zip(by, key)), **Rate(int(g["success"].sum()), len(g)).as_dict()})
    return pd.DataFrame(rows).set_index(list(by))


def outcome_breakdown(df: pd.DataFrame, by: str = "stages") -> pd.DataFrame:
    """Percent of episodes per outcome class (appendix B.4, Tables 7-11)."""
    from osil.stacking.data.dataset import breakdown_by

    return breakdown_by(df, by)


# ------------------------------------------------------------------------------ learning curves

class StagewiseCallback(Callback):
    """Every ``every`` epochs, stage-wise success (B.5) on training tasks and demonstrations,
    added to the epoch's row as ``stage{s}_success`` and ``stagewise_success`` (all stages).

    The episodes are evaluated only: DAgger's states come from whole-episode rollouts
    (:mod:`.dagger`), not from these stage-wise trajectories as in the paper's B.5
    (a documented deviation).
    """

    def __init__(self, demos: Mapping[str, Sequence[StoredDemo]], every: int,
                 episodes_per_stage: int, seed: int, *, copies: int = 10, workers: int = 1,
                 batch_envs: int = 16, max_stage: int | None = None,
                 per_stage: int | None = None, steps_per_stage: int | None = None,
                 freeze_steps: int = 0):
        self.demos, self.every, self.episodes = demos, max(1, every), episodes_per_stage
        self.seed, self.copies, self.workers = seed, copies, workers
        self.batch_envs, self.max_stage, self.per_stage = batch_envs, max_stage, per_stage
        self.steps_per_stage, self.freeze_steps = steps_per_stage, freeze_steps

    def on_epoch_end(self, trainer, row: dict) -> None:
        if row["epoch"] % self.every:
            return
        spec = NetSpec.from_net(trainer.eval_model, self.copies,
                                seed_for(self.seed, row["epoch"]))
        df = evaluate_stagewise(spec, self.demos, self.episodes,
                                seed_for(self.seed, "stagewise", row["epoch"]),
                                workers=self.workers, batch_envs=self.batch_envs,
                                max_stage=self.max_stage, per_stage=self.per_stage,
                                steps_per_stage=self.steps_per_stage,
                                freeze_steps=self.freeze_steps)
        trainer.model.train()
        for stage, g in df.groupby("stage"):
            row[f"stage{stage}_success"] = float(g["success"].mean())
            row[f"stage{stage}_episodes"] = len(g)
        row["stagewise_success"] = float(df["success"].mean())


class ProbeCallback(Callback):
    """Every ``every`` epochs, full-task success of the acting weights on a fixed probe
    (:func:`probe_episodes`: the same episodes and the same ensemble seed at every point, so
    that two points differ only by the weights), added to the epoch's row as
    ``probe_<split><stages>_success`` / ``_episodes`` and ``probe_<split>_success`` / ``_episodes``
    (all stage counts of the split): the learning curve (:func:`learning_curve`)."""

    def __init__(self, demos: Mapping[str, Sequence[StoredDemo]], split_of: Mapping[str, str],
                 every: int, per_cell: int, seed: int, ensemble_seed: int, *,
                 copies: int = 10, workers: int = 1, batch_envs: int = 16,
                 steps_per_stage: int | None = None, freeze_steps: int = 0):
        self.episodes = probe_episodes(demos, split_of, per_cell, seed, steps_per_stage,
                                       freeze_steps)
        self.every, self.ensemble_seed, self.copies = max(1, every), ensemble_seed, copies
        self.workers, self.batch_envs = workers, batch_envs

    def on_epoch_end(self, trainer, row: dict) -> None:
        if row["epoch"] % self.every:
            return
        spec = NetSpec.from_net(trainer.eval_model, self.copies, self.ensemble_seed)
        rows, _ = run_episodes(spec, self.episodes, workers=self.workers,
                               batch_envs=self.batch_envs)
        trainer.model.train()
        df = pd.DataFrame(rows)
        for (split, stages), g in df.groupby(["split", "stages"]):
            row[f"probe_{split}{stages}_success"] = float(g["success"].mean())
            row[f"probe_{split}{stages}_episodes"] = len(g)
        for split, g in df.groupby("split"):
            row[f"probe_{split}_success"] = float(g["success"].mean())
            row[f"probe_{split}_episodes"] = len(g)


_PROBE_COLUMN = re.compile(r"probe_(train|test)(\d*)_success")

# The training loss beside a probe point: the mean of the epoch losses over this many iterations
# before it (with its standard error over those epochs): a third of the 3 000 iterations between
# two points at small, so that the windows of two points never overlap, and 10 epochs, enough
# for a standard error of the epoch-to-epoch noise.
LOSS_WINDOW = 1000

# The loss falls between two points when it drops by more than this many standard errors of the
# difference (two one-sided: a fall the epoch noise would give about 2% of the time).
LOSS_FALL_SE = 2.0


def _loss_before(history: pd.DataFrame, iteration: int) -> tuple[float, float]:
    """(mean, standard error) of the epoch losses in ``(iteration - LOSS_WINDOW, iteration]``;
    NaN without a loss there (a history without ``loss``)."""
    if "loss" not in history.columns:
        return float("nan"), float("nan")
    it = history["iteration"]
    losses = history.loc[(it > iteration - LOSS_WINDOW) & (it <= iteration), "loss"].dropna()
    if losses.empty:
        return float("nan"), float("nan")
    se = float(losses.std(ddof=1) / np.sqrt(len(losses))) if len(losses) > 1 else float("nan")
    return float(losses.mean()), se


def learning_curve(history: pd.DataFrame) -> pd.DataFrame:
    """Long table of a history's probe points (:class:`ProbeCallback`): one row per (iteration,
    split, stages) with ``success``, ``episodes``, the 95% interval ``lo`` / ``hi``, the
    ``round``, and the training loss over the :data:`LOSS_WINDOW` iterations before the point
    (``loss``, its standard error ``loss_se``); ``stages`` 0 is the split's pooled row (all its
    stage counts)."""
    rows = []
    for _, r in history.iterrows():
        loss = None
        for c in history.columns:
            m = _PROBE_COLUMN.fullmatch(c)
            if m is None or pd.isna(r.get(c)):
                continue
            if loss is None:
                loss = _loss_before(history, int(r["iteration"]))
            n = int(r[c.replace("_success", "_episodes")])
            lo, hi = Rate(round(float(r[c]) * n), n).interval
            rows.append({"iteration": int(r["iteration"]), "round": int(r.get("round", 0)),
                         "split": m.group(1), "stages": int(m.group(2) or 0),
                         "success": float(r[c]), "episodes": n, "lo": lo, "hi": hi,
                         "loss": loss[0], "loss_se": loss[1]})
    cols = ["iteration", "round", "split", "stages", "success", "episodes", "lo", "hi", "loss",
            "loss_se"]
    return (pd.DataFrame(rows, columns=cols)
            .sort_values(["split", "stages", "iteration"], ignore_index=True))


def _last_two(curve: pd.DataFrame):
    """Per split, its pooled curve's last two points (None with fewer than two)."""
    for split, g in curve[curve["stages"] == 0].groupby("split"):
        g = g.sort_values("iteration")
        yield split, (None if len(g) < 2 else (g.iloc[-2], g.iloc[-1]))


def _points_agree(a, b) -> bool:
    return bool(a["lo"] <= b["success"] <= a["hi"] and b["lo"] <= a["success"] <= b["hi"])


def _loss_falls(a, b) -> bool:
    """Whether the training loss fell from point ``a`` to point ``b`` by more than
    :data:`LOSS_FALL_SE` standard errors (False where either lacks a loss)."""
    la, lb = a.get("loss", np.nan), b.get("loss", np.nan)
    sa, sb = a.get("loss_se", np.nan), b.get("loss_se", np.nan)
    if not np.isfinite([la, lb, sa, sb]).all():
        return False
    return bool(la - lb > LOSS_FALL_SE * np.hypot(sa, sb))


def plateau(curve: pd.DataFrame) -> dict[str, bool]:
    """Per split, whether the last two points of the pooled curve (``stages`` 0 of
    :func:`learning_curve`) agree: each one's success lies in the other's 95% interval. A split
    with fewer than two points is not at a plateau. :func:`plateau_verdicts` adds the training
    loss."""
    return {split: last is not None and _points_agree(*last)
            for split, last in _last_two(curve)}


def plateau_verdicts(curve: pd.DataFrame) -> dict[str, str]:
    """Per split: ``"plateau"`` when its last two pooled points agree (:func:`plateau`) and the
    training loss between them did not fall (:func:`_loss_falls`); ``"loss falls"`` when the
    points agree but the loss still falls (the probe's intervals are too wide to see the
    learning that goes on); ``"changing"`` when the points disagree; ``"one point"`` with fewer
    than two. Across a DAgger round the training data grow, so there the loss compares the fit
    to two different datasets: a fall still says the network goes on fitting."""
    out = {}
    for split, last in _last_two(curve):
        if last is None:
            out[split] = "one point"
        elif not _points_agree(*last):
            out[split] = "changing"
        else:
            out[split] = "loss falls" if _loss_falls(*last) else "plateau"
    return out


def stagewise_curves(history: pd.DataFrame) -> pd.DataFrame:
    """Long table (iteration, stage, success) from a history with ``stage{s}_success``."""
    cols = [c for c in history.columns if c.startswith("stage") and c.endswith("_success")
            and c != "stagewise_success"]
    rows = []
    for _, r in history.iterrows():
        for c in cols:
            if pd.notna(r.get(c)):
                rows.append({"iteration": r["iteration"], "stage": int(c[5:-8]),
                             "success": r[c]})
    return pd.DataFrame(rows, columns=["iteration", "stage", "success"])


__all__ = [
    "NetSpec", "PART_EPISODES", "ProbeCallback", "ScriptedSpec", "StagewiseCallback",
    "ZeroSpec", "evaluate", "episodes_per_cell", "evaluate_stagewise", "learning_curve",
    "LOSS_FALL_SE", "LOSS_WINDOW", "make_episodes", "outcome_breakdown", "plateau",
    "plateau_verdicts", "probe_episodes",
    "run_episodes", "run_episodes_in_parts", "stagewise_curves",
    "stagewise_episodes", "success_table",
]
