"""Cache keys cover everything that determines a result (osil.provenance), and episodes are the
same whatever the number of workers or the lockstep batch size."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from osil.config import load_config
from osil.provenance import code_version, source_fingerprint, state_digest
from osil.stacking.data import dataset as D
from osil.stacking.data import splits
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning import experiment, training
from osil.stacking.learning.runs import Run

REPO = Path(__file__).resolve().parent.parent

# Prints every cache location of the ci configs, as JSON, from whichever osil is importable.
_PATHS_SCRIPT = """
import json, torch
from osil.config import load_config
from osil.particle import experiment as P
from osil.stacking.data import dataset as D
from osil.stacking.data import heldout, relabelled
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning.runs import Run
from osil.stacking.reports import relabelling

dcfg, cfg = load_config("stacking_data", "ci"), load_config("stacking", "ci")
pcfg = load_config("particle", "ci")
net = torch.nn.Linear(2, 2)
torch.nn.init.constant_(net.weight, 0.5); torch.nn.init.constant_(net.bias, 0.25)
spec = EV.NetSpec(None, {k: v.detach() for k, v in net.state_dict().items()}, 2, 0)
print(json.dumps({
    "dataset": str(D.dataset_path(dcfg, "train")),
    "checkpoint": str(Run.of(cfg).checkpoint_path("dagger", 1)),
    "rollouts": str(Run.of(cfg).rollouts_path("dagger", 1, net)),
    "evaluation": str(Run.of(cfg).evaluation_path("bc", spec, 2)),
    "demo evaluation": str(Run.of(cfg).evaluation_path("demo", EV.ScriptedSpec(0.1), 2)),
    "relabelled demos": str(relabelled.relabelled_demos_path(cfg, "abcd", 2)),
    "heldout first": str(heldout.heldout_first_path(dcfg, {"ab": 1})[0]),
    "relabel evaluation": str(relabelling.relabelling_path(cfg, "dagger", spec, {}, 2)),
    "particle data": str(P.dataset_paths(pcfg, 2)["train"]),
    "particle checkpoint": str(P.checkpoint_path(pcfg, "plain_lstm", 2)),
}))
"""


def _cache_paths(package_root: Path, cache: Path) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(package_root), "OSIL_CACHE_DIR": str(cache),
           "MUJOCO_GL": "egl"}
    out = subprocess.run([sys.executable, "-c", _PATHS_SCRIPT], env=env, cwd=package_root,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _copy_with(tmp: Path, name: str, rel: str, edit) -> Path:
    root = tmp / name
    shutil.copytree(REPO / "osil", root / "osil",
                    ignore=shutil.ignore_patterns("__pycache__"))
    path = root / "osil" / rel
    text = path.read_text()
    new = edit(text)
    assert new != text, "the edit did not apply"
    path.write_text(new)
    return root


@pytest.mark.slow
def test_an_edited_tolerance_or_time_limit_moves_every_cache_and_a_comment_moves_none(tmp_path):
    """Editing what decides success (a tolerance of the outcome classes) or the episode length
    (steps per stage) gives every cached artefact a new key, so nothing made before is reused;
    editing only a comment or docstring keeps every key."""
    cache = tmp_path / "cache"
    base = _cache_paths(_copy_with(tmp_path, "base", "stacking/world/outcomes.py",
                                   lambda s: s + "\n"), cache)
    tolerance = _cache_paths(_copy_with(
        tmp_path, "tol", "stacking/world/outcomes.py",
        lambda s: re.sub(r"^Z_TOL_FRACTION = .*$", "Z_TOL_FRACTION = 0.25", s, flags=re.M)),
        cache)
    steps = _cache_paths(_copy_with(
        tmp_path, "steps", "stacking/world/task.py",
        lambda s: re.sub(r"^STEPS_PER_STAGE = .*$", "STEPS_PER_STAGE = 100", s, flags=re.M)),
        cache)
    runner = _cache_paths(_copy_with(
        tmp_path, "runner", "stacking/learning/lockstep.py",
        lambda s: s.replace("_MIX_STREAM = 7", "_MIX_STREAM = 8")), cache)
    demonstrator = _cache_paths(_copy_with(
        tmp_path, "demonstrator", "stacking/world/demonstrator.py",
        lambda s: s.replace("gain: float = 0.6", "gain: float = 0.5")), cache)
    comment = _cache_paths(_copy_with(
        tmp_path, "comment", "stacking/world/outcomes.py",
        lambda s: s.replace('"""', '"""Edited docstring. ', 1) + "\n# a new comment\n"), cache)
    stacking = ("dataset", "checkpoint", "rollouts", "evaluation", "demo evaluation")
    for what in stacking:
        assert tolerance[what] != base[what], what
        assert steps[what] != base[what], what
        assert demonstrator[what] != base[what], what
    # the evaluation runner makes no demonstration: the datasets keep their key
    assert runner["dataset"] == base["dataset"]
    for what in ("checkpoint", "rollouts", "evaluation", "demo evaluation"):
        assert runner[what] != base[what], what
    assert comment == base
    # the particle family does not read the stacking code
    assert tolerance["particle data"] == base["particle data"]
    assert tolerance["particle checkpoint"] == base["particle checkpoint"]


def test_every_module_an_artefact_imports_is_in_its_code_version_or_declared_neutral():
    """A new import into the code behind a cache must be a decision: either its module joins
    CODE[kind] (editing it then moves the caches) or NEUTRAL[kind] says why it cannot change the
    content."""
    from osil.provenance import CODE, NEUTRAL, import_closure

    for kind in CODE:
        listed = {n.partition(":")[0] for n in CODE[kind]}
        unexplained = import_closure(kind) - listed - set(NEUTRAL[kind])
        assert not unexplained, (kind, sorted(unexplained))
        # and nothing declared neutral is also listed (one place for each module)
        assert not {n for n in CODE[kind] if ":" not in n} & set(NEUTRAL[kind]), kind


@pytest.mark.slow
def test_an_edit_to_the_code_of_notebook_04s_own_results_moves_their_keys(tmp_path):
    """Notebook 04 collects demonstrations of its own (the relabellings, the first held-out
    slots) and evaluates the relabellings: editing the module that picks their seeds or runs
    the evaluation gives that result a new key, so a stale file is never reused."""
    cache = tmp_path / "cache"
    base = _cache_paths(_copy_with(tmp_path, "base", "stacking/data/relabelled.py",
                                   lambda s: s + "\n"), cache)
    seeds = _cache_paths(_copy_with(
        tmp_path, "seeds", "stacking/data/relabelled.py",
        lambda s: s.replace('lays], "relabel")', 'lays], "relabel again")')),
        cache)
    slots = _cache_paths(_copy_with(
        tmp_path, "slots", "stacking/data/heldout.py",
        lambda s: s.replace("def collect_heldout_first(dcfg, first: Mapping[str, int], "
                            "progress: bool = True", "def collect_heldout_first(dcfg, first: "
                            "Mapping[str, int], progress: bool = False")), cache)
    episodes = _cache_paths(_copy_with(
        tmp_path, "episodes", "stacking/reports/relabelling.py",
        lambda s: s.replace('"relabel evaluation"', '"relabel evaluation again"')), cache)
    assert seeds["relabelled demos"] != base["relabelled demos"]
    assert slots["heldout first"] != base["heldout first"]
    assert episodes["relabel evaluation"] != base["relabel evaluation"]
    # and each edit moves only what its module computes
    assert seeds["relabel evaluation"] == base["relabel evaluation"]
    assert episodes["relabelled demos"] == base["relabelled demos"]
    assert seeds["dataset"] == slots["dataset"] == episodes["dataset"] == base["dataset"]


def test_every_module_is_in_a_key_or_says_why_it_is_not():
    """A module in no cache key must say why it cannot change a cached result
    (``provenance.UNKEYED``); none is both."""
    from osil.provenance import UNKEYED, keyed_modules

    modules = set(_osil_modules())
    assert sorted(modules - keyed_modules() - set(UNKEYED)) == []
    assert sorted(keyed_modules() & set(UNKEYED)) == []
    assert sorted(set(UNKEYED) - modules) == []  # no stale entry
    assert all(reason.strip() for reason in UNKEYED.values())


# What writes a cached result: the cache writers and the trainer that checkpoints.
_WRITERS = {"cached_pickle", "save_pickle", "save_checkpoint", "collect_sharded", "write_demos",
            "Trainer", "DistributedTrainer", "atomic_write_checked"}


def _writers(source: str) -> set[str]:
    import ast

    tree = ast.parse(source)
    defined = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    called = {c.func.id if isinstance(c.func, ast.Name) else c.func.attr
              for c in ast.walk(tree) if isinstance(c, ast.Call)
              and isinstance(c.func, (ast.Name, ast.Attribute))}
    return (called & _WRITERS) - defined


# A module that writes files that are not cached results: the shipped
# policies with their run key (checked on load), and the trainer's own checkpoints (osil.train
# is keyed; it defines the writer).
_WRITES_NO_CACHE = {"osil.stacking.learning.shipped"}


def test_every_module_that_writes_a_cached_result_is_in_a_key():
    from osil.provenance import keyed_modules

    writers = {m for m, src in _osil_modules().items() if _writers(src)}
    assert "osil.stacking.reports.relabelling" in writers  # the check sees what it is for
    assert sorted(writers - keyed_modules() - _WRITES_NO_CACHE) == []


def _osil_modules() -> dict[str, str]:
    import osil

    root = Path(osil.__file__).parent
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = p.relative_to(root.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p.read_text()
    return out


def test_training_and_evaluation_refuse_data_that_is_not_the_configs():
    """Their caches are keyed by the config's data: data built otherwise is refused, not
    trained on under that key."""
    cfg = load_config("stacking", "ci")
    data = splits.StackingData({}, {}, {}, load_config("stacking_data", "ci"))
    for call in (lambda: experiment.evaluate_scripted(cfg, data, progress=False),
                 lambda: training.train_method(cfg, "bc", data, progress=False),
                 lambda: experiment.evaluate_method(cfg, "bc", torch.nn.Linear(1, 1), data)):
        with pytest.raises(ValueError, match="not the dataset of the config"):
            call()
    assert splits.data_identity(cfg)["tasks"] == sorted(
        D.task_name(lay) for ls in splits.task_layouts(cfg).values() for lay in ls)


def test_source_fingerprint_ignores_comments_docstrings_and_layout():
    a = 'def f(x):\n    """Doc."""\n    return x + 1  # add one\n'
    b = "def f(x):\n\n    # another comment\n    return (x +\n            1)\n"
    c = "def f(x):\n    return x + 2\n"
    assert source_fingerprint(a) == source_fingerprint(b)
    assert source_fingerprint(a) != source_fingerprint(c)
    # the per-field docstrings of a config dataclass are documentation too
    d = 'class C:\n    x: int = 1\n    """What x is."""\n    y: int = 2\n'
    e = 'class C:\n    x: int = 1\n    """What x is, reworded."""\n    y: int = 2\n'
    assert source_fingerprint(d) == source_fingerprint(e)
    assert source_fingerprint(d) != source_fingerprint(e.replace("y: int = 2", "y: int = 3"))


def test_code_versions_exist_for_every_kind_and_differ():
    from osil.provenance import CODE

    versions = {kind: code_version(kind) for kind in CODE}
    assert len(set(versions.values())) == len(versions)


def test_weights_with_the_same_sum_have_different_digests_and_evaluations():
    """The evaluation key holds a content hash of the weights: a float sum (what it held
    before) is the same for a permutation of the same values."""
    cfg = load_config("stacking", "ci")
    w = torch.arange(6, dtype=torch.float32).reshape(2, 3)
    a = {"w": w}
    b = {"w": w.flip(1)}
    assert float(a["w"].sum()) == float(b["w"].sum())
    assert state_digest(a) != state_digest(b)
    assert state_digest(a) == state_digest({"w": w.clone()})
    spec_a, spec_b = EV.NetSpec(None, a, 2, 0), EV.NetSpec(None, b, 2, 0)
    run = Run.of(cfg)
    assert run.evaluation_path("bc", spec_a, 2) != run.evaluation_path("bc", spec_b, 2)
    assert run.evaluation_path("bc", spec_a, 2) != run.evaluation_path("bc", spec_a, 3)
    other_seed = EV.NetSpec(None, a, 2, 1)
    assert run.evaluation_path("bc", spec_a, 2) != run.evaluation_path("bc", other_seed, 2)
    nets = [torch.nn.Linear(2, 2) for _ in range(2)]
    assert run.rollouts_path("dagger", 1, nets[0]) != run.rollouts_path("dagger", 1, nets[1])


def test_speed_settings_are_in_no_key_and_training_threads_are():
    """Workers and lockstep batch size change speed only (see the test below), so they share
    every cache; the data config's workers likewise. Training threads change float rounding,
    so they are part of the run's key."""
    import dataclasses

    cfg = load_config("stacking", "ci")
    fast = dataclasses.replace(cfg, eval_workers=4, batch_envs=3)
    assert Run.of(cfg).folder() == Run.of(fast).folder()
    assert Run.of(cfg).folder() != Run.of(dataclasses.replace(cfg, torch_threads=2)).folder()
    from osil.particle import experiment as P

    pcfg = load_config("particle", "ci")
    assert P.checkpoint_path(pcfg, "plain_lstm", 2) != P.checkpoint_path(
        dataclasses.replace(pcfg, threads=2), "plain_lstm", 2)
    dcfg = load_config("stacking_data", "ci")
    assert D.dataset_path(dcfg, "train") == D.dataset_path(
        dataclasses.replace(dcfg, workers=7), "train")


# ------------------------------------------------------------------ workers and lockstep batches

def _layout_demos(layout: str, n: int) -> list:
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    out = []
    for seed in range(n):
        env = load(layout, seed=seed)
        rng = np.random.default_rng(seed)
        ep = run_episode(env, ScriptedPolicy.for_env(env, noise_std=0.0, rng=rng), rng)
        out.append(D.episode_to_demo(ep, {"seed": seed}, clean=ep["actions"]))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("head", ["discrete", "continuous"])
def test_rollouts_are_the_same_on_any_number_of_workers_and_lockstep_batch(head):
    """DAgger rollouts (temporal dropout, expert mixing, placements, the policy's actions) of a
    briefly trained policy whose episodes end at different steps: identical episode by episode
    and action by action with 1 or 2 workers and 1, 3 or 8 environments in lockstep. Two faults
    this catches: one dropout generator per worker's chunk (the chunks differ with the number
    of workers), and float32 acting, whose rounding depends on the batch (the l2 head's actions
    moved by up to ~3e-4 within an episode between 1 and 8 environments)."""
    from osil.stacking.learning.network import StackingNetConfig
    from osil.stacking.learning.policy import PairSampler, build_net, loss_fn, make_batch_fn
    from osil.train import Trainer

    demos = {"ab_c": _layout_demos("ab c", 2), "a_bc": _layout_demos("a bc", 2),
             "abc": _layout_demos("abc", 2)}
    net = build_net(StackingNetConfig(D=32, heads=2, nbr_heads=2, hidden=(128, 128),
                                      dropout_p=0.8, action_head=head), demos, seed=0,
                    batch_tasks=2, pairs_per_demo=4)
    trainer = Trainer(net, make_batch_fn(PairSampler(demos, 2, 4)), loss_fn, seed=0,
                      device="cpu")
    trainer.fit(60, progress=False)
    eps = EV.make_episodes(demos, 4, seed=3)
    for ep in eps[1::2]:  # every other episode times out early, so that some environments of a
        ep["steps_per_stage"] = 30  # lockstep batch end while the others run on, whatever the
        # briefly trained policy does on this machine's arithmetic
    spec = EV.NetSpec.from_net(trainer.model, copies=4, seed=11)
    runs = {}
    for workers, batch in ((1, 8), (2, 8), (1, 1), (1, 3)):
        rows, _ = EV.run_episodes(spec, eps, workers=workers, batch_envs=batch, record=True,
                                  expert_beta=0.5)
        runs[(workers, batch)] = rows
    ref = runs[(1, 8)]
    outcomes = [r["outcome"] for r in ref]
    assert len({r["steps"] for r in ref}) > 1, outcomes  # episodes that end at different steps
    for key, rows in runs.items():
        assert [r["outcome"] for r in rows] == outcomes, key
        assert [r["steps"] for r in rows] == [r["steps"] for r in ref], key
        for r, q in zip(rows, ref):
            np.testing.assert_array_equal(r["trajectory"]["actions"], q["trajectory"]["actions"],
                                          err_msg=str(key))


@pytest.mark.slow
def test_a_dagger_run_is_the_same_on_any_number_of_evaluation_workers(tmp_path, monkeypatch):
    """End to end at ci scale (BC, a DAgger round from rollouts, stage-wise points): 1 worker
    with 8 environments in lockstep and 2 workers with 3 give the same losses, the same
    rollouts and bit-identical weights (they differed from the first DAgger epoch on when the
    dropout generator was seeded per worker's chunk)."""
    import dataclasses

    base = dataclasses.replace(load_config("stacking", "ci"), methods=("dagger",))
    out = {}
    for workers, batch in ((1, 8), (2, 3)):
        monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / f"w{workers}"))
        cfg = dataclasses.replace(base, eval_workers=workers, batch_envs=batch)
        res = training.train_method(cfg, "dagger", progress=False)
        out[workers] = (res.history, res.dagger_rows[0], state_digest(res.net))
    (h1, r1, d1), (h2, r2, d2) = out[1], out[2]
    assert h1["loss"].tolist() == h2["loss"].tolist()
    stage = [c for c in h1.columns if c.endswith("_success")]
    assert stage and h1[stage].equals(h2[stage])  # the stage-wise points too
    cols = ["task", "episode", "outcome", "steps", "stages_completed"]
    assert r1[cols].equals(r2[cols])
    assert d1 == d2
