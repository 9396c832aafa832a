"""What a cached result was made from: the one rule every cache in osil follows.

A cached artefact (dataset, checkpoint, DAgger rollouts, evaluation, stage-wise point) is reused
only if everything that determines it is unchanged. Its key (the hash in its folder or file name)
covers

* the config fields it reads (``osil.config.config_hash`` of them),
* the data it read (the key of that data, which is itself built by this rule),
* the weights it evaluates or rolls out: :func:`state_digest`, a sha256 of the tensors' bytes
  (not a float sum, which two different networks can share),
* the code that computes it: :func:`code_version` of a named set of modules (:data:`CODE`), a
  hash of their source with comments, docstrings and formatting removed (the parsed syntax tree),
  and the versions of the packages whose numerics it depends on (:data:`PACKAGES`).

So editing an outcome tolerance, the steps per stage, the evaluation runner or the demonstrator
moves every result that depends on it to a new key (the old files stay on disk, unused); editing
a comment or a docstring moves nothing. The module sets are deliberately wide (a whole module,
not the one function that mattered): a cache that misses too often costs a rerun, one that hits
wrongly costs a wrong number.

Settings that change only speed (worker processes, lockstep batch size, torch threads of an
evaluation) are not part of any key: every episode draws its randomness from (seed, task,
episode index) alone, so they cannot change results (tested).
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import importlib.metadata
import inspect
from collections.abc import Iterable, Mapping
from functools import lru_cache

import numpy as np

# Packages whose versions change numbers: physics, the Fetch model's files, array and tensor
# arithmetic, the HDF5 reader.
PACKAGES = ("numpy", "torch", "mujoco", "dm-control", "gymnasium-robotics", "h5py")

_STACKING_WORLD = (
    "osil.stacking.task", "osil.stacking.entities", "osil.stacking.fetch",
    "osil.stacking.outcomes", "osil.stacking.layouts", "osil.stacking.actions",
)
_STACKING_LEARNING = (
    "osil.stacking.network", "osil.stacking.policy", "osil.stacking.dagger",
    "osil.stacking.evaluation", "osil.stacking.experiment", "osil.stacking.methods",
    "osil.nn.attention", "osil.nn.weightnorm", "osil.nn", "osil.data.sampler", "osil.train",
)
_PARTICLE = (
    "osil.particle.env", "osil.particle.demonstrator", "osil.particle.experiment",
)

# The code each kind of artefact depends on. ``module:name`` names one function or class of a
# module (for modules that hold much else, e.g. seed_for in osil.config).
CODE: dict[str, tuple[str, ...]] = {
    # demonstrations: the world, the scripted demonstrator, the collection loop and the file
    # layout; the demonstrator evaluation (Demo column) reads the same code
    "stacking_data": (*_STACKING_WORLD, "osil.stacking.demonstrator", "osil.stacking.dataset",
                      "osil.data.hdf5", "osil.data.collect", "osil.config:seed_for"),
    # policies (checkpoints with their stage-wise points, DAgger rollouts) and evaluations:
    # the learning code plus the world they act in (the data key brings the data's own code)
    "stacking_policy": (*_STACKING_WORLD, "osil.stacking.demonstrator", *_STACKING_LEARNING,
                        "osil.config:seed_for"),
    "particle_data": (*_PARTICLE, "osil.data.hdf5", "osil.config:seed_for"),
    "particle_policy": (*_PARTICLE, "osil.particle.models", "osil.nn.attention",
                        "osil.nn.weightnorm", "osil.nn", "osil.data.sampler", "osil.train",
                        "osil.config:seed_for"),
}


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(
                    getattr(body[0], "value", None), ast.Constant) and isinstance(
                    body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def source_fingerprint(source: str) -> str:
    """sha256 of ``source``'s syntax tree without docstrings: comments, docstrings and
    formatting do not change it; any change to what the code does does."""
    tree = _strip_docstrings(ast.parse(source))
    return hashlib.sha256(ast.dump(tree, include_attributes=False).encode()).hexdigest()


def _source_of(name: str) -> str:
    module_name, _, attr = name.partition(":")
    module = importlib.import_module(module_name)
    obj = getattr(module, attr) if attr else module
    import textwrap

    return textwrap.dedent(inspect.getsource(obj))


@lru_cache(maxsize=None)
def _package_versions() -> tuple[tuple[str, str], ...]:
    out = []
    for pkg in PACKAGES:
        try:
            out.append((pkg, importlib.metadata.version(pkg)))
        except importlib.metadata.PackageNotFoundError:
            out.append((pkg, "absent"))
    return tuple(out)


@lru_cache(maxsize=None)
def _code_version(names: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    for name in sorted(set(names)):
        h.update(name.encode() + b"\0" + source_fingerprint(_source_of(name)).encode() + b"\0")
    for pkg, version in _package_versions():
        h.update(f"{pkg}=={version}\0".encode())
    return h.hexdigest()[:16]


def code_version(kind: str) -> str:
    """A short hash of the code (:data:`CODE` ``[kind]``) and package versions behind an
    artefact of ``kind``; computed once per process."""
    if kind not in CODE:
        raise ValueError(f"unknown artefact kind {kind!r}: choose one of {sorted(CODE)}")
    return _code_version(CODE[kind])


def clear_cache() -> None:
    """Forget the computed code versions (after editing source in a running process)."""
    _code_version.cache_clear()


def state_digest(state: Mapping[str, object] | object) -> str:
    """sha256 (hex) of a ``state_dict`` (or a module's): every tensor's name, dtype, shape and
    bytes in key order. Two networks share it only if their weights are bit-identical."""
    if hasattr(state, "state_dict"):
        state = state.state_dict()
    h = hashlib.sha256()
    for key in sorted(state):
        value = state[key]
        if hasattr(value, "detach"):  # torch tensor
            arr = value.detach().cpu().contiguous().numpy()
        else:
            arr = np.asarray(value)
        arr = np.ascontiguousarray(arr)
        h.update(f"{key}|{arr.dtype.str}|{arr.shape}\0".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def demos_digest(demos: Mapping[str, Iterable[object]]) -> str:
    """sha256 (hex) of in-memory demonstrations (``{task: [Demo]}``): every array and attribute,
    in task and demonstration order (for data that has no file key, e.g. in tests)."""
    h = hashlib.sha256()
    for task in sorted(demos):
        h.update(f"task {task}\0".encode())
        for d in demos[task]:
            for group, arrays in (("obs", d.obs), ("extras", d.extras),
                                  ("actions", {"": d.actions})):
                for key in sorted(arrays):
                    arr = np.ascontiguousarray(arrays[key])
                    h.update(f"{group}/{key}|{arr.dtype.str}|{arr.shape}\0".encode())
                    h.update(arr.tobytes())
            h.update(repr(sorted(d.attrs.items())).encode())
    return h.hexdigest()
