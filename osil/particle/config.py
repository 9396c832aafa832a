"""Particle reaching configs and their scale presets (``load_config("particle", scale)``,
``load_config("particle_budget", scale)``); the shared machinery is :mod:`osil.config`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from osil.config import (
    float_field,
    int_field,
    register,
    seed_field,
    tuple_field,
)
from osil.validate import check_choice, check_int

# ParticleConfig's default lists every architecture (tests/test_config_validation.py pins it to
# osil.particle.models.ARCHITECTURES): only other names import that module, which pulls in
# torch (~1.5 s in every process that imports this one, spawned data-collection workers too).
_PARTICLE_ARCHITECTURES = ("plain_lstm", "lstm_attention", "final_state_attention")


def _architecture(label: str, name: Any) -> str:
    if name in _PARTICLE_ARCHITECTURES:
        return name
    from osil.particle.models import ARCHITECTURES

    return check_choice(label, name, ARCHITECTURES)


def _landmark_count(label: str, n: Any) -> int:
    from osil.particle.env import check_num_landmarks  # local: avoid an import cycle

    n = check_int(label, n)
    try:
        return check_num_landmarks(n)
    except ValueError as e:
        raise ValueError(f"{label}: {e}") from None


@dataclass(frozen=True)
class ParticleConfig:
    """Particle reaching (paper Appendix A): data, three architectures, training, evaluation."""

    landmarks: tuple[int, ...] = tuple(range(2, 11))
    """Numbers of landmarks N; each N gets its own dataset and its own policies."""
    demos_per_task: int = 100
    """Training demonstrations per task (>= 2: training pairs one with another). A task is the
    identity of the landmark to reach, so each N has N tasks and N * demos_per_task training
    demonstrations."""
    test_demos_per_task: int = 20
    """Held-out demonstrations per task (unseen demonstrations and initial configurations)."""
    episode_steps: int = 50
    """Control steps per episode (demonstrations and evaluation)."""
    noise_std: float = 0.1
    """Std of the Gaussian noise injected into the demonstrator's actions when collecting."""
    architectures: tuple[str, ...] = _PARTICLE_ARCHITECTURES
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
        tuple_field(self, "landmarks", _landmark_count, "landmark counts", unique=True)
        # >= 2: the paired sampler conditions on one demonstration of a task and imitates
        # another, and the training-split evaluation starts from another one than it shows
        int_field(self, "demos_per_task", 2)
        int_field(self, "test_demos_per_task", 1)
        int_field(self, "episode_steps", 1)
        float_field(self, "noise_std", min=0.0)
        tuple_field(self, "architectures", _architecture, "architecture names", unique=True)
        for name in ("iterations_plain_lstm", "iterations_lstm_attention",
                     "iterations_final_state_attention", "batch_tasks", "pairs_per_demo",
                     "iterations_per_epoch", "eval_every_epochs", "curve_episodes",
                     "eval_episodes", "demo_stride", "plain_lstm_hidden",
                     "attention_lstm_hidden", "attention_dim", "mlp_hidden", "threads"):
            int_field(self, name, 1)
        float_field(self, "learning_rate", min=0.0, min_open=True)
        seed_field(self, "seed")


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


def _particle_budget_presets() -> dict[str, ParticleConfig]:
    # The plain LSTM's budget curve (notebook 05): the paper's 1000 demonstrations per task and
    # 50k iterations at N = 4, 7, 10, a curve point of 100 episodes per split every 2 500
    # iterations; the rest as small's particle preset (demo_stride 5 included: the paper's
    # stride 1 costs ~5x per iteration, and paper scale uses it).
    particle = _particle_presets()
    small = dataclasses.replace(
        particle["small"], landmarks=(4, 7, 10), architectures=("plain_lstm",),
        demos_per_task=1000, iterations_plain_lstm=50_000, iterations_per_epoch=50,
        eval_every_epochs=50, curve_episodes=100, eval_episodes=100,
    )
    ci = dataclasses.replace(
        particle["ci"], landmarks=(2, 4), architectures=("plain_lstm",), demos_per_task=20,
        iterations_plain_lstm=60, iterations_per_epoch=10, eval_every_epochs=2,
        curve_episodes=10,
    )
    paper = dataclasses.replace(small, demo_stride=1, test_demos_per_task=100)
    return {"ci": ci, "small": small, "paper": paper}


register("particle_budget", ParticleConfig, _particle_budget_presets())
