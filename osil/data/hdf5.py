"""The project's demonstration file: one HDF5 layout shared by every task family.

Layout (robomimic-like; schema version :data:`SCHEMA_VERSION`)::

    /                          attrs: schema_version, family, env_kwargs (JSON), config (JSON),
                                      config_hash, created, osil_version
    /data/<task>/              attrs: that task's own description (JSON-able values), e.g.
                                      target=3 (particle) or layout="ab cde" (stacking)
    /data/<task>/demo_<k>/     attrs: seed, num_steps, success and any per-demo values
        obs/<key>              (T + 1, ...) float32: the observation before each of the T actions,
                               plus the final observation after the last action
        actions                (T, A) float32: the (noisy) action actually applied
        <extra>                (T, ...) or (S,) arrays a family adds, e.g. actions_discrete (T, A)
                               int16, stage_ends (S,) int32 (stacking: index of the last frame of
                               each stage, for the Snapshot conditioning)

Demonstrations are numbered ``demo_0 .. demo_{n-1}`` within a task, in collection order.

Writes are atomic: a file is written under a temporary name and renamed into place, so a killed
write leaves the previous file (or none), never half of one. A file written under another schema
version is refused with :class:`SchemaError`, which says how to regenerate it.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from osil.io import temp_path_for

SCHEMA_VERSION = 1


class SchemaError(ValueError):
    """A demonstration file from another schema version, or not a demonstration file at all."""


@dataclass(eq=False)  # identity comparison: arrays have no single truth value
class Demo:
    """One demonstration: ``obs[key]`` is ``(T + 1, ...)``, ``actions`` is ``(T, A)``."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    def __post_init__(self):
        for key, value in self.obs.items():
            if value.shape[0] != self.actions.shape[0] + 1:
                raise ValueError(
                    f"obs[{key!r}] has {value.shape[0]} frames but there are "
                    f"{self.actions.shape[0]} actions: store T + 1 observations for T actions "
                    "(the last one is the state after the final action)"
                )


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _write_attrs(obj, attrs: Mapping[str, Any]) -> None:
    for key, value in attrs.items():
        value = _jsonable(value)
        if isinstance(value, (dict, list)):
            obj.attrs[key] = json.dumps(value)
        elif value is None:
            obj.attrs[key] = "null"
        else:
            obj.attrs[key] = value


def _read_attrs(obj) -> dict[str, Any]:
    out = {}
    for key, value in obj.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        if isinstance(value, str) and value[:1] in "[{" or value == "null":
            try:
                value = json.loads(value)
            except (json.JSONDecodeError, TypeError):
                pass
        elif isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out


def write_demos(
    path: str | Path,
    demos: Mapping[str, Iterable[Demo]],
    *,
    family: str,
    env_kwargs: Mapping[str, Any],
    config: Mapping[str, Any] | None = None,
    config_hash: str = "",
    task_attrs: Mapping[str, Mapping[str, Any]] | None = None,
    compression: str | None = None,
) -> Path:
    """Write ``{task: [Demo, ...]}`` to ``path`` atomically; returns the path."""
    from osil import __version__

    path = Path(path)
    tmp = temp_path_for(path)
    try:
        with h5py.File(tmp, "w") as f:
            _write_attrs(
                f,
                {
                    "schema_version": SCHEMA_VERSION,
                    "family": family,
                    "env_kwargs": dict(env_kwargs),
                    "config": json.loads(json.dumps(dict(config or {}), default=str)),
                    "config_hash": config_hash,
                    "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                    "osil_version": __version__,
                },
            )
            data = f.create_group("data")
            for task, task_demos in demos.items():
                group = data.create_group(task)
                _write_attrs(group, (task_attrs or {}).get(task, {}))
                for k, demo in enumerate(task_demos):
                    g = group.create_group(f"demo_{k}")
                    _write_attrs(g, {"num_steps": demo.num_steps, **demo.attrs})
                    obs = g.create_group("obs")
                    for key, value in demo.obs.items():
                        obs.create_dataset(key, data=value, compression=compression)
                    g.create_dataset("actions", data=demo.actions, compression=compression)
                    for key, value in demo.extras.items():
                        g.create_dataset(key, data=value, compression=compression)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


class DemoFile:
    """Reads a demonstration file, refusing one of another schema version or family."""

    def __init__(self, path: str | Path, family: str | None = None):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(
                f"no demonstration file at {self.path}: collect it first (the notebooks and "
                "osil.particle.data.get_dataset / osil.stacking.dataset create it)"
            )
        try:
            with h5py.File(self.path, "r") as f:
                self.attrs = _read_attrs(f)
                self._counts = {t: len(f["data"][t]) for t in f["data"]} if "data" in f else None
                self.task_attrs = {t: _read_attrs(f["data"][t]) for t in self._counts or {}}
        except OSError as exc:
            raise SchemaError(
                f"{self.path} is not a readable HDF5 file ({exc}); delete it and collect again"
            ) from exc
        version = self.attrs.get("schema_version")
        if version != SCHEMA_VERSION or self._counts is None:
            raise SchemaError(
                f"{self.path} was written with demonstration schema version {version!r}, but this "
                f"osil reads version {SCHEMA_VERSION}. Delete the file (or its cache folder) and "
                "collect the demonstrations again, or read it with the osil version that wrote it "
                f"({self.attrs.get('osil_version', 'unknown')})."
            )
        if family is not None and self.attrs.get("family") != family:
            raise SchemaError(
                f"{self.path} holds {self.attrs.get('family')!r} demonstrations, not {family!r}"
            )
        self.env_kwargs = self.attrs.get("env_kwargs") or {}

    @property
    def tasks(self) -> list[str]:
        return list(self._counts)

    def num_demos(self, task: str) -> int:
        return self._counts[task]

    def __len__(self) -> int:
        return sum(self._counts.values())

    def _load_group(self, g, obs_keys: Sequence[str] | None = None,
                    extras: Sequence[str] | None = None) -> Demo:
        have_obs = list(g["obs"])
        have_extras = [key for key in g if key not in ("obs", "actions")]
        for want, have, what in ((obs_keys, have_obs, "obs"), (extras, have_extras, "extras")):
            missing = [key for key in (want or ()) if key not in have]
            if missing:
                raise KeyError(
                    f"{self.path}:{g.name} has no {what} {missing} (it has {have}): ask for "
                    f"those it has, or None for all of them"
                )
        obs = {key: g["obs"][key][()] for key in (have_obs if obs_keys is None else obs_keys)}
        ext = {key: g[key][()] for key in (have_extras if extras is None else extras)}
        return Demo(obs=obs, actions=g["actions"][()], extras=ext, attrs=_read_attrs(g))

    def load(self, task: str, k: int, obs_keys: Sequence[str] | None = None,
             extras: Sequence[str] | None = None) -> Demo:
        """Demonstration ``k`` of ``task``; ``obs_keys`` / ``extras``: only these (None: all)."""
        with h5py.File(self.path, "r") as f:
            return self._load_group(f["data"][task][f"demo_{k}"], obs_keys, extras)

    def load_all(self, obs_keys: Sequence[str] | None = None,
                 extras: Sequence[str] | None = None) -> dict[str, list[Demo]]:
        """Every demonstration, in memory: ``{task: [demo_0, demo_1, ...]}``. ``obs_keys`` /
        ``extras``: keep only these observations / extras (None: all; a missing one raises
        KeyError), e.g. what a policy reads, to hold a large file in less memory."""
        out = {}
        with h5py.File(self.path, "r") as f:
            for task in f["data"]:
                group = f["data"][task]
                out[task] = [self._load_group(group[f"demo_{k}"], obs_keys, extras)
                             for k in range(len(group))]
        return out
