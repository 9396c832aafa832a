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
        <extra>                (T, ...) or (S,) arrays a family adds, e.g. actions_clean (T, A)
                               float32, stage_ends (S,) int32 (stacking: index of the last frame of
                               each stage, for the Snapshot conditioning)

Demonstrations are numbered ``demo_0 .. demo_{n-1}`` within a task, in collection order.

Checksums: every group (the root, ``/data``, tasks, demonstrations, ``obs``) also carries a
``checksum`` attribute, a JSON object ``{"path": the group's own path, "attrs": sha256 of its
other attributes, "members": {name: "group" | {"dtype", "shape", "sha256"}}}``: the names of its
children and, for each dataset, its dtype, shape and the sha256 of its bytes. Opening a file
checks the root, ``/data`` and every task group against their records; loading a demonstration
checks its groups the same way and every array it returns (dtype, shape and digest after the
read). So a damaged file never loads a different config, layout or value: any mismatch, and any
HDF5 error or undecodable value met while opening or reading, raises
:class:`CorruptDemoFileError` (both a :class:`SchemaError` and an
:class:`osil.io.CorruptFileError`), which names the file and says to delete it (it is collected
again). Files are written in HDF5's 1.10 format (``libver=("v110", "latest")``), whose object
headers, B-trees and heaps carry HDF5's own checksums, so damaged metadata mostly fails inside
HDF5 before it is interpreted (a damaged shape, say, cannot allocate a huge array); attribute
strings live in HDF5's global heap, which has no checksum, hence the records. Digests were chosen
over HDF5's ``fletcher32`` filter, which needs chunked storage and covers array bytes only, so
attributes and structure would need a second rule anyway. Measured cost on a stacking-like file
of 1440 demonstrations (13k arrays, 83 MB): writing 1.6 -> 2.9 s, reading everything 2.2 -> 2.5 s.

Writes are atomic: a file is written under a temporary name and renamed into place, so a killed
write leaves the previous file (or none), never half of one. A file written under another schema
version (version 1 files have no checksums) is refused with :class:`SchemaError`, which says how
to regenerate it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from osil.io import CorruptFileError, atomic_write_bytes

SCHEMA_VERSION = 2
CHECKSUM_ATTR = "checksum"
# the 1.10 file format: object headers, B-trees and heaps with HDF5's own checksums
LIBVER = ("v110", "latest")


class SchemaError(ValueError):
    """A demonstration file from another schema version, or not a demonstration file at all."""


class CorruptDemoFileError(SchemaError, CorruptFileError):
    """A demonstration file that is damaged: unreadable by HDF5, or whose attributes, structure
    or arrays do not match their checksums. Both a :class:`SchemaError` (callers that redo a
    stale file redo a damaged one too) and an :class:`osil.io.CorruptFileError`."""

    def __init__(self, path: str | Path, reason: str):
        CorruptFileError.__init__(self, path, reason, fix="delete it; it will be collected again")

    def __reduce__(self):
        return type(self), (self.path, self.reason)


class _RequestError(KeyError):
    """A request the file cannot answer (no such task, demonstration or key): the caller's error,
    passed through unchanged where read errors become :class:`CorruptDemoFileError`."""


@dataclass(eq=False)  # identity comparison: arrays have no single truth value
class StoredDemo:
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


def _digest(data) -> str:
    return hashlib.sha256(data).hexdigest()


def _array_digest(a: np.ndarray) -> str:
    if a.dtype.kind == "O":  # variable-length values: no fixed bytes, hash their repr
        return _digest(repr(a.tolist()).encode())
    return _digest(np.ascontiguousarray(a).reshape(-1).view(np.uint8))


def _array_record(a: np.ndarray) -> dict[str, Any]:
    a = np.asarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "sha256": _array_digest(a)}


def _attrs_digest(raw: Mapping[str, Any]) -> str:
    """sha256 of attributes as h5py returns them (type, shape and bytes of each value)."""
    items = []
    for key in sorted(raw):
        if key == CHECKSUM_ATTR:
            continue
        value = raw[key]
        if isinstance(value, str):
            items.append([key, "str", value])
        elif isinstance(value, bytes):
            items.append([key, "bytes", value.hex()])
        else:
            a = np.asarray(value)
            items.append([key, a.dtype.str, list(a.shape), _array_digest(a)])
    return _digest(json.dumps(items).encode())


def _seal(group, members: Mapping[str, Any]) -> None:
    """Store ``group``'s checksum record (call after its attributes and children are written)."""
    record = {"path": group.name, "attrs": _attrs_digest(dict(group.attrs.items())),
              "members": dict(members)}
    group.attrs[CHECKSUM_ATTR] = json.dumps(record)


def _write_array(group, name: str, value, compression: str | None) -> dict[str, Any]:
    a = np.asarray(value)
    ds = group.create_dataset(name, data=a, compression=compression)
    if a.dtype.kind not in "biufcS":  # h5py converts others (e.g. variable-length strings):
        a = np.asarray(ds[()])  # record what a reader gets back
    return _array_record(a)


def _decode_attrs(items) -> dict[str, Any]:
    out = {}
    for key, value in items:
        if key == CHECKSUM_ATTR:
            continue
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
    demos: Mapping[str, Iterable[StoredDemo]],
    *,
    family: str,
    env_kwargs: Mapping[str, Any],
    config: Mapping[str, Any] | None = None,
    config_hash: str = "",
    task_attrs: Mapping[str, Mapping[str, Any]] | None = None,
    compression: str | None = None,
) -> Path:
    """Write ``{task: [StoredDemo, ...]}`` to ``path`` atomically; returns the path."""
    from osil import __version__

    path = Path(path)
    # The file is built in memory (HDF5's core driver, nothing on disk) and its image written
    # by atomic_write_bytes: a device that fills up then fails one plain write, which leaves no
    # file and raises DiskFullError, instead of failing inside HDF5, whose flushes then fail
    # again on every handle and crash the interpreter at exit. Memory: the file's size, once.
    with h5py.File(f"{path.name}.image", "w", libver=LIBVER, driver="core",
                   backing_store=False) as f:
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
            k = -1
            for k, demo in enumerate(task_demos):
                g = group.create_group(f"demo_{k}")
                _write_attrs(g, {"num_steps": demo.num_steps, **demo.attrs})
                obs = g.create_group("obs")
                _seal(obs, {key: _write_array(obs, key, value, compression)
                            for key, value in demo.obs.items()})
                members = {"obs": "group",
                           "actions": _write_array(g, "actions", demo.actions, compression)}
                for key, value in demo.extras.items():
                    members[key] = _write_array(g, key, value, compression)
                _seal(g, members)
            _seal(group, {f"demo_{i}": "group" for i in range(k + 1)})
        _seal(data, {task: "group" for task in data})
        _seal(f, {"data": "group"})
        f.flush()
        image = f.id.get_file_image()
    atomic_write_bytes(path, image)
    return path


class DemoFile:
    """Reads a demonstration file, refusing one of another schema version or family, and
    checking everything it reads against the file's checksums (:class:`CorruptDemoFileError`)."""

    def __init__(self, path: str | Path, family: str | None = None):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(
                f"no demonstration file at {self.path}: collect it first (the notebooks and "
                "osil.particle.data.get_dataset / osil.stacking.data.dataset create it)"
            )
        with self._reading():
            try:
                f = h5py.File(self.path, "r")
            except OSError as exc:
                raise CorruptDemoFileError(
                    self.path, f"is not a readable HDF5 file ({exc})") from exc
            with f:
                raw = dict(f.attrs.items())
                decoded = _decode_attrs(raw.items())
                version = decoded.get("schema_version")
                if version != SCHEMA_VERSION:
                    raise SchemaError(
                        f"{self.path} was written with demonstration schema version {version!r}, "
                        f"but this osil reads version {SCHEMA_VERSION}. Delete the file (or its "
                        "cache folder) and collect the demonstrations again, or read it with the "
                        "osil version that wrote it "
                        f"({decoded.get('osil_version', 'unknown')})."
                    )
                self.attrs, _ = self._check_group(f, raw)
                _, tasks = self._check_group(self._child(f, "data", "group"))
                self._counts, self.task_attrs = {}, {}
                for task in tasks:
                    self.task_attrs[task], demos = self._check_group(
                        self._child(f["data"], task, "group"))
                    if sorted(demos) != sorted(f"demo_{k}" for k in range(len(demos))):
                        raise CorruptDemoFileError(
                            self.path, f"is corrupt (/data/{task} holds {sorted(demos)})")
                    self._counts[task] = len(demos)
        if family is not None and self.attrs.get("family") != family:
            raise SchemaError(
                f"{self.path} holds {self.attrs.get('family')!r} demonstrations, not {family!r}"
            )
        self.env_kwargs = self.attrs.get("env_kwargs") or {}

    @contextlib.contextmanager
    def _reading(self):
        """Turn any error met while reading the file into :class:`CorruptDemoFileError`."""
        try:
            yield
        except (SchemaError, _RequestError, MemoryError):
            raise
        except Exception as exc:  # h5py's OSError/KeyError/RuntimeError, undecodable values...
            raise CorruptDemoFileError(
                self.path, f"is corrupt ({type(exc).__name__}: {exc})") from exc

    def _corrupt(self, where: str, what: str) -> CorruptDemoFileError:
        return CorruptDemoFileError(self.path, f"is corrupt ({where}: {what})")

    def _check_group(self, g, raw: dict | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        """``g``'s decoded attributes and checksum records of its members (in the file's order,
        as h5py iterates them), after checking both against ``g``."""
        raw = dict(g.attrs.items()) if raw is None else raw
        if CHECKSUM_ATTR not in raw:
            raise self._corrupt(g.name, "no checksum attribute")
        record = json.loads(raw[CHECKSUM_ATTR])
        members = record["members"]
        if record["path"] != g.name:  # the group reached is the one written at this path
            raise self._corrupt(g.name, f"it holds the group written at {record['path']}")
        if _attrs_digest(raw) != record["attrs"]:
            raise self._corrupt(g.name, "its attributes do not match their checksum")
        names = list(g)
        if not isinstance(members, dict) or sorted(names) != sorted(members):
            raise self._corrupt(g.name, f"it holds {sorted(names)}, its checksum lists "
                                        f"{sorted(members) if isinstance(members, dict) else '?'}")
        return _decode_attrs(raw.items()), {name: members[name] for name in names}

    def _child(self, g, name: str, kind: str):
        child = g[name]
        if not isinstance(child, h5py.Group if kind == "group" else h5py.Dataset):
            raise self._corrupt(child.name, f"not a {kind}")
        return child

    def _read_array(self, g, name: str, record: Any) -> np.ndarray:
        ds = self._child(g, name, "dataset")
        if not isinstance(record, dict):
            raise self._corrupt(ds.name, "its checksum record is not a dataset's")
        # (HDF5 checks the dataspace itself in this format: a damaged shape fails in ds[()]
        # before anything is allocated, so dtype and shape are compared after the read)
        value = ds[()]
        a = np.asarray(value)
        if a.dtype.str != record["dtype"] or list(a.shape) != record["shape"]:
            raise self._corrupt(ds.name, f"{a.dtype.str} {a.shape} is not the "
                                         f"{record['dtype']} {tuple(record['shape'])} written")
        if _array_digest(a) != record["sha256"]:
            raise self._corrupt(ds.name, "its data does not match its sha256 checksum")
        return value

    @property
    def tasks(self) -> list[str]:
        return list(self._counts)

    def num_demos(self, task: str) -> int:
        return self._counts[task]

    def __len__(self) -> int:
        return sum(self._counts.values())

    def _load_group(self, g, obs_keys: Sequence[str] | None = None,
                    extras: Sequence[str] | None = None) -> StoredDemo:
        attrs, members = self._check_group(g)
        obs_group = self._child(g, "obs", "group")
        _, obs_members = self._check_group(obs_group)
        have_obs = list(obs_members)
        have_extras = [key for key in members if key not in ("obs", "actions")]
        for want, have, what in ((obs_keys, have_obs, "obs"), (extras, have_extras, "extras")):
            missing = [key for key in (want or ()) if key not in have]
            if missing:
                raise _RequestError(
                    f"{self.path}:{g.name} has no {what} {missing} (it has {have}): ask for "
                    f"those it has, or None for all of them"
                )
        obs = {key: self._read_array(obs_group, key, obs_members[key])
               for key in (have_obs if obs_keys is None else obs_keys)}
        ext = {key: self._read_array(g, key, members[key])
               for key in (have_extras if extras is None else extras)}
        actions = self._read_array(g, "actions", members.get("actions"))
        return StoredDemo(obs=obs, actions=actions, extras=ext, attrs=attrs)

    def load(self, task: str, k: int, obs_keys: Sequence[str] | None = None,
             extras: Sequence[str] | None = None) -> StoredDemo:
        """Demonstration ``k`` of ``task``; ``obs_keys`` / ``extras``: only these (None: all)."""
        if not 0 <= k < self._counts.get(task, 0):
            raise _RequestError(f"{self.path} has no demonstration {k} of task {task!r} (it has "
                                f"{self._counts.get(task, 0)}; tasks: {self.tasks})")
        with self._reading(), h5py.File(self.path, "r") as f:
            return self._load_group(f["data"][task][f"demo_{k}"], obs_keys, extras)

    def load_all(self, obs_keys: Sequence[str] | None = None,
                 extras: Sequence[str] | None = None) -> dict[str, list[StoredDemo]]:
        """Every demonstration, in memory: ``{task: [demo_0, demo_1, ...]}``. ``obs_keys`` /
        ``extras``: keep only these observations / extras (None: all; a missing one raises
        KeyError), e.g. what a policy reads, to hold a large file in less memory."""
        out = {}
        with self._reading(), h5py.File(self.path, "r") as f:
            for task, n in self._counts.items():
                group = f["data"][task]
                out[task] = [self._load_group(group[f"demo_{k}"], obs_keys, extras)
                             for k in range(n)]
        return out
