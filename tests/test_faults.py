"""Real processes killed with SIGKILL mid-run, and two processes sharing one cache.

The jobs run in subprocesses of the venv's Python from small scripts written to ``tmp_path``:
a collection through ``collect_sharded`` with a cheap, slow-ish worker, and a tiny training run
through ``Trainer``. Each is killed at a seeded random point after its first shard or checkpoint
is on disk, then rerun to completion, and compared bit for bit with an uninterrupted run.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from osil.data.collect import collect_sharded, lock_path
from osil.data.hdf5 import DemoFile

JOBS = '''
import os
import time

import numpy as np

from osil.data.hdf5 import StoredDemo


def slow_worker(shard):
    """Two demonstrations from the shard's seed, after ``delay`` seconds; logs each call."""
    task, seed, delay, log = shard
    with open(log, "a") as f:
        f.write(f"start {os.environ.get('RUN_TAG', '-')} {seed} {os.getpid()}\\n")
    time.sleep(delay)
    rng = np.random.default_rng(seed)
    T = 4 + seed % 3
    demos = [StoredDemo(obs={"x": rng.normal(size=(T + 1, 3)).astype(np.float32)},
                  actions=rng.normal(size=(T, 2)).astype(np.float32),
                  extras={"stage_ends": np.arange(seed % 2, dtype=np.int32)},
                  attrs={"seed": seed, "k": k}) for k in range(2)]
    with open(log, "a") as f:
        f.write(f"done {os.environ.get('RUN_TAG', '-')} {seed} {os.getpid()}\\n")
    return {task: demos}


def shards(n, delay, log):
    return [("a" if i % 2 == 0 else "b", i, delay, log) for i in range(n)]
'''

COLLECT = '''
import sys

import faultjobs
from osil.data.collect import collect_sharded
from osil.data.hdf5 import DemoFile

if __name__ == "__main__":
    out, n, delay, log, workers = sys.argv[1:6]
    path = collect_sharded(out, faultjobs.shards(int(n), float(delay), log),
                           faultjobs.slow_worker, family="toy", env_kwargs={}, config_hash="h1",
                           workers=int(workers), progress=False)
    demos = DemoFile(path).load_all()
    print("loaded", sorted((t, d.attrs["seed"], d.actions.tobytes().hex())
                           for t, v in demos.items() for d in v))
'''

TRAIN = '''
import sys
import time

import torch

from osil.train import Trainer

if __name__ == "__main__":
    checkpoint, out, iterations = sys.argv[1], sys.argv[2], int(sys.argv[3])
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    w = torch.linspace(-1, 1, 8).reshape(2, 4)

    def batch_fn(rng):
        time.sleep(0.002)  # slow enough for a kill to land between checkpoints
        x = torch.as_tensor(rng.normal(size=(32, 4)), dtype=torch.float32)
        return x, x @ w.T

    def loss_fn(m, b):
        return ((m(b[0]) - b[1]) ** 2).mean()

    t = Trainer(model, batch_fn, loss_fn, seed=1, meta={"architecture": "mlp"},
                checkpoint_path=checkpoint, iterations_per_epoch=20, checkpoint_every=1,
                device="cpu", ema_decay=0.9)
    t.fit(iterations, progress=False)
    torch.save({"rows": [{k: v for k, v in r.items() if k != "train_seconds"} for r in t.rows],
                "model": t.model.state_dict(), "optimizer": t.optimizer.state_dict(),
                "ema": t.ema_model.state_dict(), "rng": t.rng.bit_generator.state,
                "iteration": t.iteration}, out)
'''


@pytest.fixture
def scripts(tmp_path, monkeypatch):
    folder = tmp_path / "scripts"
    folder.mkdir()
    for name, text in (("faultjobs", JOBS), ("collect_job", COLLECT), ("train_job", TRAIN)):
        (folder / f"{name}.py").write_text(text)
    monkeypatch.syspath_prepend(str(folder))  # the reference runs import faultjobs here
    return folder


def _popen(script: Path, *args, tag: str = "-") -> subprocess.Popen:
    path = os.pathsep.join(p for p in (str(script.parent), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "RUN_TAG": tag, "PYTHONPATH": path}
    return subprocess.Popen([sys.executable, str(script), *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 60) -> str:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"exit {proc.returncode}:\n{out}\n{err}"
    return out + err


def _wait_for(condition, proc: subprocess.Popen, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, f"finished before the kill: {proc.communicate()}"
        assert time.monotonic() < deadline, "timed out waiting for the run to get going"
        time.sleep(0.005)


def _snapshot(path: Path):
    """Everything in a demonstration file but its creation time, bit for bit."""
    f = DemoFile(path, family="toy")
    attrs = {k: v for k, v in f.attrs.items() if k != "created"}
    out = [repr(attrs), repr(f.task_attrs), f.tasks, [f.num_demos(t) for t in f.tasks]]
    for task, demos in f.load_all().items():
        for d in demos:
            arrays = {**{f"obs/{k}": v for k, v in d.obs.items()}, "actions": d.actions,
                      **d.extras}
            out.append((task, repr(d.attrs),
                        [(k, v.dtype.str, v.shape, v.tobytes()) for k, v in arrays.items()]))
    return out


def _log(path: Path) -> list[tuple[str, str, int, int]]:
    if not path.exists():
        return []
    return [(ev, tag, int(seed), int(pid))
            for ev, tag, seed, pid in (line.split() for line in path.read_text().splitlines())]


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"  # a zombie runs nothing
    except FileNotFoundError:
        return True


def _reference(tmp_path, n):
    import faultjobs

    return _snapshot(collect_sharded(
        tmp_path / "reference" / "out.h5", faultjobs.shards(n, 0.0, tmp_path / "ref.log"),
        faultjobs.slow_worker, family="toy", env_kwargs={}, config_hash="h1", progress=False))


@pytest.mark.parametrize("workers", [1, 2])
def test_collection_killed_mid_run_resumes_to_the_same_file(tmp_path, scripts, workers):
    n, delay = 8, 0.15
    rng = np.random.default_rng(10 + workers)
    out, log = tmp_path / "run" / "out.h5", tmp_path / "calls.log"
    shard_dir = out.with_name("out.h5.shards")
    first = _popen(scripts / "collect_job.py", out, n, delay, log, workers, tag="first")
    # kill after a seeded number of finished shards, a seeded fraction into the next one
    finished_before_kill = int(rng.integers(1, n - 2))
    _wait_for(lambda: len(list(shard_dir.glob("shard_*.h5"))) >= finished_before_kill, first)
    time.sleep(float(rng.uniform(0, delay)))
    first.send_signal(signal.SIGKILL)
    first.wait()
    done = {int(p.stem.split("_")[1]) for p in shard_dir.glob("shard_*.h5")}
    workers_pids = {pid for ev, tag, _, pid in _log(log) if tag == "first"} - {first.pid}
    deadline = time.monotonic() + 5
    while not all(_gone(pid) for pid in workers_pids):
        assert time.monotonic() < deadline, "pool workers outlived the killed collector"
        time.sleep(0.01)
    time.sleep(2 * delay)  # what an orphaned worker would need to finish its shard
    # pool workers die with their collector: none finishes a shard after the kill
    assert {int(p.stem.split("_")[1]) for p in shard_dir.glob("shard_*.h5")} == done
    assert not out.exists() and 0 < len(done) < n

    output = _finish(_popen(scripts / "collect_job.py", out, n, delay, log, workers,
                            tag="second"))
    # the rerun computed exactly the shards the killed run had not finished, once each
    redone = sorted(seed for ev, tag, seed, _ in _log(log) if ev == "done" and tag == "second")
    assert redone == sorted(set(range(n)) - done)
    assert _snapshot(out) == _reference(tmp_path, n)
    assert sorted(p.name for p in out.parent.iterdir()) == [lock_path(out).name, "out.h5"]
    assert "loaded" in output


def test_two_processes_collecting_one_file(tmp_path, scripts):
    n, delay = 6, 0.3
    out, log = tmp_path / "cache" / "out.h5", tmp_path / "calls.log"
    shard_dir = out.with_name("out.h5.shards")
    first = _popen(scripts / "collect_job.py", out, n, delay, log, 1, tag="A")
    # the second starts while the first is collecting (it holds the lock and has a shard)
    _wait_for(lambda: any(shard_dir.glob("shard_*.h5")), first)
    second = _popen(scripts / "collect_job.py", out, n, delay, log, 1, tag="B")
    out_a, out_b = _finish(first), _finish(second)
    assert "waiting for another process collecting" in out_b
    # the second waited and loaded the first's file: one call per shard, all by the first
    calls = [(tag, seed) for ev, tag, seed, _ in _log(log) if ev == "done"]
    assert calls == [("A", i) for i in range(n)]
    loaded = [line for line in (out_a + out_b).splitlines() if line.startswith("loaded")]
    assert len(loaded) == 2 and loaded[0] == loaded[1]
    assert _snapshot(out) == _reference(tmp_path, n)
    assert sorted(p.name for p in out.parent.iterdir()) == [lock_path(out).name, "out.h5"]


def test_training_killed_mid_run_resumes_exactly(tmp_path, scripts):
    iterations = 400  # 20 epochs of 20 iterations, a checkpoint after each
    straight = _popen(scripts / "train_job.py", tmp_path / "a.pt", tmp_path / "a.out",
                      iterations)
    checkpoint = tmp_path / "b.pt"
    killed = _popen(scripts / "train_job.py", checkpoint, tmp_path / "b.out", iterations)
    _wait_for(checkpoint.exists, killed)
    time.sleep(float(np.random.default_rng(3).uniform(0.0, 0.5)))
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    from osil.train import load_checkpoint

    at = load_checkpoint(checkpoint)["iteration"]
    assert 0 < at < iterations and not (tmp_path / "b.out").exists()
    _finish(_popen(scripts / "train_job.py", checkpoint, tmp_path / "b.out", iterations))
    _finish(straight)

    a = torch.load(tmp_path / "a.out", weights_only=False)
    b = torch.load(tmp_path / "b.out", weights_only=False)
    assert a["iteration"] == b["iteration"] == iterations
    assert a["rows"] == b["rows"] and len(a["rows"]) == iterations // 20  # losses, exactly
    assert a["rng"] == b["rng"]
    for part in ("model", "ema"):
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key]), (part, key)
    oa, ob = a["optimizer"], b["optimizer"]
    assert oa["param_groups"] == ob["param_groups"] and oa["state"].keys() == ob["state"].keys()
    for i in oa["state"]:
        for key, value in oa["state"][i].items():
            assert torch.equal(value, ob["state"][i][key]), (i, key)
