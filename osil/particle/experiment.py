"""Particle reaching end to end: datasets, training, evaluation (what notebook 02 calls).

Seeds: every random choice derives from ``cfg.seed`` through :func:`seed_for`, which mixes in
what the choice is for (data split, architecture, N, evaluation point), so changing one part of
an experiment does not reshuffle the others.

Evaluation settings (Tables 1 and 2 of the paper):

* ``train`` (seen): conditioned on training demonstrations, started from the initial
  configuration of another training demonstration of the same task;
* ``test`` (unseen): conditioned on held-out demonstrations, started from fresh initial
  configurations drawn with the evaluation seed.

Episodes cycle through the N tasks, so each task gets ``episodes / N`` of them (+-1).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from osil.config import config_dict, config_hash, seed_for
from osil.data.hdf5 import DemoFile, StoredDemo, write_demos
from osil.data.sampler import PairedSampler
from osil.io import cache_dir
from osil.nn import set_torch_threads
from osil.particle import models
from osil.particle.config import ParticleConfig
from osil.particle.demonstrator import demonstrator_actions
from osil.particle.env import BatchedParticleReaching, check_num_landmarks
from osil.provenance import code_version
from osil.stats import Rate
from osil.train import Callback, Trainer, load_checkpoint

FAMILY = "particle"
SPLITS = ("train", "test")


def task_name(target: int) -> str:
    return f"landmark_{target}"


# ----------------------------------------------------------------------------------- data

def _data_key(cfg: ParticleConfig) -> dict:
    """What determines the demonstrations (``osil.provenance``): the data fields and the version
    of the code that collects them."""
    return dict(
        family=FAMILY, seed=cfg.seed, demos=cfg.demos_per_task, test=cfg.test_demos_per_task,
        steps=cfg.episode_steps, noise=cfg.noise_std, code=code_version("particle_data"),
    )


def collect(
    num_landmarks: int, demos_per_task: int, episode_steps: int, noise_std: float,
    rng: np.random.Generator,
) -> dict[str, list[StoredDemo]]:
    """Noisy scripted demonstrations, ``demos_per_task`` successful ones for each target.

    All episodes run at once in the batched environment; failures (rare) are redrawn.
    """
    n = check_num_landmarks(num_landmarks)
    out: dict[str, list[StoredDemo]] = {task_name(t): [] for t in range(n)}
    need = {t: demos_per_task for t in range(n)}
    while any(need.values()):
        targets = np.concatenate([np.full(k, t) for t, k in need.items() if k])
        env = BatchedParticleReaching(len(targets), n, rng, episode_steps)
        obs = env.reset(targets)
        seq = {k: [v] for k, v in obs.items()}
        acts = []
        for _ in range(episode_steps):
            a = demonstrator_actions(obs, targets, noise_std, rng)
            obs, _, _ = env.step(a)
            acts.append(a)
            for k, v in obs.items():
                seq[k].append(v)
        ok = env.success()
        stacked = {k: np.stack(v, axis=1) for k, v in seq.items()}  # (E, T+1, ...)
        actions = np.stack(acts, axis=1)  # (E, T, 2)
        for e in np.flatnonzero(ok):
            t = int(targets[e])
            if need[t] == 0:
                continue
            out[task_name(t)].append(
                StoredDemo(
                    obs={k: v[e] for k, v in stacked.items()},
                    actions=actions[e],
                    attrs={"target": t, "success": True},
                )
            )
            need[t] -= 1
    return out


def dataset_paths(cfg: ParticleConfig, num_landmarks: int) -> dict[str, Path]:
    root = cache_dir() / FAMILY / config_hash(_data_key(cfg))
    return {s: root / f"n{num_landmarks:02d}_{s}.h5" for s in SPLITS}


def get_datasets(cfg: ParticleConfig, num_landmarks: int) -> dict[str, Path]:
    """Paths of the train and test demonstration files for N, collected if not cached."""
    paths = dataset_paths(cfg, num_landmarks)
    sizes = {"train": cfg.demos_per_task, "test": cfg.test_demos_per_task}
    for split, path in paths.items():
        if path.exists():
            DemoFile(path, family=FAMILY)  # a stale schema or a corrupt file raises here
            continue
        rng = np.random.default_rng(seed_for(cfg.seed, "data", split, num_landmarks))
        demos = collect(num_landmarks, sizes[split], cfg.episode_steps, cfg.noise_std, rng)
        write_demos(
            path, demos, family=FAMILY,
            env_kwargs={"num_landmarks": num_landmarks, "episode_steps": cfg.episode_steps},
            config={**_data_key(cfg), "split": split}, config_hash=config_hash(_data_key(cfg)),
            task_attrs={task_name(t): {"target": t} for t in range(num_landmarks)},
        )
    return paths


def load_datasets(cfg: ParticleConfig, num_landmarks: int
                  ) -> dict[str, dict[str, list[StoredDemo]]]:
    return {s: DemoFile(p, family=FAMILY).load_all()
            for s, p in get_datasets(cfg, num_landmarks).items()}


# ------------------------------------------------------------------------------- training

def make_batch_fn(model: models.ParticlePolicy, demos: dict[str, list[StoredDemo]],
                  cfg: ParticleConfig):
    """``batch_fn(rng)`` for the trainer: paired sampling, as tensors for ``model``."""

    def batch_fn(rng):
        b = PairedSampler(demos, cfg.batch_tasks, cfg.pairs_per_demo, rng).sample()
        return (
            models.demo_tensors(b.cond, model.reads),
            models.obs_tensors(b.obs),
            torch.as_tensor(b.demo_index),
            torch.as_tensor(b.actions),
        )

    return batch_fn


def l2_loss(model, batch):
    demo, obs, index, actions = batch
    return ((model(demo, obs, index) - actions) ** 2).sum(-1).mean()


def iterations_for(cfg: ParticleConfig, architecture: str) -> int:
    return getattr(cfg, f"iterations_{architecture}")


# fields that do not change how one (architecture, N) policy trains: runs that differ only in
# these share checkpoints (e.g. a notebook run on a subset of N reuses the full run's policies);
# ``threads`` is not one of them: a reduction's float rounding depends on how many threads
# split it
_NOT_TRAINING = ("landmarks", "architectures", "eval_episodes")


def checkpoint_path(cfg: ParticleConfig, architecture: str, num_landmarks: int) -> Path:
    key = config_hash({**{k: v for k, v in config_dict(cfg).items() if k not in _NOT_TRAINING},
                       "data": _data_key(cfg), "code": code_version("particle_policy")})
    return cache_dir() / FAMILY / "checkpoints" / key / f"{architecture}_n{num_landmarks:02d}.pt"


def model_meta(architecture: str, model: models.ParticlePolicy) -> dict:
    return {"family": FAMILY, "architecture": architecture, "model_config": model.config()}


class SuccessCurve(Callback):
    """Evaluates train and test success every ``every`` epochs (appendix Figure 3)."""

    def __init__(self, cfg, num_landmarks, datasets, every, episodes, architecture):
        self.cfg, self.n, self.datasets = cfg, num_landmarks, datasets
        self.every, self.episodes, self.architecture = every, episodes, architecture

    def on_epoch_end(self, trainer, row):
        if row["epoch"] % self.every and trainer.iteration < iterations_for(
            self.cfg, self.architecture
        ):
            return
        for split in SPLITS:
            seed = seed_for(self.cfg.seed, "curve", self.architecture, self.n, split, row["epoch"])
            rate = evaluate(trainer.eval_model, self.datasets, self.n, split, self.episodes, seed)
            row[f"{split}_success"] = rate.rate


def train_policy(
    cfg: ParticleConfig,
    architecture: str,
    num_landmarks: int,
    callbacks: Sequence[Callback] = (),
    progress: bool = True,
    datasets: dict | None = None,
) -> tuple[models.ParticlePolicy, pd.DataFrame]:
    """Train (or resume, or load if finished) one policy; returns it and its per-epoch history.

    The history has ``loss``, ``train_success``/``test_success`` at curve points, and
    ``train_seconds`` (wall time spent in optimisation steps, not evaluation).
    """
    models.check_architecture(architecture)
    set_torch_threads(cfg.threads)
    datasets = datasets or load_datasets(cfg, num_landmarks)
    torch.manual_seed(seed_for(cfg.seed, "init", architecture, num_landmarks))
    model = models.build(architecture, num_landmarks, cfg)
    curve = SuccessCurve(cfg, num_landmarks, datasets, cfg.eval_every_epochs,
                         cfg.curve_episodes, architecture)
    trainer = Trainer(
        model,
        make_batch_fn(model, datasets["train"], cfg),
        l2_loss,
        seed=seed_for(cfg.seed, "batches", architecture, num_landmarks),
        meta=model_meta(architecture, model),
        checkpoint_path=checkpoint_path(cfg, architecture, num_landmarks),
        iterations_per_epoch=cfg.iterations_per_epoch,
        callbacks=[curve, *callbacks],
        lr=cfg.learning_rate,
        device="cpu",
    )
    history = trainer.fit(iterations_for(cfg, architecture), progress=progress,
                          desc=f"{architecture} N={num_landmarks}")
    model.eval()
    return model, history


def load_policy(path: str | Path, architecture: str, num_landmarks: int, cfg=None):
    """Rebuild a trained policy from its checkpoint; refuses one of another architecture."""
    model = models.build(architecture, num_landmarks, cfg)
    payload = load_checkpoint(path, model_meta(architecture, model))
    model.load_state_dict(payload["model"])
    return model.eval()


# ----------------------------------------------------------------------------- evaluation

@torch.no_grad()
def evaluate(
    model: models.ParticlePolicy,
    datasets: dict[str, dict[str, list[StoredDemo]]],
    num_landmarks: int,
    split: str,
    episodes: int,
    seed: int,
    return_episodes: bool = False,
):
    """Success rate of ``model`` in setting ``split`` over ``episodes`` batched episodes."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    was_training = model.training
    model.eval()
    rng = np.random.default_rng(seed)
    demos = datasets[split]
    targets = np.arange(episodes) % num_landmarks
    cond, starts = [], []
    for t in targets:
        pool = demos[task_name(int(t))]
        i = int(rng.integers(len(pool)))
        cond.append(pool[i])
        if split == "train":
            j = int(rng.integers(len(pool) - 1))
            starts.append(pool[j + (j >= i)])
    env = BatchedParticleReaching(episodes, num_landmarks, rng, len(cond[0].actions))
    if split == "train":
        position = np.stack([d.obs["position"][0] for d in starts])
        landmarks = np.stack([d.obs["landmarks"][0] for d in starts])
        obs = env.reset(targets, position, landmarks)
    else:
        obs = env.reset(targets)
    emb = model.encode(models.demo_tensors(cond, model.reads))
    done = False
    while not done:
        action = model.act(emb, models.obs_tensors(obs)).numpy()
        obs, _, done = env.step(action)
    model.train(was_training)
    ok = env.success()
    rate = Rate(int(ok.sum()), episodes)
    if return_episodes:
        return rate, pd.DataFrame({"target": targets, "success": ok})
    return rate


@dataclass
class Result:
    architecture: str
    num_landmarks: int
    split: str
    rate: Rate
    train_seconds: float


def run(cfg: ParticleConfig, callbacks_for=None, progress: bool = True):
    """Train and evaluate every architecture at every N; returns (results table, histories).

    ``callbacks_for(architecture, N)`` may return extra callbacks (e.g. live plots).
    """
    rows, histories = [], {}
    for n in cfg.landmarks:
        datasets = load_datasets(cfg, n)
        for arch in cfg.architectures:
            extra = callbacks_for(arch, n) if callbacks_for else ()
            tic = time.perf_counter()
            model, hist = train_policy(cfg, arch, n, extra, progress, datasets)
            histories[(arch, n)] = hist
            for split in SPLITS:
                rate = evaluate(model, datasets, n, split, cfg.eval_episodes,
                                seed_for(cfg.seed, "final", arch, n, split))
                rows.append({
                    "architecture": arch, "landmarks": n, "split": split,
                    **rate.as_dict(),
                    "train_seconds": float(hist["train_seconds"].iloc[-1]),
                    "wall_seconds": time.perf_counter() - tic,
                })
    return pd.DataFrame(rows), histories


def first_reaching(history: pd.DataFrame, column: str, threshold: float) -> dict | None:
    """The first epoch at which ``column`` reached ``threshold`` (with its iteration and time)."""
    hit = history[history[column] >= threshold] if column in history else history.iloc[:0]
    if hit.empty:
        return None
    r = hit.iloc[0]
    return {"epoch": int(r["epoch"]), "iteration": int(r["iteration"]),
            "train_seconds": float(r["train_seconds"])}


# ------------------------------------------------------------------------ data summaries

def demonstrator_success(
    num_landmarks: int, episodes: int, noise_std: float, seed: int,
    episode_steps: int = 50,
) -> Rate:
    """Success of the scripted demonstrator over ``episodes`` batched episodes."""
    rng = np.random.default_rng(seed)
    env = BatchedParticleReaching(episodes, num_landmarks, rng, episode_steps)
    targets = np.arange(episodes) % num_landmarks
    obs, done = env.reset(targets), False
    while not done:
        obs, _, done = env.step(demonstrator_actions(obs, targets, noise_std, rng))
    return Rate(int(env.success().sum()), episodes)


def dataset_statistics(demos: dict[str, list[StoredDemo]]) -> dict[str, float]:
    """Counts and trajectory statistics of one demonstration set."""
    from osil.particle.env import SUCCESS_RADIUS

    lengths, finals, reach = [], [], []
    for task_demos in demos.values():
        for d in task_demos:
            pos = d.obs["position"]
            goal = d.obs["landmarks"][0, d.attrs["target"]]
            lengths.append(np.linalg.norm(np.diff(pos, axis=0), axis=-1).sum())
            dist = np.linalg.norm(pos - goal, axis=-1)
            finals.append(dist[-1])
            inside = np.flatnonzero(dist < SUCCESS_RADIUS)
            reach.append(inside[0] if len(inside) else np.nan)
    return {
        "tasks": len(demos),
        "demonstrations": len(lengths),
        "steps_per_demo": int(next(iter(demos.values()))[0].num_steps),
        "mean_path_length": float(np.mean(lengths)),
        "mean_final_distance": float(np.mean(finals)),
        "mean_steps_to_reach": float(np.nanmean(reach)),
    }
