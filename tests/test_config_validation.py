"""Configs refuse bad values when they are made (construction, ``dataclasses.replace`` and
``load_config`` overrides alike), naming the config class, the field and the value."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from osil.config import SCALES, config_hash, load_config
from osil.particle.config import ParticleConfig
from osil.stacking.config import StackingConfig, StackingDataConfig

EXPERIMENTS = {"particle": ParticleConfig, "stacking_data": StackingDataConfig,
               "stacking": StackingConfig}
T, V = TypeError, ValueError

# (experiment, field, bad value, exception); at least one case per field
BAD = [
    # ParticleConfig
    ("particle", "landmarks", 5, T),
    ("particle", "landmarks", "23", T),
    ("particle", "landmarks", [2, 11], V),
    ("particle", "landmarks", (1,), V),
    ("particle", "landmarks", (), V),
    ("particle", "landmarks", (3, 3), V),
    ("particle", "landmarks", (2.0,), T),
    ("particle", "demos_per_task", "10", T),
    ("particle", "demos_per_task", 2.5, T),
    ("particle", "demos_per_task", 2.0, T),
    ("particle", "demos_per_task", True, T),
    ("particle", "demos_per_task", -5, V),
    ("particle", "demos_per_task", 0, V),
    ("particle", "demos_per_task", 1, V),
    ("particle", "test_demos_per_task", 0, V),
    ("particle", "episode_steps", 0, V),
    ("particle", "noise_std", "0.1", T),
    ("particle", "noise_std", -0.1, V),
    ("particle", "noise_std", float("nan"), V),
    ("particle", "architectures", ["lstm"], V),
    ("particle", "architectures", "plain_lstm", T),
    ("particle", "architectures", ("plain_lstm", "plain_lstm"), V),
    ("particle", "architectures", (), V),
    ("particle", "iterations_plain_lstm", 0, V),
    ("particle", "iterations_lstm_attention", -1, V),
    ("particle", "iterations_final_state_attention", 1.5, T),
    ("particle", "batch_tasks", 0, V),
    ("particle", "pairs_per_demo", 0, V),
    ("particle", "iterations_per_epoch", 0, V),
    ("particle", "eval_every_epochs", 0, V),
    ("particle", "curve_episodes", 0, V),
    ("particle", "eval_episodes", 0, V),
    ("particle", "demo_stride", 0, V),
    ("particle", "plain_lstm_hidden", 0, V),
    ("particle", "attention_lstm_hidden", 0, V),
    ("particle", "attention_dim", 0, V),
    ("particle", "mlp_hidden", 0, V),
    ("particle", "threads", 0, V),
    ("particle", "threads", "2", T),
    ("particle", "learning_rate", 0.0, V),
    ("particle", "learning_rate", "1e-3", T),
    ("particle", "seed", "abc", T),
    ("particle", "seed", 1.5, T),
    ("particle", "seed", -1, V),
    ("particle", "seed", 2**40, V),
    # StackingDataConfig
    ("stacking_data", "split_seed", -1, V),
    ("stacking_data", "split_seed", "0", T),
    ("stacking_data", "train_max_stages", 0, V),
    ("stacking_data", "test_max_stages", 0, V),
    ("stacking_data", "layouts_per_stage", -1, V),
    ("stacking_data", "demos_per_task", 0, V),
    ("stacking_data", "demos_per_task", 1, V),
    ("stacking_data", "test_demos_per_task", 0, V),
    ("stacking_data", "noise_std", -0.1, V),
    ("stacking_data", "demos_per_shard", 0, V),
    ("stacking_data", "max_attempts_per_demo", 0, V),
    ("stacking_data", "workers", "2", T),
    ("stacking_data", "workers", 0, V),
    ("stacking_data", "demonstrator_max_stages", 0, V),
    ("stacking_data", "demonstrator_episodes", 0, V),
    ("stacking_data", "seed", 2**40, V),
    # StackingConfig
    ("stacking", "data_scale", "huge", V),
    ("stacking", "methods", ["bcc"], V),
    ("stacking", "methods", "bc", T),
    ("stacking", "methods", (), V),
    ("stacking", "max_stages", 0, V),
    ("stacking", "max_stages", 1.0, T),
    ("stacking", "D", 0, V),
    ("stacking", "heads", 0, V),
    ("stacking", "hidden", (), V),
    ("stacking", "hidden", (128, 0), V),
    ("stacking", "hidden", 128, T),
    ("stacking", "hidden", None, T),
    ("stacking", "action_head", "l2", V),
    ("stacking", "bins", (21, 21), V),
    ("stacking", "bins", (11, 11, 11, 1), V),
    ("stacking", "dropout_p", 1.5, V),
    ("stacking", "dropout_p", 1.0, V),
    ("stacking", "dropout_p", -0.1, V),
    ("stacking", "batch_tasks", 0, V),
    ("stacking", "pairs_per_demo", 0, V),
    ("stacking", "bc_iterations", 0, V),
    ("stacking", "dagger_rounds", -1, V),
    ("stacking", "dagger_rounds", 1.5, T),
    ("stacking", "dagger_episodes_per_task", 0, V),
    ("stacking", "dagger_iterations", 0, V),
    ("stacking", "eval_dagger_rounds", 1, T),
    ("stacking", "eval_dagger_rounds", "yes", T),
    ("stacking", "ema_decay", 1.5, V),
    ("stacking", "ema_decay", 1.0, V),
    ("stacking", "dagger_beta", 1.5, V),
    ("stacking", "dagger_beta", -0.5, V),
    ("stacking", "iterations_per_epoch", 0, V),
    ("stacking", "stagewise_every_epochs", -1, V),
    ("stacking", "stagewise_episodes", 0, V),
    ("stacking", "ensemble", 0, V),
    ("stacking", "eval_episodes_per_task", 0, V),
    ("stacking", "round_eval_episodes_per_task", 0, V),
    ("stacking", "eval_steps_per_stage", 0, V),
    ("stacking", "eval_steps_per_stage", 2.5, T),
    ("stacking", "eval_workers", 0, V),
    ("stacking", "train_workers", 0, V),
    ("stacking", "batch_envs", 0, V),
    ("stacking", "torch_threads", 0, V),
    ("stacking", "grip_loss", "bce", V),
    ("stacking", "grip_switch_weight", 0.0, V),
    ("stacking", "attention_init_scale", 0.0, V),
    ("stacking", "pos_scale", -1.0, V),
    ("stacking", "robot_scale", (20.0,), V),
    ("stacking", "robot_scale", (20.0, 0.0), V),
    ("stacking", "robot_scale", 20.0, T),
    ("stacking", "seed", -1, V),
]

PATHS = {
    "construct": lambda exp, kw: EXPERIMENTS[exp](**kw),
    "replace": lambda exp, kw: dataclasses.replace(load_config(exp, "ci"), **kw),
    "load_config": lambda exp, kw: load_config(exp, "ci", **kw),
}


@pytest.fixture(autouse=True)
def _no_scale_switch(monkeypatch):
    monkeypatch.delenv("OSIL_SCALE", raising=False)


@pytest.mark.parametrize("path", list(PATHS))
@pytest.mark.parametrize("experiment,name,value,error", BAD,
                         ids=[f"{e}.{n}={v!r}" for e, n, v, _ in BAD])
def test_bad_value_is_refused_naming_field_and_value(experiment, name, value, error, path):
    if path == "load_config" and value is None:
        pytest.skip("load_config reads None as 'keep the preset'")
    with pytest.raises(error) as info:
        PATHS[path](experiment, {name: value})
    assert type(info.value) is error
    message = str(info.value)
    assert f"{EXPERIMENTS[experiment].__name__}.{name}" in message
    shown = repr(tuple(value)) if isinstance(value, list) else repr(value)
    assert shown in message, message


def test_a_bare_value_for_a_tuple_field_gets_a_hint():
    with pytest.raises(TypeError, match=r"ParticleConfig.landmarks .* write \(5,\)"):
        load_config("particle", "ci", landmarks=5)
    with pytest.raises(TypeError, match=r"write \('bc',\)"):
        StackingConfig(methods="bc")


def test_a_list_passed_as_text_says_to_use_papermills_yaml_option():
    """``papermill -p landmarks "[2, 10]"`` hands the notebook the string '[2, 10]'."""
    with pytest.raises(TypeError, match=r"arrives as text; pass a list with papermill's -y: "
                                        r"`-y \"landmarks: \[2, 10\]\"`"):
        load_config("particle", "ci", landmarks="[2, 10]")


def test_optional_fields_say_what_none_means():
    with pytest.raises(ValueError, match=r"max_stages must be >= 1, got 0 \(or None: all"):
        StackingConfig(max_stages=0)
    with pytest.raises(ValueError, match=r"or None: eval_episodes_per_task"):
        StackingConfig(round_eval_episodes_per_task=0)


def test_all_nine_presets_construct_and_survive_replace():
    for experiment, cls in EXPERIMENTS.items():
        for scale in SCALES:
            cfg = load_config(experiment, scale)
            assert type(cfg) is cls
            assert dataclasses.replace(cfg) == cfg  # its own values pass its checks
            assert config_hash(dataclasses.replace(cfg)) == config_hash(cfg)


def test_valid_overrides_still_work_and_are_normalised():
    cfg = load_config("stacking", "ci", methods=["bc", "bc"], bins=[np.int64(5), 5, 5, 3],
                      max_stages=1, seed=np.int64(3), dropout_p=0, robot_scale=[1, 2],
                      dagger_rounds=0, dagger_beta=1.0, ema_decay=0.0,
                      stagewise_every_epochs=0, eval_dagger_rounds=np.bool_(False))
    assert cfg.methods == ("bc", "bc") and cfg.bins == (5, 5, 5, 3)
    assert type(cfg.seed) is int and type(cfg.bins[0]) is int
    assert type(cfg.dropout_p) is float and cfg.robot_scale == (1.0, 2.0)
    assert cfg.eval_dagger_rounds is False and cfg.max_stages == 1
    plain = load_config("stacking", "ci", methods=("bc", "bc"), bins=(5, 5, 5, 3), max_stages=1,
                        seed=3, dropout_p=0.0, robot_scale=(1.0, 2.0), dagger_rounds=0,
                        dagger_beta=1.0, ema_decay=0.0, stagewise_every_epochs=0,
                        eval_dagger_rounds=False)
    assert cfg == plain and config_hash(cfg) == config_hash(plain)
    small = load_config("stacking", "small")
    assert small.dropout_p != StackingConfig().dropout_p
    assert load_config("stacking", "small", dropout_p=None) == small  # None = keep
    assert StackingConfig(max_stages=None, round_eval_episodes_per_task=None).max_stages is None

    p = load_config("particle", "ci", landmarks=[3, np.int32(10)], demos_per_task=2,
                    architectures=["final_state_attention"], noise_std=0, seed=2**32 - 1)
    assert p.landmarks == (3, 10) and p.architectures == ("final_state_attention",)
    assert p.noise_std == 0.0 and p.demos_per_task == 2 and p.seed == 2**32 - 1
    d = load_config("stacking_data", "ci", layouts_per_stage=0, demos_per_task=2,
                    noise_std=np.float32(0.25), workers=np.int8(1))
    assert d.layouts_per_stage == 0 and d.noise_std == 0.25 and type(d.workers) is int
    assert type(d.noise_std) is float


def test_default_architectures_are_every_architecture():
    """The config checks names outside its default without importing the models (torch)
    only because its default is the full list."""
    from osil.particle.models import ARCHITECTURES

    assert ParticleConfig().architectures == ARCHITECTURES


def test_importing_the_configs_does_not_import_torch():
    code = "import sys, osil.config; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
