"""Experiment configs and their scale presets (cleanrl-style dataclasses).

Every experiment has one frozen dataclass whose fields carry one docstring each. Its scale presets
are instances of that dataclass:

* ``ci``: a smoke run, every notebook in a few minutes; figures go to a scratch folder.
* ``small``: the default; a 2-core laptop, a qualitative reproduction.
* ``paper``: the paper's sizes (meant for a GPU machine with many CPU workers).

A notebook's ``parameters`` cell names a scale and sets flat overrides (``None`` = keep the
preset); :func:`load_config` validates both::

    cfg = load_config("particle", "small", eval_episodes=50)

The environment variable ``OSIL_SCALE`` is the one switch that shrinks a run for debugging: when
set, it replaces the scale a notebook asks for (``OSIL_SCALE=ci make figures``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field, fields
from typing import Any

SCALES = ("ci", "small", "paper")


@dataclass(frozen=True)
class ParticleConfig:
    """Particle reaching (paper Appendix A): data, three architectures, training, evaluation."""

    landmarks: tuple[int, ...] = tuple(range(2, 11))
    """Numbers of landmarks N; each N gets its own dataset and its own policies."""
    demos_per_task: int = 100
    """Training demonstrations per task. A task is the identity of the landmark to reach, so each
    N has N tasks and N * demos_per_task training demonstrations."""
    test_demos_per_task: int = 20
    """Held-out demonstrations per task (unseen demonstrations and initial configurations)."""
    episode_steps: int = 50
    """Control steps per episode (demonstrations and evaluation)."""
    noise_std: float = 0.1
    """Std of the Gaussian noise injected into the demonstrator's actions when collecting."""
    architectures: tuple[str, ...] = ("plain_lstm", "lstm_attention", "final_state_attention")
    """Architectures to train, names from :data:`osil.particle.models.ARCHITECTURES`."""
    iterations_plain_lstm: int = 5000
    """Training iterations (minibatches) for the plain LSTM, per N."""
    iterations_lstm_attention: int = 2000
    """Training iterations for the LSTM with attention, per N."""
    iterations_final_state_attention: int = 2000
    """Training iterations for final state with attention, per N."""
    batch_tasks: int = 32
    """Conditioning demonstrations per minibatch (tasks sampled with replacement)."""
    pairs_per_demo: int = 4
    """Observation-action pairs per conditioning demonstration, drawn from another demonstration
    of the same task."""
    iterations_per_epoch: int = 50
    """Iterations that make one 'epoch' on the learning curves (appendix Figure 3)."""
    eval_every_epochs: int = 4
    """Evaluate train and test success every this many epochs for the learning curves."""
    curve_episodes: int = 50
    """Episodes per split at each learning-curve evaluation point."""
    eval_episodes: int = 100
    """Episodes per split and N in the final evaluation (Tables 1 and 2): the paper uses 100."""
    demo_stride: int = 5
    """The LSTM models read every demo_stride-th frame of a demonstration (plus the last)."""
    plain_lstm_hidden: int = 512
    """Hidden units of the plain LSTM (the paper: 512)."""
    attention_lstm_hidden: int = 128
    """Hidden units of the per-landmark LSTM of 'LSTM with attention' (not given by the paper)."""
    attention_dim: int = 64
    """Width of the soft attention's query and context vectors."""
    mlp_hidden: int = 128
    """Width of the two hidden layers of the action MLP."""
    learning_rate: float = 1e-3
    """Adamax learning rate (the paper: 0.001 in every experiment)."""
    threads: int = 1
    """torch intra-op threads. One is fastest for these small models: measured on 2 busy cores,
    the plain LSTM trained at 15.6 it/s with 1 thread and 1.1 it/s with 2 (oversubscription)."""
    seed: int = 0
    """Master seed: data, initialisation, minibatches and evaluation derive from it."""

    def __post_init__(self):
        from osil.particle.env import check_num_landmarks  # local: avoid an import cycle

        for n in self.landmarks:
            check_num_landmarks(n)


@dataclass(frozen=True)
class _Registry:
    configs: dict[str, type] = field(default_factory=dict)
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)


_REGISTRY = _Registry()


def register(name: str, cls: type, presets: dict[str, Any]) -> None:
    """Register an experiment config class and its ``ci``/``small``/``paper`` presets."""
    missing = set(SCALES) - set(presets)
    if missing:
        raise ValueError(f"experiment {name!r} lacks presets for scales {sorted(missing)}")
    _REGISTRY.configs[name] = cls
    _REGISTRY.presets[name] = presets


def _particle_presets() -> dict[str, ParticleConfig]:
    small = ParticleConfig()
    ci = dataclasses.replace(
        small,
        landmarks=(2, 5),
        demos_per_task=10,
        test_demos_per_task=4,
        iterations_plain_lstm=20,
        iterations_lstm_attention=20,
        iterations_final_state_attention=20,
        batch_tasks=8,
        iterations_per_epoch=10,
        eval_every_epochs=1,
        curve_episodes=8,
        eval_episodes=10,
        plain_lstm_hidden=32,
        attention_lstm_hidden=16,
    )
    paper = dataclasses.replace(
        small,
        demos_per_task=1000,
        test_demos_per_task=100,
        iterations_plain_lstm=50_000,
        iterations_lstm_attention=50_000,
        iterations_final_state_attention=10_000,
        iterations_per_epoch=50,
        eval_every_epochs=10,
        curve_episodes=100,
        eval_episodes=100,
        demo_stride=1,
    )
    return {"ci": ci, "small": small, "paper": paper}


register("particle", ParticleConfig, _particle_presets())


def resolve_scale(scale: str) -> str:
    """The scale to run at: ``OSIL_SCALE`` if set, else ``scale``; validated."""
    scale = os.environ.get("OSIL_SCALE") or scale
    if scale not in SCALES:
        raise ValueError(
            f"unknown scale {scale!r}: choose one of {', '.join(SCALES)} "
            "(set it in the notebook's parameters cell or with OSIL_SCALE)"
        )
    return scale


def load_config(experiment: str, scale: str, **overrides: Any):
    """The preset of ``experiment`` at ``scale`` with ``overrides`` applied (``None`` = keep).

    Raises ``ValueError`` naming the unknown experiment, scale or field and the valid choices.
    """
    if experiment not in _REGISTRY.configs:
        raise ValueError(
            f"unknown experiment {experiment!r}: choose one of {sorted(_REGISTRY.configs)}"
        )
    scale = resolve_scale(scale)
    base = _REGISTRY.presets[experiment][scale]
    names = {f.name: f for f in fields(base)}
    changes = {}
    for key, value in overrides.items():
        if value is None:
            continue
        if key not in names:
            raise ValueError(
                f"{experiment} config has no field {key!r}; valid fields: {', '.join(names)}"
            )
        current = getattr(base, key)
        if isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)
        changes[key] = value
    return dataclasses.replace(base, **changes)


def config_dict(cfg) -> dict[str, Any]:
    """A JSON-ready dict of a config (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_hash(obj: Any, length: int = 12) -> str:
    """A stable short hash of a config, a dict of settings, or a mix of both (cache keys)."""
    if dataclasses.is_dataclass(obj):
        obj = {"__class__": type(obj).__name__, **config_dict(obj)}
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]
