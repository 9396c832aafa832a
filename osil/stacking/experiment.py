"""Block stacking end to end (what notebook 03 calls): train the BC / DAgger / Snapshot /
Final-state policies, evaluate them and the scripted Demo policy, compare with the paper.

Methods (section 5): ``bc`` = full demonstration (temporal dropout), behavioural cloning;
``dagger`` = full, DAgger; ``snapshot`` = stage-end frames, DAgger; ``final_state`` = last frame,
DAgger (all four with ``StackingConfig.action_head``); ``bc_discrete`` / ``dagger_discrete`` and
``bc_continuous`` / ``dagger_continuous`` = ``bc`` / ``dagger`` with the discretised cross-entropy
head / the l2 head whatever ``action_head`` says (the head comparison, :func:`head_comparison`;
each pair shares its BC pre-training, and the pair of the default head shares ``bc``'s files);
``snapshot_bc`` / ``final_state_bc`` = the BC pre-training of ``snapshot`` / ``final_state`` (their
round 0, evaluated as a policy of its own: what DAgger changed).
Every DAgger variant starts from BC pre-training with its own conditioning (``round 0``; ``bc``
and ``dagger`` share it), then runs ``dagger_rounds`` rounds. ``train_workers > 1`` trains the
methods in that many processes side by side (one BC pre-training stays in one process).

Caching: checkpoints live in ``cache_dir()/stacking/policies/<hash>/`` where the hash covers the
training-relevant config fields and the data config; ``<conditioning>_<head>_round0.pt`` (BC) and
``<conditioning>_<head>_round<r>_lab<hash>.pt`` (DAgger round r >= 1; the hash is that of the
labeller and ``dagger_beta``, :func:`labeller_tag`) are :class:`osil.train.Trainer` checkpoints
(resume exactly), ``<...>_round<r>_lab<hash>_rollouts.pkl`` the labelled DAgger rollouts of
round r. Evaluation results are cached beside them. A checkpoint of another architecture or
variant is refused with :class:`osil.train.CheckpointError`.
"""

from __future__ import annotations

import dataclasses
import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from osil import reference
from osil.config import StackingConfig, config_dict, config_hash, load_config
from osil.io import atomic_write_bytes, cache_dir
from osil.nn import set_torch_threads
from osil.stacking import dagger as DG
from osil.stacking import evaluation as EV
from osil.stacking.dataset import data_key, layouts_for, load_dataset, seed_for, task_name
from osil.stacking.network import StackingNetConfig, StackingPolicyNet
from osil.stacking.policy import (
    DEMO_EXTRAS,
    DEMO_OBS_KEYS,
    PairSampler,
    build_net,
    loss_fn,
    make_batch_fn,
    policy_view,
)
from osil.train import Trainer, load_checkpoint

FAMILY = "stacking"
METHODS = {
    "bc": {"conditioning": "full", "dagger": False},
    "dagger": {"conditioning": "full", "dagger": True},
    "snapshot": {"conditioning": "snapshot", "dagger": True},
    "final_state": {"conditioning": "final_state", "dagger": True},
    "bc_discrete": {"conditioning": "full", "dagger": False, "action_head": "discrete"},
    "dagger_discrete": {"conditioning": "full", "dagger": True, "action_head": "discrete"},
    "bc_continuous": {"conditioning": "full", "dagger": False, "action_head": "continuous"},
    "dagger_continuous": {"conditioning": "full", "dagger": True, "action_head": "continuous"},
    "snapshot_bc": {"conditioning": "snapshot", "dagger": False},
    "final_state_bc": {"conditioning": "final_state", "dagger": False},
}
PRETTY = {"demo": "Demo", "bc": "BC", "dagger": "DAGGER", "snapshot": "Snapshot",
          "final_state": "Final state", "bc_discrete": "BC (CE head)",
          "dagger_discrete": "DAGGER (CE head)", "bc_continuous": "BC (l2 head)",
          "dagger_continuous": "DAGGER (l2 head)",
          "snapshot_bc": "Snapshot (BC)", "final_state_bc": "Final state (BC)"}
_TRAIN_FIELDS = ("D", "heads", "hidden", "action_head", "bins", "dropout_p", "batch_tasks",
                 "pairs_per_demo", "bc_iterations", "dagger_episodes_per_task",
                 "dagger_iterations", "iterations_per_epoch", "stagewise_every_epochs",
                 "stagewise_episodes", "ensemble", "pos_scale", "robot_scale", "grip_loss",
                 "grip_switch_weight", "attention_init_scale", "max_stages", "seed")


# ------------------------------------------------------------------------------ data

@dataclass
class StackingData:
    train: dict  # {task: [Demo]} training demonstrations (training layouts)
    heldout: dict  # {task: [Demo]} held-out demonstrations (training and test layouts)
    split_of: dict  # task -> "train" | "test"
    data_config: object


def task_layouts(cfg: StackingConfig) -> dict[str, list]:
    """``{"train": [...], "test": [...]}``: the layouts of ``cfg``'s data that ``cfg`` trains
    and evaluates on (at most ``max_stages`` stages)."""
    lays = layouts_for(load_config("stacking_data", cfg.data_scale))
    return {split: [lay for lay in ls if cfg.max_stages is None
                    or len(lay.stages) <= cfg.max_stages] for split, ls in lays.items()}


def load_data(cfg: StackingConfig, progress: bool = True) -> StackingData:
    dcfg = load_config("stacking_data", cfg.data_scale)
    lays = task_layouts(cfg)
    split_of = {task_name(lay): "train" for lay in lays["train"]}
    split_of.update({task_name(lay): "test" for lay in lays["test"]})
    if not split_of:
        raise ValueError(f"max_stages={cfg.max_stages} leaves no task of the {cfg.data_scale!r} "
                         "data: raise it or set None")
    # only what the policies read (policy.DEMO_OBS_KEYS / DEMO_EXTRAS): the full records
    # (positions, quaternions) stay on disk; ~2.6x less memory per step at 8 blocks
    train, heldout = (load_dataset(dcfg, split, progress, obs_keys=DEMO_OBS_KEYS,
                                   extras=DEMO_EXTRAS) for split in ("train", "heldout"))
    return StackingData({t: d for t, d in train.items() if t in split_of},
                        {t: d for t, d in heldout.items() if t in split_of}, split_of, dcfg)


# ------------------------------------------------------------------------------ training

def net_config(cfg: StackingConfig, method: str) -> StackingNetConfig:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: choose one of {list(METHODS)}")
    return StackingNetConfig(
        D=cfg.D, heads=cfg.heads, nbr_heads=cfg.heads, hidden=tuple(cfg.hidden),
        action_head=METHODS[method].get("action_head", cfg.action_head), bins=tuple(cfg.bins),
        dropout_p=cfg.dropout_p,
        conditioning=METHODS[method]["conditioning"], pos_scale=cfg.pos_scale,
        grip_loss=cfg.grip_loss, grip_switch_weight=cfg.grip_switch_weight,
        attention_init_scale=cfg.attention_init_scale, robot_scale=tuple(cfg.robot_scale),
    )


def run_dir(cfg: StackingConfig) -> Path:
    dcfg = load_config("stacking_data", cfg.data_scale)
    key = {"train": {k: config_dict(cfg)[k] for k in _TRAIN_FIELDS},
           "data": data_key(dcfg)}
    if cfg.ema_decay:  # only when on: the runs from before the field keep their directory
        key["train"]["ema_decay"] = cfg.ema_decay
    path = cache_dir() / FAMILY / "policies" / config_hash(key)
    path.mkdir(parents=True, exist_ok=True)
    return path


def model_meta(cfg: StackingConfig, method: str, round_: int) -> dict:
    nc = net_config(cfg, method)
    return {"architecture": "StackingPolicyNet", "conditioning": nc.conditioning,
            "net_config": config_dict(nc), "round": round_}


def _stem(cfg: StackingConfig, method: str) -> str:
    """File stem shared by the methods that share a training run (``bc`` and ``dagger``)."""
    nc = net_config(cfg, method)
    return f"{nc.conditioning}_{nc.action_head}"


def labeller_tag(cfg: StackingConfig) -> str:
    """Short hash of how DAgger labels and rolls out (``LABELLER_PARAMS`` and ``dagger_beta``):
    names the files of DAgger rounds, so that changing either reruns the rounds but keeps the BC
    pre-training."""
    from osil.stacking.demonstrator import LABELLER_PARAMS

    key: dict = dataclasses.asdict(LABELLER_PARAMS)
    if cfg.dagger_beta:
        key["dagger_beta"] = cfg.dagger_beta
    return config_hash(key)[:8]


def _round_stem(cfg: StackingConfig, method: str, round_: int) -> str:
    base = f"{_stem(cfg, method)}_round{round_}"
    return base if round_ == 0 else f"{base}_lab{labeller_tag(cfg)}"


def checkpoint_path(cfg: StackingConfig, method: str, round_: int) -> Path:
    return run_dir(cfg) / f"{_round_stem(cfg, method, round_)}.pt"


def rounds_of(cfg: StackingConfig, method: str) -> int:
    return cfg.dagger_rounds if METHODS[method]["dagger"] else 0


@dataclass
class TrainResult:
    method: str
    net: StackingPolicyNet
    history: pd.DataFrame  # all rounds, ``iteration`` cumulative, column ``round``
    dagger_rows: list = field(default_factory=list)  # rollout outcomes per round
    train_seconds: float = 0.0


def _load_pickle(path: Path):
    with open(path, "rb") as f:
        return pickle.load(f)


def train_method(
    cfg: StackingConfig,
    method: str,
    data: StackingData | None = None,
    callbacks_for: Callable[[str, int], Sequence] | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train (or resume, or load) ``method``: BC pre-training, then its DAgger rounds."""
    set_torch_threads(cfg.torch_threads)
    data = data or load_data(cfg, progress)
    nc = net_config(cfg, method)
    cond = _stem(cfg, method) if nc.action_head != "continuous" else nc.conditioning  # seeds
    extra: dict = {}
    histories, dagger_rows = [], []
    offset, seconds = 0, 0.0
    prev_payload = None
    net = policy = None  # the network being trained; the one acting (its average with EMA)
    for r in range(rounds_of(cfg, method) + 1):
        if r > 0:  # DAgger: roll out the previous round's policy, label, aggregate
            rpath = run_dir(cfg) / f"{_round_stem(cfg, method, r)}_rollouts.pkl"
            if rpath.exists():
                new, rows = _load_pickle(rpath)
            else:
                new, rows = DG.collect_rollouts(
                    policy, data.train, cfg.dagger_episodes_per_task, seed_for(cfg.seed, cond, r),
                    bins=data.data_config.bins, copies=cfg.ensemble, workers=cfg.eval_workers,
                    batch_envs=cfg.batch_envs, expert_beta=cfg.dagger_beta ** r)
                atomic_write_bytes(rpath, pickle.dumps((new, rows)))
            extra = DG.aggregate(extra, policy_view(new))  # the file keeps every observation
            dagger_rows.append(pd.DataFrame(rows).assign(round=r))
        sampler = PairSampler(data.train, cfg.batch_tasks, cfg.pairs_per_demo, extra=extra)
        seed = seed_for(cfg.seed, cond, "round", r)
        if net is None:
            net = build_net(nc, data.train, seed, cfg.batch_tasks, cfg.pairs_per_demo)
        path = checkpoint_path(cfg, method, r)
        iterations = cfg.bc_iterations if r == 0 else cfg.dagger_iterations
        cbs = list(callbacks_for(method, r)) if callbacks_for else []
        if cfg.stagewise_every_epochs and (method != "bc" or r == 0):
            cbs.append(EV.StagewiseCallback(
                data.train, cfg.stagewise_every_epochs, cfg.stagewise_episodes,
                seed_for(cfg.seed, cond, "stagewise", r), copies=cfg.ensemble,
                workers=cfg.eval_workers, batch_envs=cfg.batch_envs))
        trainer = Trainer(net, make_batch_fn(sampler), loss_fn, seed=seed,
                          meta=model_meta(cfg, method, r), checkpoint_path=path,
                          iterations_per_epoch=cfg.iterations_per_epoch, checkpoint_every=1,
                          callbacks=cbs, ema_decay=cfg.ema_decay)
        if trainer.iteration == 0 and prev_payload is not None:
            trainer.model.load_state_dict(prev_payload["model"])  # continue from round r-1
            trainer.optimizer.load_state_dict(prev_payload["optimizer"])
            trainer.reset_ema(prev_payload.get("ema"))  # the average goes on across rounds
        trainer.fit(iterations, progress=progress, desc=f"{method} r{r}")
        prev_payload = trainer.state()
        h = trainer.history.assign(round=r)
        h["iteration"] = h["iteration"] + offset
        histories.append(h)
        offset += iterations
        seconds += trainer.train_seconds
        net, policy = trainer.model, trainer.eval_model  # the next round rolls out policy
    hist = pd.concat(histories, ignore_index=True)
    return TrainResult(method, policy.eval(), hist, dagger_rows, seconds)


def load_policy(cfg: StackingConfig, method: str, path: str | Path | None = None,
                round_: int | None = None) -> StackingPolicyNet:
    """The trained policy of ``method`` (its last round's checkpoint, or ``path`` written for
    ``round_``); CheckpointError when the file belongs to another architecture, variant or
    round."""
    r = rounds_of(cfg, method) if round_ is None else round_
    path = Path(path) if path is not None else checkpoint_path(cfg, method, r)
    payload = load_checkpoint(path, model_meta(cfg, method, r))
    net = StackingPolicyNet(net_config(cfg, method))
    ema = payload.get("ema") if cfg.ema_decay else None
    net.load_state_dict(ema if ema is not None else payload["model"])  # the acting weights
    return net.eval()


# ------------------------------------------------------------------------------ evaluation

def _cached(path: Path, fn):
    if path.exists():
        return pd.read_pickle(path)
    df = fn()
    atomic_write_bytes(path, pickle.dumps(df))
    return df


def evaluate_method(cfg: StackingConfig, method: str, net: StackingPolicyNet,
                    data: StackingData, progress: bool = True, episodes: int | None = None
                    ) -> pd.DataFrame:
    """Greedy policy (``ensemble`` copies), ``episodes`` (default ``eval_episodes_per_task``)
    episodes per task of the held-out demonstrations (training and test layouts), one row per
    episode."""
    episodes = episodes or cfg.eval_episodes_per_task
    spec = EV.NetSpec.from_net(net, cfg.ensemble, seed_for(cfg.seed, method, "ensemble"))
    key = config_hash({"method": method, "episodes": episodes,
                       "state": float(sum(v.double().sum() for v in spec.state.values()))})
    return _cached(run_dir(cfg) / f"eval_{method}_{key}.pkl", lambda: EV.evaluate(
        spec, data.heldout, episodes, seed_for(cfg.seed, "evaluation"),
        data.split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
        progress=progress).assign(method=method))


def evaluate_demo(cfg: StackingConfig, data: StackingData, progress: bool = True
                  ) -> pd.DataFrame:
    """The scripted demonstrator (with the data's injected noise) on the same episodes."""
    spec = EV.ScriptedSpec(data.data_config.noise_std)
    key = config_hash({"method": "demo", "episodes": cfg.eval_episodes_per_task})
    return _cached(run_dir(cfg) / f"eval_demo_{key}.pkl", lambda: EV.evaluate(
        spec, data.heldout, cfg.eval_episodes_per_task, seed_for(cfg.seed, "evaluation"),
        data.split_of, workers=cfg.eval_workers, batch_envs=cfg.batch_envs,
        progress=progress).assign(method="demo"))


@dataclass
class Results:
    evaluations: pd.DataFrame  # one row per episode, column ``method`` (incl. "demo")
    trained: dict  # method -> TrainResult
    rounds: pd.DataFrame | None = None  # DAgger methods after every round (:func:`by_round`)


def bc_partner(method: str) -> str | None:
    """The BC method whose policy is ``method``'s round 0 (same conditioning and head)."""
    spec = METHODS[method]
    for m, other in METHODS.items():
        if (not other["dagger"] and other["conditioning"] == spec["conditioning"]
                and other.get("action_head") == spec.get("action_head")):
            return m
    return None


def evaluate_earlier_rounds(cfg: StackingConfig, method: str, data: StackingData,
                            progress: bool = True) -> pd.DataFrame:
    """Evaluations (as :func:`evaluate_method`, ``round_eval_episodes_per_task`` episodes per
    task) of ``method``'s policy after each DAgger round before its last
    (1 .. dagger_rounds - 1), column ``round``; empty for BC methods."""
    n = cfg.round_eval_episodes_per_task or cfg.eval_episodes_per_task
    out = [evaluate_method(cfg, method, load_policy(cfg, method, round_=r), data,
                           progress, episodes=n).assign(round=r)
           for r in range(1, rounds_of(cfg, method))]
    return pd.concat(out, ignore_index=True) if out else pd.DataFrame()


def by_round(cfg: StackingConfig, evals: pd.DataFrame, data: StackingData,
             progress: bool = True) -> pd.DataFrame:
    """Every DAgger method of ``evals`` after every round: round 0 is its BC partner's
    evaluation (the same checkpoint; needs that method in ``evals``), the last round its own,
    the rounds between evaluated (cached) by :func:`evaluate_earlier_rounds`. One row per
    episode, columns ``method`` (the DAgger method) and ``round``."""
    parts = []
    for m in evals["method"].unique():
        if m not in METHODS or not METHODS[m]["dagger"]:
            continue
        bc = bc_partner(m)
        if bc in set(evals["method"]):
            parts.append(evals[evals["method"] == bc].assign(method=m, round=0))
        parts.append(evaluate_earlier_rounds(cfg, m, data, progress))
        parts.append(evals[evals["method"] == m].assign(round=rounds_of(cfg, m)))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


_OTHER_HEAD = {"discrete": "continuous", "continuous": "discrete"}


def resolve_methods(cfg: StackingConfig, methods: Sequence[str], verbose: bool = False
                    ) -> list[str]:
    """``methods`` checked, with each head-pinned method (``bc_continuous``, ``dagger_discrete``,
    ...) whose head is ``cfg.action_head`` while its unpinned partner (``bc`` / ``dagger``) is
    listed too swapped for the other head's: the two would be one policy evaluated twice, and a
    list meant as a head comparison (the default) stays one whichever ``action_head`` is set.
    Duplicates are dropped; the order is kept."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}: choose from {list(METHODS)}")
    out: list[str] = []
    for m in methods:
        head = METHODS[m].get("action_head")
        partner = "dagger" if METHODS[m]["dagger"] else "bc"
        if head == cfg.action_head and partner in methods:
            swapped = f"{partner}_{_OTHER_HEAD[head]}"
            if verbose:
                print(f"{m} is {partner} (action_head = {cfg.action_head!r}): comparing with "
                      f"{swapped} instead", flush=True)
            m = swapped
        if m not in out:
            out.append(m)
    return out


def _cost(cfg: StackingConfig, method: str) -> float:
    """Rough relative cost of training + evaluating ``method`` (for balancing processes)."""
    # measured ms per iteration at small (1 thread): full 75, snapshot 70, final_state 69
    per_it = {"full": 1.0, "snapshot": 0.93, "final_state": 0.92}[METHODS[method]["conditioning"]]
    its = cfg.bc_iterations + rounds_of(cfg, method) * (cfg.dagger_iterations
                                                         + 0.3 * cfg.bc_iterations)
    return per_it * its + 0.2 * cfg.bc_iterations  # + evaluation


def training_groups(cfg: StackingConfig, methods: Sequence[str], n: int) -> list[list[str]]:
    """``methods`` split into at most ``n`` groups of similar cost; methods sharing a training
    run (``bc`` and ``dagger``: one BC pre-training) always share a group."""
    runs: dict[str, list[str]] = {}
    for m in methods:
        runs.setdefault(_stem(cfg, m), []).append(m)
    cost = {k: sum(_cost(cfg, m) for m in ms) - (len(ms) - 1) * cfg.bc_iterations
            for k, ms in runs.items()}
    groups: list[list[str]] = [[] for _ in range(max(1, min(n, len(runs))))]
    load = [0.0] * len(groups)
    for k in sorted(runs, key=lambda k: -cost[k]):  # longest first onto the lightest group
        i = int(np.argmin(load))
        groups[i] += sorted(runs[k], key=lambda m: rounds_of(cfg, m))
        load[i] += cost[k]
    return [g for g in groups if g]


def _train_group(cfg: StackingConfig, methods: Sequence[str], log_path: str) -> None:
    """Process body of ``run(train_workers > 1)``: train and evaluate ``methods`` (results land
    in the cache, where the parent process finds them)."""
    import sys

    with open(log_path, "a", buffering=1) as log:
        sys.stdout = sys.stderr = log
        data = load_data(cfg, progress=False)
        for m in methods:
            tr = train_method(cfg, m, data, progress=True)
            evaluate_method(cfg, m, tr.net, data, progress=True)
            if cfg.eval_dagger_rounds:
                evaluate_earlier_rounds(cfg, m, data, progress=True)
            print(f"{m}: done ({tr.train_seconds / 60:.1f} min of training)", flush=True)


def run(cfg: StackingConfig, methods: Sequence[str] | None = None, callbacks_for=None,
        progress: bool = True) -> Results:
    """Train every method of ``cfg.methods`` (cached), evaluate them and the Demo policy.

    With ``cfg.train_workers > 1`` the methods train in that many processes at once
    (:func:`training_groups`; their logs go to ``run_dir(cfg)/train_<i>.log``, and
    ``callbacks_for`` is not called); this process evaluates the Demo policy meanwhile and then
    loads everything from the cache.
    """
    import multiprocessing as mp

    methods = resolve_methods(cfg, methods or cfg.methods, progress)
    data = load_data(cfg, progress)
    if cfg.train_workers > 1:
        groups = training_groups(cfg, methods, cfg.train_workers)
        sub = dataclasses.replace(cfg, eval_workers=max(1, cfg.eval_workers // len(groups)))
        ctx = mp.get_context("spawn")
        procs = []
        for i, g in enumerate(groups):
            log = run_dir(cfg) / f"train_{i}.log"
            p = ctx.Process(target=_train_group, args=(sub, g, str(log)), daemon=False)
            p.start()
            procs.append((p, g, log))
            if progress:
                print(f"process {i}: {', '.join(g)} (log: {log})", flush=True)
        try:
            evals = [evaluate_demo(sub, data, progress)]
            for p, g, log in procs:
                p.join()
                if p.exitcode != 0:
                    raise RuntimeError(f"training process for {g} failed (exit code "
                                       f"{p.exitcode}); its log is {log}. Rerun to resume "
                                       "from the last checkpoint.")
        finally:
            for p, _, _ in procs:
                if p.is_alive():
                    p.terminate()
    else:
        evals = [evaluate_demo(cfg, data, progress)]
    trained = {}
    for m in methods:
        trained[m] = train_method(cfg, m, data, callbacks_for, progress)
        evals.append(evaluate_method(cfg, m, trained[m].net, data, progress))
    evals = pd.concat(evals, ignore_index=True)
    rounds = by_round(cfg, evals, data, progress) if cfg.eval_dagger_rounds else None
    return Results(evals, trained, rounds)


# ------------------------------------------------------------------------------ workload

def _stagewise_points(cfg: StackingConfig, iterations: int) -> int:
    """Stage-wise evaluation points in one ``Trainer.fit(iterations)`` (a history row at every
    epoch end and at the last iteration; a point where the row's epoch is a multiple)."""
    if not cfg.stagewise_every_epochs or iterations <= 0:
        return 0
    ipe, every = cfg.iterations_per_epoch, max(1, cfg.stagewise_every_epochs)
    ends = list(range(ipe, iterations + 1, ipe))
    if not ends or ends[-1] != iterations:
        ends.append(iterations)
    return sum((it // ipe) % every == 0 for it in ends)


def workload(cfg: StackingConfig, methods: Sequence[str] | None = None) -> pd.DataFrame:
    """What :func:`run` does for ``cfg`` with no policy cached (the datasets are notebook 01's:
    ``load_data`` collects them if missing), counted from the config and the
    task set without loading data: one row per (phase, item) with ``count`` and ``unit``, and
    for episodes ``max_steps``, the control steps at the time limits (an episode ends earlier on
    success or, for full episodes, on a final failure).

    Phases: ``training`` (per training run ``<conditioning>_<head>``: iterations and
    observation-action samples, BC and every DAgger round), ``dagger rollouts`` (full episodes
    rolled out and labelled), ``stage-wise`` (one-stage episodes of the Figure 7 points),
    ``evaluation`` (full episodes per method, and ``demo``), ``earlier rounds`` (full episodes
    of the by-round evaluations).
    """
    from osil.stacking.task import STEPS_PER_STAGE

    methods = resolve_methods(cfg, methods or cfg.methods)
    lays = task_layouts(cfg)
    train = lays["train"]
    heldout = train + lays["test"]
    train_stages = sum(len(lay.stages) for lay in train)  # (task, stage start) pairs
    heldout_stages = sum(len(lay.stages) for lay in heldout)

    def full(n_per_task: int, tasks_stages: int, n_tasks: int) -> tuple:
        return n_per_task * n_tasks, "episodes", n_per_task * tasks_stages * STEPS_PER_STAGE

    rows = [("evaluation", "demo",
             *full(cfg.eval_episodes_per_task, heldout_stages, len(heldout)))]
    runs: dict[str, int] = {}
    for m in methods:  # a run's rounds: the most of the methods that share it
        runs[_stem(cfg, m)] = max(runs.get(_stem(cfg, m), 0), rounds_of(cfg, m))
    for stem, rounds in runs.items():
        its = [cfg.bc_iterations] + [cfg.dagger_iterations] * rounds  # per round
        total = sum(its)
        one_stage = sum(_stagewise_points(cfg, n) for n in its) * train_stages \
            * cfg.stagewise_episodes
        rows += [("training", stem, total, "iterations", None),
                 ("training", stem, total * cfg.batch_tasks * cfg.pairs_per_demo, "samples",
                  None),
                 ("dagger rollouts", stem,
                  *full(rounds * cfg.dagger_episodes_per_task, train_stages, len(train))),
                 ("stage-wise", stem, one_stage, "one-stage episodes",
                  one_stage * STEPS_PER_STAGE)]
    n_round = cfg.round_eval_episodes_per_task or cfg.eval_episodes_per_task
    for m in methods:
        rows.append(("evaluation", m,
                     *full(cfg.eval_episodes_per_task, heldout_stages, len(heldout))))
        if cfg.eval_dagger_rounds and rounds_of(cfg, m) > 1:
            rows.append(("earlier rounds", m,
                         *full((rounds_of(cfg, m) - 1) * n_round, heldout_stages, len(heldout))))
    out = pd.DataFrame(rows, columns=["phase", "item", "count", "unit", "max_steps"])
    out["max_steps"] = out["max_steps"].astype("Int64")
    return out


# ------------------------------------------------------------------------------ tables

def success_by_stages(evals: pd.DataFrame, split: str) -> pd.DataFrame:
    """Success (%) per number of stages (rows) and method (columns) for ``split``."""
    df = evals[evals["split"] == split]
    if df.empty:
        return pd.DataFrame()
    t = EV.success_table(df, by=("stages", "method"))
    return (100 * t["success"]).unstack("method")


def rates_long(evals: pd.DataFrame) -> pd.DataFrame:
    """split x stages x method: success, 95% interval, episodes."""
    return EV.success_table(evals, by=("split", "stages", "method")).reset_index()


def beside_paper(evals: pd.DataFrame, split: str) -> pd.DataFrame:
    """Our success (%) with its 95% Wilson interval (``lo``/``hi``, %) and episode count beside
    the paper's (Table 3: train, Table 4: test)."""
    paper = reference.TABLE_3 if split == "train" else reference.TABLE_4
    t = EV.success_table(evals[evals["split"] == split], by=("stages", "method"))
    cols = {}
    ours_methods = set(t.index.get_level_values("method"))
    order = [m for m in [*PRETTY] if m in set(evals["method"])]
    for m in order:
        if m in ours_methods:
            sub = t.xs(m, level="method")
            cols[f"{m} ours"] = 100 * sub["success"]
            cols[f"{m} lo"] = 100 * sub["ci_low"]
            cols[f"{m} hi"] = 100 * sub["ci_high"]
            cols[f"{m} n"] = sub["episodes"]
        if m in paper.columns:
            cols[f"{m} paper"] = paper[m]
    out = pd.DataFrame(cols).rename_axis("stages")
    ours = sorted(set(t.index.get_level_values("stages")))
    return out.loc[[s for s in out.index if s in ours]]  # the stage counts we evaluated


def head_comparison(cfg: StackingConfig, evals: pd.DataFrame) -> pd.DataFrame:
    """BC and DAGGER on the full demonstration with each action head: success, 95% interval,
    episodes per split, stages, ``algorithm`` (BC / DAGGER) and ``head`` (``l2`` / ``CE``), from
    whichever full-demonstration methods ``evals`` holds (``bc`` and ``bc_discrete`` are one
    policy when ``action_head`` is ``discrete``: it appears once)."""
    parts, seen = [], set()
    for m in evals["method"].unique():
        if m not in METHODS or METHODS[m]["conditioning"] != "full":
            continue
        key = ("DAGGER" if METHODS[m]["dagger"] else "BC",
               {"continuous": "l2", "discrete": "CE"}[net_config(cfg, m).action_head])
        if key not in seen:
            seen.add(key)
            parts.append(evals[evals["method"] == m].assign(algorithm=key[0], head=key[1]))
    if not parts:
        return pd.DataFrame()
    return EV.success_table(pd.concat(parts, ignore_index=True),
                            by=("split", "stages", "algorithm", "head"))


def breakdown_beside_paper(evals: pd.DataFrame, method: str) -> pd.DataFrame:
    """Outcome classes (%) by stages for ``method`` beside the paper's Tables 7-11."""
    ours = EV.outcome_breakdown(evals[evals["method"] == method])
    ours = ours.rename(columns={c: f"{c} ours" for c in ours.columns if c != "episodes"})
    if method not in reference.BREAKDOWN_TABLES:  # our extra variants have no paper table
        return ours
    paper = reference.BREAKDOWN_TABLES[method]
    return ours.join(paper.add_suffix(" paper"), how="left")


__all__ = [
    "METHODS", "PRETTY", "Results", "StackingData", "TrainResult", "bc_partner", "beside_paper",
    "breakdown_beside_paper", "by_round", "checkpoint_path", "evaluate_demo",
    "evaluate_earlier_rounds", "evaluate_method", "head_comparison",
    "load_data", "load_policy", "model_meta", "net_config", "rates_long", "run", "run_dir",
    "success_by_stages", "task_layouts", "train_method", "training_groups", "workload",
]


# ------------------------------------------------------------------------------ figures

def plot_success_by_stages(evals: pd.DataFrame, split: str, ax=None, paper: bool = True,
                           legend: bool = True):
    """Figure 3 (a)/(b): success by number of stages, one bar per method (Demo first), with
    95% intervals; the paper's values as black ticks when ``paper``; ``legend`` to the right of
    the axes (pass False on all but one panel of a row)."""
    import matplotlib.pyplot as plt

    from osil.plotting import interval_errorbars

    ax = ax or plt.subplots(figsize=(7, 3.5))[1]
    t = rates_long(evals)
    t = t[t["split"] == split]
    order = [m for m in PRETTY if m in set(t["method"])]
    stages = sorted(t["stages"].unique())
    ref = reference.TABLE_3 if split == "train" else reference.TABLE_4
    width = 0.8 / max(1, len(order))
    for i, m in enumerate(order):
        sub = t[t["method"] == m].set_index("stages").reindex(stages)
        x = np.arange(len(stages)) + (i - (len(order) - 1) / 2) * width
        y = 100 * sub["success"].to_numpy()
        err = interval_errorbars(sub["success"], sub["ci_low"], sub["ci_high"])
        ax.bar(x, y, width, yerr=err, capsize=2, label=PRETTY[m],
               color=plt.cm.viridis(i / max(1, len(order) - 1)))
        if paper and m in ref.columns:
            py = [ref[m].get(s, np.nan) for s in stages]
            ax.scatter(x, py, marker="_", color="k", s=80, zorder=3,
                       label="paper" if i == 0 else None)
    ax.set_xticks(np.arange(len(stages)), [str(s) for s in stages])
    ax.set_xlabel("number of stages")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{'training' if split == 'train' else 'test'} tasks")
    if legend:  # outside the axes: bars reach 100% at every stage count, no corner is free
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    return ax


def plot_stagewise_curves(trained: dict, axes=None):
    """Figure 7: stage-wise success (appendix B.5) against training iterations, one panel per
    method, one line per stage."""
    import matplotlib.pyplot as plt

    methods = list(trained)
    if axes is None:
        _, axes = plt.subplots(1, len(methods), figsize=(3.2 * len(methods), 2.8),
                               squeeze=False, sharey=True)
        axes = axes[0]
    for ax, m in zip(axes, methods):
        curves = EV.stagewise_curves(trained[m].history)
        for stage, g in curves.groupby("stage"):
            ax.plot(g["iteration"], 100 * g["success"], marker="o", ms=3, label=f"stage {stage}")
        ax.set_title(PRETTY[m])
        ax.set_xlabel("iteration")
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("stage success (%)")
    return axes
