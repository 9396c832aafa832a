"""Data-parallel training (osil.distributed) on ci block-stacking data: two gloo processes
resume exactly, see the data one process sees and reach its weights up to float rounding; rank 0
alone rolls out and evaluates; bad input is refused with a clear message."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from osil import distributed as D
from osil.config import load_config
from osil.provenance import state_digest
from osil.stacking.learning import dagger, evaluation, experiment, sharding, training
from osil.stacking.learning.policy import PairSampler, build_net, loss_fn, make_batch_fn
from osil.stacking.learning.runs import Run
from osil.train import CheckpointError, Trainer

ITERS, STOP = 6, 2  # total iterations; the interrupted run stops (checkpointed) after STOP
# grip_switch_weight != 1: the shards' loss weights differ, so a mean of the ranks' means would
# not be the batch's loss (the test would not see that mistake with equal weights)
OVERRIDES = dict(grip_switch_weight=3.0, ema_decay=0.9)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _cache_at(path):
    """OSIL_CACHE_DIR set to ``path`` (for module fixtures, which have no monkeypatch)."""
    old = os.environ.get("OSIL_CACHE_DIR")
    os.environ["OSIL_CACHE_DIR"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("OSIL_CACHE_DIR")
        else:
            os.environ["OSIL_CACHE_DIR"] = old


@pytest.fixture(scope="module")
def ci_cache(tmp_path_factory):
    """ci data collected once for the module (the workers read it)."""
    cache = tmp_path_factory.mktemp("ci_cache")
    with _cache_at(cache):
        experiment.load_data(load_config("stacking", "ci"), progress=False)
    return cache


def _cfg():
    return dataclasses.replace(load_config("stacking", "ci"), **OVERRIDES)


def _digest(*tensors) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(t.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def _shard_digest(shard) -> str:
    b = shard.batch
    return _digest(b.demo.blocks, b.demo.robot, b.demo.mask, b.stage_ends, b.obs.blocks,
                   b.obs.robot, b.demo_index, b.target) + f"/{b.seed}/{shard.skip}"


def _trainer(path=None, cls=D.DistributedTrainer, record=None):
    """The ci BC network with the module's overrides, its trainer; ``record`` collects each
    step's shard digest."""
    cfg = _cfg()
    data = experiment.load_data(cfg, progress=False)
    torch.manual_seed(0)
    sampler = PairSampler(data.train, cfg.batch_tasks, cfg.pairs_per_demo,
                          grouping=cfg.batch_grouping)
    net = build_net(Run.of(cfg).net_config("bc"), data.train, 0, cfg.batch_tasks,
                    cfg.pairs_per_demo)
    common = dict(seed=1, meta={"architecture": "StackingPolicyNet"}, checkpoint_path=path,
                  iterations_per_epoch=1, checkpoint_every=1, device="cpu",
                  ema_decay=cfg.ema_decay)
    if cls is Trainer:
        return Trainer(net, make_batch_fn(sampler), loss_fn, **common)

    def split(batch, rank, world):
        shard = sharding.split_batch(batch, rank, world)
        if record is not None:
            record.append(_shard_digest(shard))
        return shard

    return cls(net, make_batch_fn(sampler), sharding.shard_loss_fn, split_fn=split, **common)


def _outcome(t, shards=(), first_grad=None) -> dict:
    return {"losses": t.history["loss"].tolist(), "iteration": t.iteration,
            "model": {k: v.clone() for k, v in t.model.state_dict().items()},
            "ema": {k: v.clone() for k, v in t.ema_model.state_dict().items()},
            "rng": t.rng.bit_generator.state, "shards": list(shards),
            "first_grad": first_grad, "world_size": t.meta.get("world_size")}


def _worker(rank: int, world: int, port: int, cache: str, out: str, job: str):
    # a rank that waits for a failed one gives up after 5 minutes, not the default 24 h
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), OSIL_CACHE_DIR=cache,
                      OSIL_DIST_TIMEOUT_S="300")
    torch.set_num_threads(1)
    res: dict = {}
    try:
        if job == "straight":
            first = _trainer()  # no checkpoint: the gradient of the first step
            first.step()
            res["first_grad"] = {n: p.grad.clone() for n, p in first.model.named_parameters()}
            shards: list = []
            t = _trainer(os.path.join(out, "a.pt"), record=shards)
            t.fit(ITERS, progress=False)
            res["straight"] = _outcome(t, shards, res["first_grad"])
            _trainer(os.path.join(out, "b.pt")).fit(STOP, progress=False)  # then "killed"
        elif job == "resume":
            t = _trainer(os.path.join(out, "b.pt"))
            res["resumed_at"] = t.iteration
            t.fit(ITERS, progress=False)
            res["resumed"] = _outcome(t)
            try:  # a one-process checkpoint (written by the test)
                _trainer(os.path.join(out, "one.pt"))
            except CheckpointError as exc:
                res["refused"] = str(exc)
        elif job == "dagger":
            res.update(_dagger_run(rank))
        torch.save(res, os.path.join(out, f"{job}_rank{rank}.pt"))
    finally:
        D.shutdown()


def _dagger_run(rank: int) -> dict:
    """train_method of the ci DAgger (stage-wise points every epoch, one round of rollouts),
    counting the rollouts and evaluations this rank runs."""
    calls = {"rollouts": 0, "stagewise": 0}
    real_roll, real_stage = dagger.collect_rollouts, evaluation.evaluate_stagewise

    def roll(*a, **k):
        calls["rollouts"] += 1
        return real_roll(*a, **k)

    def stage(*a, **k):
        calls["stagewise"] += 1
        return real_stage(*a, **k)

    dagger.collect_rollouts, evaluation.evaluate_stagewise = roll, stage
    cfg = _dagger_cfg()
    tr = training.train_method(cfg, "dagger", progress=False)
    path = Run.of(cfg).checkpoint_path("dagger", 1)
    from osil.train import load_checkpoint

    return {"calls": calls, "history": tr.history, "digest": state_digest(tr.net),
            "run_dir": str(Run.of(cfg).folder()), "meta": load_checkpoint(path)["meta"],
            "rollouts": sorted(p.name for p in Run.of(cfg).folder().glob("*_rollouts.pkl"))}


def _dagger_cfg():
    return dataclasses.replace(load_config("stacking", "ci"), bc_iterations=4,
                               dagger_iterations=2, iterations_per_epoch=2,
                               stagewise_every_epochs=1, dagger_episodes_per_task=1)


def _spawn(job: str, cache, out, world: int = 2) -> list[dict]:
    import torch.multiprocessing as mp

    mp.spawn(_worker, args=(world, _free_port(), str(cache), str(out), job), nprocs=world,
             join=True)
    return [torch.load(out / f"{job}_rank{r}.pt", weights_only=False) for r in range(world)]


@pytest.fixture(scope="module")
def two_process_runs(ci_cache, tmp_path_factory):
    """Two gloo processes: an uninterrupted run of ITERS iterations, one stopped after STOP and
    then resumed by two fresh processes; plus a one-process checkpoint they must refuse."""
    out = tmp_path_factory.mktemp("ddp")
    straight = _spawn("straight", ci_cache, out)
    with _cache_at(ci_cache):
        _trainer(out / "one.pt", cls=Trainer).fit(1, progress=False)
    resumed = _spawn("resume", ci_cache, out)
    return straight, resumed, out


def _assert_same_state(a: dict, b: dict) -> None:
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_two_processes_resume_exactly(two_process_runs):
    """Stopped after STOP iterations and resumed by fresh processes: the same losses, weights,
    weight average and generator as the uninterrupted two-process run, bit for bit, on both
    ranks (and both ranks hold the same)."""
    straight, resumed, _ = two_process_runs
    for r in range(2):
        a, b = straight[r]["straight"], resumed[r]["resumed"]
        assert resumed[r]["resumed_at"] == STOP
        assert b["iteration"] == a["iteration"] == ITERS
        assert b["losses"] == a["losses"]
        _assert_same_state(a["model"], b["model"])
        _assert_same_state(a["ema"], b["ema"])
        assert a["rng"] == b["rng"]
        assert a["world_size"] == 2
    _assert_same_state(straight[0]["straight"]["model"], straight[1]["straight"]["model"])
    assert straight[0]["straight"]["losses"] == straight[1]["straight"]["losses"]


def test_one_and_two_processes_see_the_same_data_and_reach_the_same_weights(
        two_process_runs, ci_cache, monkeypatch):
    """Each rank's part of every batch is that part of the one-process batch; the first step's
    gradient, the losses and the weights after ITERS steps agree with one process up to float
    summation order. Tolerances: the gradient to 1e-6 of its largest entry (measured ~1e-6
    relative on ci), the losses to 1e-5 relative, the weights to 2e-5 absolute: 2% of one
    Adamax step (lr 1e-3; measured up to 1.04e-5 on the ci network), while a wrong batch,
    gradient or normalisation moves them by a large fraction of a step from the first
    iteration on. The generators are identical."""
    monkeypatch.setenv("OSIL_CACHE_DIR", str(ci_cache))
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    batches: list = []
    one = _trainer()  # one process: world size 1
    assert one.world_size == 1 and one.ddp is None
    real = one.batch_fn
    one.batch_fn = lambda rng: batches.append(real(rng)) or batches[-1]
    one.step()
    grad1 = {n: p.grad.clone() for n, p in one.model.named_parameters()}
    one = _trainer()
    real = one.batch_fn
    one.batch_fn = lambda rng: batches.append(real(rng)) or batches[-1]
    batches.clear()
    one.fit(ITERS, progress=False)
    for r in range(2):
        two = two_process_runs[0][r]["straight"]
        assert two["shards"] == [_shard_digest(sharding.split_batch(b, r, 2)) for b in batches]
        assert two["rng"] == one.rng.bit_generator.state
        gmax = max(float(g.abs().max()) for g in grad1.values())
        for n, g in grad1.items():
            torch.testing.assert_close(two["first_grad"][n], g, rtol=0, atol=1e-6 * gmax,
                                       msg=lambda m, n=n: f"{n}: {m}")
        np.testing.assert_allclose(two["losses"], one.history["loss"], rtol=1e-5)
        for k, v in one.model.state_dict().items():
            torch.testing.assert_close(two["model"][k], v, rtol=0, atol=2e-5)


def test_one_process_distributed_trainer_is_the_trainer_bit_for_bit(ci_cache, monkeypatch):
    """Outside torchrun the distributed trainer trains exactly as osil.train.Trainer, and its
    checkpoint meta has no world_size (one-process files keep today's meta)."""
    monkeypatch.setenv("OSIL_CACHE_DIR", str(ci_cache))
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    a, b = _trainer(cls=Trainer), _trainer()
    a.fit(3, progress=False)
    b.fit(3, progress=False)
    assert a.history["loss"].tolist() == b.history["loss"].tolist()
    _assert_same_state(a.model.state_dict(), b.model.state_dict())
    assert b.meta == a.meta and "world_size" not in b.meta


def test_the_shards_together_are_the_batch_and_its_loss(ci_cache, monkeypatch):
    """In one process: the shards' pairs and temporal dropout frames are the batch's (the
    generator skips the draws of the demonstrations before a shard), and their weighted losses
    combine to the batch's loss and gradient; the shards' weights differ (grip_switch_weight),
    so a mean of means would not."""
    monkeypatch.setenv("OSIL_CACHE_DIR", str(ci_cache))
    cfg = _cfg()
    data = experiment.load_data(cfg, progress=False)
    net = build_net(Run.of(cfg).net_config("bc"), data.train, 0, cfg.batch_tasks,
                    cfg.pairs_per_demo)
    batch = make_batch_fn(PairSampler(data.train, cfg.batch_tasks, cfg.pairs_per_demo))(
        np.random.default_rng(5))
    net.zero_grad()
    loss_fn(net, batch).backward()
    full = {n: p.grad.clone() for n, p in net.named_parameters()}
    g = torch.Generator().manual_seed(batch.seed)
    frames = net.prepare_demo(batch.demo, g, stage_ends=batch.stage_ends)
    for world in (2, 4):
        shards = [sharding.split_batch(batch, r, world) for r in range(world)]
        assert torch.equal(torch.cat([s.batch.target for s in shards]), batch.target)
        assert torch.equal(torch.cat([s.batch.obs.blocks for s in shards]), batch.obs.blocks)
        for r, s in enumerate(shards):
            g = torch.Generator().manual_seed(s.batch.seed)
            torch.rand(s.skip, generator=g)
            part = net.prepare_demo(s.batch.demo, g, stage_ends=s.batch.stage_ends)
            lo = r * cfg.batch_tasks // world
            n = part.mask.shape[1]
            assert torch.equal(part.mask, frames.mask[lo:lo + len(part.mask), :n])
            assert torch.equal(part.blocks, frames.blocks[lo:lo + len(part.mask), :n])
        net.zero_grad()
        parts = [sharding.shard_loss_fn(net, s) for s in shards]
        weights = [float(w) for _, w in parts]
        total = sum(loss * w for (loss, _), w in zip(parts, weights)) / sum(weights)
        total.backward()
        gmax = max(float(v.abs().max()) for v in full.values())
        for name, p in net.named_parameters():
            torch.testing.assert_close(p.grad, full[name], rtol=0, atol=1e-6 * gmax)
        assert len(set(weights)) > 1, "equal weights: the test could not tell a mean of means"


def test_rank_0_alone_rolls_out_and_evaluates(ci_cache, tmp_path, monkeypatch):
    """train_method under two processes: rank 0 runs the stage-wise evaluations and DAgger's
    rollouts (the other rank reads its files) and both ranks end with the same weights and
    history (the stage-wise columns included). The run's files live under a key of their own,
    their meta records world_size=2; the one-process key and meta are unchanged."""
    monkeypatch.setenv("OSIL_CACHE_DIR", str(ci_cache))
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    runs = _spawn("dagger", ci_cache, tmp_path)
    calls = [r["calls"] for r in runs]
    assert calls[0]["rollouts"] == 1 and calls[1]["rollouts"] == 0, calls
    assert calls[0]["stagewise"] > 0 and calls[1]["stagewise"] == 0, calls
    assert runs[0]["digest"] == runs[1]["digest"]
    h0, h1 = runs[0]["history"], runs[1]["history"]
    assert "stagewise_success" in h0 and h0.equals(h1)
    assert len(runs[0]["rollouts"]) == 1 and runs[0]["rollouts"] == runs[1]["rollouts"]
    assert runs[0]["meta"]["world_size"] == 2
    cfg = _dagger_cfg()
    assert "distributed" not in Run.of(cfg).key
    assert str(Run.of(cfg).folder()) != runs[0]["run_dir"]
    assert "world_size" not in Run.of(cfg).model_meta("dagger", 1)


def test_a_checkpoint_of_another_world_size_is_refused(two_process_runs, ci_cache, monkeypatch,
                                                       tmp_path):
    """Two processes refuse a one-process checkpoint, one process a two-process one, naming
    both world sizes and the fix."""
    import shutil

    _, resumed, out = two_process_runs
    for r in range(2):
        refused = resumed[r].get("refused", "")
        assert "1 process(es)" in refused and "this run has 2" in refused, refused
    monkeypatch.setenv("OSIL_CACHE_DIR", str(ci_cache))
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    shutil.copy(out / "b.pt", tmp_path / "two.pt")
    with pytest.raises(CheckpointError, match=r"2 process\(es\), but this run has 1.*"
                                              r"--nproc-per-node 2"):
        _trainer(tmp_path / "two.pt")


def test_a_batch_that_does_not_split_is_refused(ci_cache, monkeypatch):
    monkeypatch.setenv("OSIL_CACHE_DIR", str(ci_cache))
    cfg = _cfg()  # batch_tasks = 4
    with pytest.raises(ValueError, match="batch_tasks=4 does not split over 3 processes"):
        sharding.check_world_size(cfg, 3)
    data = experiment.load_data(cfg, progress=False)
    batch = make_batch_fn(PairSampler(data.train, 4, 2))(np.random.default_rng(0))
    with pytest.raises(ValueError, match="4 demonstrations does not split over 3"):
        sharding.split_batch(batch, 0, 3)
    with pytest.raises(ValueError, match="needs split_fn"):
        monkeypatch.setattr(D, "init_from_env", lambda: (0, 2))
        D.DistributedTrainer(torch.nn.Linear(2, 1), lambda rng: None, lambda m, b: None, seed=0)


def test_the_launcher_refuses_bad_input_before_training(capsys, monkeypatch):
    from osil.stacking.learning import train as T

    for argv, msg in [(["--scale", "ci", "--method", "nope"], "invalid choice: 'nope'"),
                      (["--scale", "ci", "--method", "bc", "--set", "batch_tasks"],
                       "is not FIELD=VALUE"),
                      (["--scale", "ci", "--method", "bc", "--set", "no_such=1"],
                       "no field 'no_such'")]:
        with pytest.raises(SystemExit) as exc:
            T.main(argv)
        assert exc.value.code == 2 and msg in capsys.readouterr().err, argv
    monkeypatch.setenv("WORLD_SIZE", "3")
    with pytest.raises(SystemExit):
        T.main(["--scale", "ci", "--method", "bc"])
    assert "batch_tasks=4 does not split over 3 processes" in capsys.readouterr().err


def test_the_launcher_trains_under_torchrun(ci_cache, tmp_path):
    """``torchrun --nproc-per-node 2 -m osil.stacking.learning.train`` trains, writes a two-process
    checkpoint, and a second launch reads it back without training."""
    env = {**os.environ, "OSIL_CACHE_DIR": str(ci_cache), "MUJOCO_GL": "egl",
           "OSIL_DIST_TIMEOUT_S": "300"}
    env.pop("WORLD_SIZE", None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
           "--master-port", str(_free_port()), "-m", "osil.stacking.learning.train",
           "--scale", "ci", "--method", "bc", "--no-progress", "--set", "bc_iterations=4",
           "--set", "iterations_per_epoch=2", "--set", "stagewise_every_epochs=0"]
    mtimes = []
    for _ in range(2):
        run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-3000:]
        assert "bc: 4 iterations on 2 process(es)" in run.stdout, run.stdout
        ckpt = run.stdout.strip().split("checkpoint ")[-1]
        mtimes.append(os.stat(ckpt).st_mtime_ns)
    assert mtimes[0] == mtimes[1]  # the second launch found the run complete
    from osil.train import load_checkpoint

    payload = load_checkpoint(ckpt)
    assert payload["meta"]["world_size"] == 2 and payload["iteration"] == 4
