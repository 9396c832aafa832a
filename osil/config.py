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
import importlib
import json
import numbers
import os
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from osil.validate import check_choice, check_float, check_int, check_seed

SCALES = ("ci", "small", "paper")


def field_label(cfg, name: str) -> str:
    return f"{type(cfg).__name__}.{name}"


def store_field(cfg, name: str, value: Any) -> None:
    object.__setattr__(cfg, name, value)  # the configs are frozen


def int_field(cfg, name: str, min: int, max: int | None = None) -> None:
    store_field(cfg, name, check_int(field_label(cfg, name), getattr(cfg, name), min=min, max=max))


def optional_int_field(cfg, name: str, min: int, none: str) -> None:
    """An int >= ``min`` or None (``none``: what None means, for the message)."""
    value = getattr(cfg, name)
    if value is None:
        return
    try:
        store_field(cfg, name, check_int(field_label(cfg, name), value, min=min))
    except (TypeError, ValueError) as e:
        raise type(e)(f"{e} (or None: {none})") from None


def float_field(cfg, name: str, **bounds) -> None:
    store_field(cfg, name, check_float(field_label(cfg, name), getattr(cfg, name), **bounds))


def choice_field(cfg, name: str, choices) -> None:
    check_choice(field_label(cfg, name), getattr(cfg, name), choices)


def bool_field(cfg, name: str) -> None:
    value = getattr(cfg, name)
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{field_label(cfg, name)} must be True or False, got {value!r} "
                        f"({type(value).__name__})")
    store_field(cfg, name, bool(value))


def seed_field(cfg, name: str) -> None:
    store_field(cfg, name, check_seed(field_label(cfg, name), getattr(cfg, name)))


def tuple_field(cfg, name: str, check_item: Callable[[str, Any], Any], what: str, *,
           length: int | None = None, unique: bool = False) -> None:
    """A non-empty tuple (a list is taken as one) of ``what``, each entry passed through
    ``check_item(label, entry)``; ``length``: exactly that many; ``unique``: no repeats."""
    label, value = field_label(cfg, name), getattr(cfg, name)
    if isinstance(value, list):
        value = tuple(value)
    if not isinstance(value, tuple):
        if isinstance(value, str) and value.strip()[:1] in "[(":
            # papermill's -p passes every value as text; only -y parses lists
            hint = (f": a notebook parameter given as `-p {name} \"{value}\"` arrives as text; "
                    f"pass a list with papermill's -y: `-y \"{name}: {value}\"`")
        elif isinstance(value, (str, numbers.Number)):
            hint = f": for a single entry write ({value!r},)"
        else:
            hint = ""
        raise TypeError(f"{label} must be a tuple of {what}, got {value!r} "
                        f"({type(value).__name__}){hint}")
    if length is not None and len(value) != length:
        raise ValueError(f"{label} must have exactly {length} entries, {what}; got {value!r}")
    if not value:
        raise ValueError(f"{label} must be a non-empty tuple of {what}, got ()")
    items = []
    for i, v in enumerate(value):
        try:
            items.append(check_item(f"{label}[{i}]", v))
        except (TypeError, ValueError) as e:
            raise type(e)(f"{e} ({name} = {value!r})") from None
    if unique and len(set(items)) < len(items):
        raise ValueError(f"{label} must list each entry once, got {value!r}")
    store_field(cfg, name, tuple(items))


def positive_int(label: str, value: Any) -> int:
    return check_int(label, value, min=1)


def positive_float(label: str, value: Any) -> float:
    return check_float(label, value, min=0.0, min_open=True)


@dataclass(frozen=True)
class _Registry:
    configs: dict[str, type] = field(default_factory=dict)
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)


_REGISTRY = _Registry()

# Where each experiment's config and presets live: a family registers them when its config
# module is imported, which load_config does on first use. Names, not imports: this module sits
# below every family and imports none of them.
FAMILY_CONFIGS = {
    "particle": "osil.particle.config",
    "particle_budget": "osil.particle.config",
    "stacking_data": "osil.stacking.config",
    "stacking": "osil.stacking.config",
    "stacking_studies": "osil.stacking.config",
}


def register(name: str, cls: type, presets: dict[str, Any]) -> None:
    """Register an experiment config class and its ``ci``/``small``/``paper`` presets."""
    missing = set(SCALES) - set(presets)
    if missing:
        raise ValueError(f"experiment {name!r} lacks presets for scales {sorted(missing)}")
    _REGISTRY.configs[name] = cls
    _REGISTRY.presets[name] = presets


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

    Raises ``ValueError`` naming the unknown experiment, scale or field and the valid choices;
    a bad value is refused by the config class itself (``TypeError`` / ``ValueError`` naming the
    field, the value and what is allowed). A list given for a tuple field is taken as a tuple.
    """
    if experiment not in _REGISTRY.configs and experiment in FAMILY_CONFIGS:
        importlib.import_module(FAMILY_CONFIGS[experiment])  # registers its presets
    if experiment not in _REGISTRY.configs:
        raise ValueError(
            f"unknown experiment {experiment!r}: choose one of "
            f"{sorted(set(_REGISTRY.configs) | set(FAMILY_CONFIGS))}"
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
        changes[key] = value  # checked (and lists made tuples) by the config's __post_init__
    return dataclasses.replace(base, **changes)


def config_dict(cfg) -> dict[str, Any]:
    """A JSON-ready dict of a config (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def seed_for(seed: int, *parts) -> int:
    """A 32-bit seed derived from ``seed`` and a description of its use (data split, task,
    architecture, evaluation point...), so changing one part of an experiment does not
    reshuffle the others."""
    return zlib.crc32(repr((seed, *parts)).encode())


def config_hash(obj: Any, length: int = 12) -> str:
    """A stable short hash of a config, a dict of settings, or a mix of both (cache keys)."""
    if dataclasses.is_dataclass(obj):
        obj = {"__class__": type(obj).__name__, **config_dict(obj)}
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]
