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
from collections.abc import Mapping
from functools import lru_cache

import numpy as np

# Packages whose versions change numbers: physics, the Fetch model's files, array and tensor
# arithmetic, the HDF5 reader.
PACKAGES = ("numpy", "torch", "mujoco", "dm-control", "gymnasium-robotics", "h5py")

_STACKING_WORLD = tuple(f"osil.stacking.world.{m}" for m in (
    "task", "entities", "fetch", "outcomes", "layouts", "actions")) + ("osil.validate",)
_STACKING_LEARNING = (
    *(f"osil.stacking.learning.{m}" for m in (
        "network", "policy", "dagger", "lockstep", "evaluation", "runs", "training", "sharding",
        "experiment")),
    "osil.stacking.data.splits", "osil.stacking.methods",
    "osil.nn.attention", "osil.nn.scoring", "osil.nn.scoring_kernel", "osil.nn.weightnorm",
    "osil.nn", "osil.data.sampler",
    "osil.train",
)
_PARTICLE = (
    "osil.particle.env", "osil.particle.demonstrator", "osil.particle.experiment",
    "osil.validate",
)

# The code each kind of artefact depends on. ``module:name`` names one function or class of a
# module (for modules that hold much else, e.g. seed_for in osil.config).
CODE: dict[str, tuple[str, ...]] = {
    # demonstrations: the world, the scripted demonstrator, the collection loop and the file
    # layout; the demonstrator evaluation (Demo column) reads the same code
    "stacking_data": (*_STACKING_WORLD, "osil.stacking.world.demonstrator",
                      "osil.stacking.data.dataset", "osil.data.hdf5", "osil.data.collect",
                      "osil.config:seed_for"),
    # policies (checkpoints with their stage-wise points, DAgger rollouts) and evaluations:
    # the learning code plus the world they act in (the data key brings the data's own code)
    "stacking_policy": (*_STACKING_WORLD, "osil.stacking.world.demonstrator", *_STACKING_LEARNING,
                        "osil.config:seed_for"),
    # notebook 04's own demonstrations (the first held-out slots, the relabellings): the code
    # that picks their shards and seeds (the data key, part of their key, brings the rest)
    "stacking_studies_data": ("osil.stacking.data.heldout", "osil.stacking.data.relabelled",
                              "osil.config:seed_for"),
    # notebook 04's relabelling evaluations: the learning code and the evaluation's own module
    "stacking_studies": (*_STACKING_WORLD, "osil.stacking.world.demonstrator",
                         *_STACKING_LEARNING, "osil.stacking.reports.relabelling",
                         "osil.config:seed_for"),
    "particle_data": (*_PARTICLE, "osil.data.hdf5", "osil.config:seed_for"),
    "particle_policy": (*_PARTICLE, "osil.particle.models", "osil.nn.attention",
                        "osil.nn.weightnorm", "osil.nn", "osil.data.sampler", "osil.train",
                        "osil.stats", "osil.config:seed_for"),
}


# Modules that the CODE modules import but that cannot change an artefact's content, with the
# reason; a module reached by imports must be in CODE[kind] or here (a test walks the imports),
# so that a new dependency is a decision, not an accident.
_REPORTS = {m: "reports and pictures, never cached" for m in (
    "osil.reference", "osil.plotting", "osil.figures", "osil.stacking.world.render")}
_CONFIGS = "config classes and presets: a key reads their field values, not their code"
_ALWAYS = {
    "osil": "the package's version string",
    "osil.config": "config classes and key hashing (seed_for, which draws seeds, is listed)",
    "osil.io": "paths and the checked file format (a damaged file is refused, not read)",
    "osil.provenance": "these keys",
    **_REPORTS,
}
_DATA_KEYED = {m: "covered by the data key, part of every policy key" for m in (
    "osil.stacking.data.dataset", "osil.data.collect", "osil.data.hdf5")}
# where jobs run, never what they compute: every job is a pure function of its arguments (tested:
# the same results on the local pool and on Ray, with 1 and 2 workers)
_EXECUTOR = {"osil.executor": "where jobs run (local pool or Ray), never what they compute"}
NEUTRAL: dict[str, dict[str, str]] = {
    "stacking_data": {**_ALWAYS, **_EXECUTOR, "osil.stacking.config": _CONFIGS,
                      "osil.stacking.methods": "method names, for the policies' config checks",
                      "osil.stats": "success intervals of tables, never cached"},
    "stacking_policy": {**_ALWAYS, **_DATA_KEYED, **_EXECUTOR, "osil.stacking.config": _CONFIGS,
                        "osil.distributed": "keyed by the run key (its source fingerprint "
                        "and the world size) for the runs that use it",
                        "osil.stats": "success intervals of tables, never cached"},
    "stacking_studies_data": {
        **_ALWAYS, **_DATA_KEYED, **_EXECUTOR, "osil.stacking.config": _CONFIGS,
        "osil.stacking.data.splits": "the tasks of the config; the slots collected are keyed "
        "by task name", **{m: "the world and the demonstrator, covered by the data key" for m in (
            *_STACKING_WORLD, "osil.stacking.world.demonstrator", "osil.stacking.methods")},
        "osil.stats": "success intervals of tables, never cached"},
    "stacking_studies": {**_ALWAYS, **_DATA_KEYED, **_EXECUTOR, "osil.stacking.config": _CONFIGS,
                         "osil.distributed": "keyed by the run key for the runs that use it",
                         "osil.stats": "success intervals of tables, never cached"},
    "particle_data": {**_ALWAYS, "osil.particle.config": _CONFIGS,
                      **{m: "the training half of osil.particle.experiment" for m in (
                          "osil.particle.models", "osil.train", "osil.data.sampler", "osil.nn",
                          "osil.nn.attention", "osil.stats")}},
    "particle_policy": {**_ALWAYS, "osil.particle.config": _CONFIGS,
                        "osil.data.hdf5": "covered by the data key, part of the policy key"},
}


# Every osil module in no CODE kind, with the reason it may stay outside every key: only
# modules that compute no cached result (plots, table formatting, orchestration of keyed work,
# configs read by value). A test checks that every module is in a key or here, and that every
# module that writes a cached result is in a key.
_PACKAGE = "a package's docstring (and osil.stacking's lazy re-exports of world names)"
UNKEYED: dict[str, str] = {
    **{m: _PACKAGE for m in ("osil", "osil.data", "osil.particle", "osil.stacking",
                             "osil.stacking.world", "osil.stacking.data",
                             "osil.stacking.learning", "osil.stacking.reports")},
    "osil.config": _ALWAYS["osil.config"],
    "osil.io": "the checked file format and the atomic writes; a damaged file is refused",
    "osil.provenance": _ALWAYS["osil.provenance"],
    "osil.executor": _EXECUTOR["osil.executor"],
    "osil.distributed": "its fingerprint is in the run key of every run that trains with it "
                        "(world size > 1, osil.stacking.learning.runs)",
    "osil.particle.config": _CONFIGS,
    "osil.stacking.config": _CONFIGS,
    "osil.figures": "writes figures and tables into figures/ with their manifest; never cached",
    "osil.plotting": "draws figures; never cached",
    "osil.reference": "the paper's numbers, printed beside ours only",
    "osil.significance": "tests and intervals of tables; never cached",
    "osil.claims": "verdicts on the paper's claims from tables; never cached",
    "osil.notebooks": "the notebooks' guard on their parameters; never cached",
    "osil.particle.budget": "runs osil.particle.experiment's keyed training in processes side "
                            "by side and draws its curves; computes no result itself",
    "osil.stacking.world.render": "pictures of episodes; never cached",
    "osil.stacking.learning.shipped": "loads committed policies after checking their run key "
                                      "(the key they were trained under) and writes them",
    "osil.stacking.learning.train": "the command line of training.train_method (keyed)",
    "osil.stacking.learning.run_state": "copies a run's cached files between machines byte for "
                                        "byte, checking their sha256 and the run key; computes "
                                        "nothing",
    "osil.stacking.learning.ceiling": "the demonstrator through a head's representation, "
                                      "measured afresh by its test; never cached",
    "osil.stacking.reports.tables": "table formatting; never cached",
    "osil.stacking.reports.plots": "plotting; never cached",
    "osil.stacking.reports.failures": "plotting of the outcome classes; never cached",
    "osil.stacking.reports.workload": "counts what a run would do from its config; never cached",
    "osil.stacking.reports.ensembles": "its evaluations are experiment.evaluate_method's, keyed "
                                       "by every argument (weights, ensemble size, episodes); "
                                       "the rest formats tables and plots",
    "osil.stacking.reports.studies": "which held-out slots and episode notebook 04 reads (the "
                                     "slots collected are keyed by their numbers)",
    "osil.stacking.reports.watching": "watches one episode again (never cached) and replays a "
                                      "stored demonstration, checked against the stored one",
    "osil.stacking.watch": "a shipped policy on a layout of the user's choice; never cached",
    "osil.cli": "the command line; dispatches to the commands' modules",
}


def keyed_modules() -> set[str]:
    """Every module some :data:`CODE` kind keys whole (``module:name`` entries key one name
    of a module, not the module)."""
    return {n for names in CODE.values() for n in names if ":" not in n}


def _osil_imports(module: str) -> set[str]:
    """The osil modules ``module`` imports anywhere in its source (function bodies too)."""
    import importlib.util

    tree = ast.parse(_source_of(module))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "osil"}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.split(".")[0] == "osil":
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                try:
                    is_module = importlib.util.find_spec(sub) is not None
                except (ImportError, ValueError):
                    is_module = False
                out.add(sub if is_module else node.module)
    return out


def import_closure(kind: str) -> set[str]:
    """Every osil module reachable by imports from the whole modules of ``CODE[kind]``."""
    todo = [n for n in CODE[kind] if ":" not in n]
    seen: set[str] = set()
    while todo:
        module = todo.pop()
        if module not in seen:
            seen.add(module)
            todo.extend(_osil_imports(module))
    return seen


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    """Drop every statement that is a bare string: docstrings of modules, classes and functions
    and the per-field docstrings of the config dataclasses."""
    for node in ast.walk(tree):
        for name in ("body", "orelse", "finalbody"):
            body = getattr(node, name, None)
            if isinstance(body, list) and body and isinstance(body[0], ast.stmt):
                kept = [b for b in body if not (isinstance(b, ast.Expr) and isinstance(
                    b.value, ast.Constant) and isinstance(b.value.value, str))]
                setattr(node, name, kept or [ast.Pass()])
    return tree


def source_fingerprint(source: str) -> str:
    """sha256 of ``source``'s syntax tree without docstrings: comments, docstrings and
    formatting do not change it; any change to what the code does does."""
    tree = _strip_docstrings(ast.parse(source))
    return hashlib.sha256(ast.dump(tree, include_attributes=False).encode()).hexdigest()


class SourceChangedError(RuntimeError):
    """A module's source file changed after this process imported osil, or after the process
    that keyed a job computed its key (:func:`check_sources`)."""


def _source_of(name: str) -> str:
    import os
    import textwrap

    import osil

    module_name, _, attr = name.partition(":")
    module = importlib.import_module(module_name)
    # The fingerprint reads the file, while the process runs what it imported: after an edit
    # the two differ (and a function's source is read at its old line numbers), so a cache key
    # would describe code that is not running. Refuse rather than key a result wrongly.
    if os.path.getmtime(module.__file__) > osil.IMPORTED_AT:
        raise SourceChangedError(
            f"{module.__file__} changed after this process imported osil: restart the process "
            "(in a notebook, restart the kernel) so that the cache keys describe the code "
            "that runs")
    obj = getattr(module, attr) if attr else module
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


# The fingerprint of every source this process has keyed a result with (module or
# ``module:name`` -> fingerprint): what a worker must be running (:func:`check_sources`).
_KEYED: dict[str, str] = {}


def fingerprint(name: str) -> str:
    """The fingerprint (:func:`source_fingerprint`) of module ``name`` (or ``module:name``) as
    this process runs it, refused once its file changed after this process imported osil;
    recorded as a source this process keys results with."""
    fp = _KEYED.get(name)
    if fp is None:
        fp = _KEYED[name] = source_fingerprint(_source_of(name))
    return fp


def keyed_sources() -> dict[str, str]:
    """What :func:`fingerprint` recorded: the sources behind every key this process made."""
    return dict(_KEYED)


def check_sources(expected: Mapping[str, str]) -> None:
    """Refuse to compute a result under a key made from other code: every source in
    ``expected`` (a parent's :func:`keyed_sources`) must have the same fingerprint here.

    A worker process imports the files as they are when it starts; a module edited after the
    parent computed a job's key, then imported by a fresh worker, would compute the job with
    the edited code and store it under the old code's key. The check costs one parse of each
    module per process (the fingerprints are recorded here too)."""
    changed = [n for n, fp in sorted(expected.items()) if fingerprint(n) != fp]
    if changed:
        raise SourceChangedError(
            f"{', '.join(changed)} changed after this run computed its cache keys: this worker "
            "process imported the edited source, so its results would be stored under the old "
            "code's key. Restart the run (in a notebook, restart the kernel) so that the keys "
            "describe the code that runs.")


@lru_cache(maxsize=None)
def _code_version(names: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    for name in sorted(set(names)):
        h.update(name.encode() + b"\0" + fingerprint(name).encode() + b"\0")
    for pkg, version in _package_versions():
        h.update(f"{pkg}=={version}\0".encode())
    return h.hexdigest()[:16]


def code_version(kind: str) -> str:
    """A short hash of the code (:data:`CODE` ``[kind]``) and package versions behind an
    artefact of ``kind``; computed once per process."""
    if kind not in CODE:
        raise ValueError(f"unknown artefact kind {kind!r}: choose one of {sorted(CODE)}")
    return _code_version(CODE[kind])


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
