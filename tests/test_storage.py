import threading
import time

import h5py
import numpy as np
import pytest

from osil.data import collect as C
from osil.data.hdf5 import SCHEMA_VERSION, DemoFile, SchemaError, StoredDemo, write_demos
from osil.data.sampler import PairedSampler


def _demo(rng, T=6, k=0):
    return StoredDemo(obs={"x": rng.normal(size=(T + 1, 3)).astype(np.float32),
                     "y": rng.normal(size=(T + 1, 2, 2)).astype(np.float32)},
                actions=rng.normal(size=(T, 2)).astype(np.float32),
                extras={"stage_ends": np.array([2, T], np.int32)},
                attrs={"seed": k, "success": True, "layout": "ab c"})


def test_round_trip(tmp_path, rng):
    demos = {"t0": [_demo(rng, k=i) for i in range(3)], "t1": [_demo(rng, T=4)]}
    path = write_demos(tmp_path / "d.h5", demos, family="toy", env_kwargs={"n": 2},
                       config={"a": [1, 2]}, config_hash="abc", task_attrs={"t0": {"target": 0}})
    f = DemoFile(path, family="toy")
    assert f.tasks == ["t0", "t1"] and f.num_demos("t0") == 3 and len(f) == 4
    assert f.env_kwargs == {"n": 2} and f.task_attrs["t0"]["target"] == 0
    back = f.load_all()
    for task in demos:
        for a, b in zip(demos[task], back[task]):
            for key in a.obs:
                np.testing.assert_array_equal(a.obs[key], b.obs[key])
            np.testing.assert_array_equal(a.actions, b.actions)
            np.testing.assert_array_equal(a.extras["stage_ends"], b.extras["stage_ends"])
            assert b.attrs["layout"] == "ab c" and b.attrs["num_steps"] == a.num_steps
    with h5py.File(path) as h:  # the documented layout
        assert "obs/x" in h["data/t0/demo_2"] and h["data/t0/demo_2/actions"].shape == (6, 2)


def test_loading_only_some_observations_and_extras(tmp_path, rng):
    demos = {"t0": [_demo(rng, k=i) for i in range(2)]}
    path = write_demos(tmp_path / "d.h5", demos, family="toy", env_kwargs={}, config={},
                       config_hash="abc")
    f = DemoFile(path)
    part = f.load_all(obs_keys=["y"], extras=[])
    for a, b in zip(demos["t0"], part["t0"]):
        assert list(b.obs) == ["y"] and b.extras == {}
        np.testing.assert_array_equal(a.obs["y"], b.obs["y"])
        np.testing.assert_array_equal(a.actions, b.actions)
    assert list(f.load("t0", 1, extras=["stage_ends"]).obs) == ["x", "y"]
    with pytest.raises(KeyError, match=r"no obs \['z'\].*it has \['x', 'y'\]"):
        f.load_all(obs_keys=["x", "z"])
    with pytest.raises(KeyError, match=r"no extras \['actions_clean'\]"):
        f.load("t0", 0, extras=["actions_clean"])


def test_other_schema_version_is_refused(tmp_path, rng):
    path = write_demos(tmp_path / "d.h5", {"t": [_demo(rng)]}, family="toy", env_kwargs={})
    with h5py.File(path, "a") as h:
        h.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(SchemaError, match=r"schema version .* collect the demonstrations again"):
        DemoFile(path)


def test_wrong_family_and_missing_file(tmp_path, rng):
    path = write_demos(tmp_path / "d.h5", {"t": [_demo(rng)]}, family="toy", env_kwargs={})
    with pytest.raises(SchemaError, match="'toy' demonstrations, not 'particle'"):
        DemoFile(path, family="particle")
    with pytest.raises(FileNotFoundError, match="collect it first"):
        DemoFile(tmp_path / "nope.h5")


def test_frames_must_match_actions(rng):
    with pytest.raises(ValueError, match="T \\+ 1 observations"):
        StoredDemo(obs={"x": np.zeros((3, 1))}, actions=np.zeros((3, 1)))


def test_failed_write_keeps_the_old_file(tmp_path, rng):
    path = write_demos(tmp_path / "d.h5", {"t": [_demo(rng)]}, family="toy", env_kwargs={})

    class Boom:
        def __iter__(self):
            yield _demo(rng)
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        write_demos(path, {"t": Boom()}, family="toy", env_kwargs={})
    assert DemoFile(path).num_demos("t") == 1
    assert [p.name for p in tmp_path.iterdir()] == ["d.h5"]  # no temporary left behind


_ARMED = []
_CALLS = []  # the seed of every shard the worker computed, in this process


def _worker(shard):
    task, seed = shard
    if seed == 3 and _ARMED:
        raise KeyboardInterrupt("killed mid-collection")
    _CALLS.append(seed)
    rng = np.random.default_rng(seed)
    return {task: [_demo(rng, k=seed), _demo(rng, k=seed)]}


@pytest.fixture
def calls():
    _ARMED.clear()
    _CALLS.clear()
    yield _CALLS
    _ARMED.clear()
    _CALLS.clear()


def test_collection_resumes_without_loss_or_duplicates(tmp_path, calls):
    shards = [("a", 0), ("b", 1), ("a", 2), ("b", 3), ("a", 4)]
    meta = dict(family="toy", env_kwargs={}, config_hash="h1", progress=False)
    clean = C.collect_sharded(tmp_path / "clean.h5", shards, _worker, **meta)

    _ARMED.append(True)
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        C.collect_sharded(tmp_path / "resumed.h5", shards, _worker, **meta)
    done = sorted(p.name for p in (tmp_path / "resumed.h5.shards").iterdir())
    assert done == ["shard_00000.h5", "shard_00001.h5", "shard_00002.h5"]
    assert calls == [0, 1, 2]
    _ARMED.clear()
    calls.clear()
    resumed = C.collect_sharded(tmp_path / "resumed.h5", shards, _worker, **meta)
    assert calls == [3, 4]  # finished shards are kept, not computed again
    assert not (tmp_path / "resumed.h5.shards").exists()

    a, b = DemoFile(clean).load_all(), DemoFile(resumed).load_all()
    assert {t: len(v) for t, v in a.items()} == {"a": 6, "b": 4}
    for task in a:
        assert [d.attrs["seed"] for d in a[task]] == [d.attrs["seed"] for d in b[task]]
        for x, y in zip(a[task], b[task]):
            np.testing.assert_array_equal(x.actions, y.actions)
    calls.clear()  # a finished file is loaded, not collected again
    assert C.collect_sharded(tmp_path / "resumed.h5", shards, _worker, **meta) == resumed
    assert calls == []


def test_stale_and_damaged_shards_are_redone(tmp_path, calls):
    shards = [("a", 0), ("b", 1), ("a", 2)]
    out = tmp_path / "d.h5"
    shard_dir = tmp_path / "d.h5.shards"
    C._run_shard((_worker, shards[0], shard_dir / "shard_00000.h5",
                  dict(family="toy", env_kwargs={}, config_hash="old")))
    C._run_shard((_worker, shards[1], shard_dir / "shard_00001.h5",
                  dict(family="toy", env_kwargs={}, config_hash="h1")))
    C._run_shard((_worker, shards[2], shard_dir / "shard_00002.h5",
                  dict(family="toy", env_kwargs={}, config_hash="h1")))
    with h5py.File(shard_dir / "shard_00002.h5") as h:  # where an array's bytes are
        offset = h["data/a/demo_1/actions"].id.get_offset()
    with open(shard_dir / "shard_00002.h5", "r+b") as f:
        f.seek(offset)
        f.write(b"\xff" * 8)
    calls.clear()
    C.collect_sharded(out, shards, _worker, family="toy", env_kwargs={}, config_hash="h1",
                      progress=False)
    assert calls == [0, 2]  # another config's shard and the damaged one; shard 1 is kept
    assert [d.attrs["seed"] for d in DemoFile(out).load_all()["a"]] == [0, 0, 2, 2]


def test_existing_file_of_another_config_hash_is_refused(tmp_path, calls):
    shards = [("a", 0)]
    out = C.collect_sharded(tmp_path / "d.h5", shards, _worker, family="toy", env_kwargs={},
                            config_hash="h1", progress=False)
    with pytest.raises(SchemaError, match=r"d\.h5 was collected for config hash 'h1', but config "
                                          r"hash 'h2' was asked for: delete it"):
        C.collect_sharded(out, shards, _worker, family="toy", env_kwargs={}, config_hash="h2",
                          progress=False)
    with pytest.raises(SchemaError, match="'toy' demonstrations, not 'particle'"):
        C.collect_sharded(out, shards, _worker, family="particle", env_kwargs={},
                          config_hash="h1", progress=False)


def test_finished_file_in_a_read_only_cache_is_checked_without_the_lock(tmp_path, calls,
                                                                         monkeypatch):
    meta = dict(family="toy", env_kwargs={}, config_hash="h1", progress=False)
    out = C.collect_sharded(tmp_path / "d.h5", [("a", 0)], _worker, **meta)

    class ReadOnly(C.FileLock):
        def acquire(self, *args, **kwargs):
            raise PermissionError(13, "Permission denied", str(self.lock_file))

    monkeypatch.setattr(C, "FileLock", ReadOnly)
    calls.clear()
    assert C.collect_sharded(out, [("a", 0)], _worker, **meta) == out and calls == []
    with pytest.raises(SchemaError, match="config hash 'h1', but config hash 'h2'"):
        C.collect_sharded(out, [("a", 0)], _worker, **{**meta, "config_hash": "h2"})
    with pytest.raises(PermissionError):  # nothing to check: collecting needs the lock
        C.collect_sharded(tmp_path / "new.h5", [("a", 0)], _worker, **meta)


def test_leftovers_of_a_killed_run_are_cleaned(tmp_path, calls):
    shards = [("a", 0), ("b", 1), ("a", 2), ("b", 3)]
    meta = dict(family="toy", env_kwargs={}, config_hash="h1", progress=False)
    out = tmp_path / "d.h5"
    shard_dir = tmp_path / "d.h5.shards"
    # a merge killed at its temp file, a shard killed at its temp file, a shard of a longer
    # shard list: all left by a killed run
    leftovers = [tmp_path / ".d.h5.k1l2e3d.tmp", shard_dir / ".shard_00001.h5.x9y8.tmp",
                 shard_dir / "shard_00007.h5"]
    shard_dir.mkdir()
    for path in leftovers:
        path.write_bytes(b"half written")
    _ARMED.append(True)  # this run stops at shard 3: the cleaning happened before the work
    with pytest.raises(KeyboardInterrupt):
        C.collect_sharded(out, shards, _worker, **meta)
    assert not any(path.exists() for path in leftovers)
    assert sorted(p.name for p in shard_dir.iterdir()) == [f"shard_0000{i}.h5" for i in range(3)]
    _ARMED.clear()
    C.collect_sharded(out, shards, _worker, **meta)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".d.h5.lock", "d.h5"]
    assert calls == [0, 1, 2, 3]

    # killed between the merge and removing the shard folder: removed by the next run
    shard_dir.mkdir()
    (shard_dir / "shard_00000.h5").write_bytes(b"stale")
    (tmp_path / ".d.h5.abc.tmp").write_bytes(b"half written")
    calls.clear()
    C.collect_sharded(out, shards, _worker, **meta)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".d.h5.lock", "d.h5"]
    assert calls == []


def test_temp_files_are_cleaned_only_under_the_lock(tmp_path, calls):
    """A run that finds the lock held waits, and touches nothing until it holds the lock."""
    from filelock import FileLock

    out = tmp_path / "d.h5"
    live = tmp_path / ".d.h5.live.tmp"  # the holder's file being written
    holder = FileLock(C.lock_path(out))
    holder.acquire()
    live.write_bytes(b"being written")
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("path", C.collect_sharded(
        out, [("a", 0)], _worker, family="toy", env_kwargs={}, config_hash="h1",
        progress=False)))
    thread.start()
    time.sleep(0.5)
    assert thread.is_alive() and live.exists() and not out.exists() and calls == []
    holder.release()
    thread.join(30)
    assert result["path"] == out and not live.exists() and calls == [0]


def test_collection_with_a_process_pool(tmp_path):
    shards = [("a", 0), ("b", 1), ("a", 2)]
    serial = C.collect_sharded(tmp_path / "s.h5", shards, _worker, family="toy", env_kwargs={},
                               progress=False)
    pooled = C.collect_sharded(tmp_path / "p.h5", shards, _worker, family="toy", env_kwargs={},
                               workers=2, progress=False)
    a, b = DemoFile(serial).load_all(), DemoFile(pooled).load_all()
    for task in a:
        for x, y in zip(a[task], b[task]):
            np.testing.assert_array_equal(x.actions, y.actions)


def test_paired_sampler(rng):
    demos = {t: [_demo(rng, T=5 + i, k=10 * j + i) for i in range(3)] for j, t in enumerate("ab")}
    s = PairedSampler(demos, batch_tasks=16, pairs_per_demo=4, rng=np.random.default_rng(0),
                      step_extras=())
    b = s.sample()
    assert b.obs["x"].shape == (64, 3) and b.actions.shape == (64, 2)
    assert b.demo_index.tolist() == np.repeat(np.arange(16), 4).tolist()
    for i, (task, cond) in enumerate(zip(b.tasks, b.cond)):
        assert any(cond is d for d in demos[task])
        rows = b.actions[b.demo_index == i]
        # the pairs come from one *other* demonstration of the same task
        owners = [k for k, d in enumerate(demos[task])
                  if all((d.actions == r).all(1).any() for r in rows)]
        assert len(owners) == 1 and demos[task][owners[0]] is not cond
    b2 = PairedSampler(demos, 16, 4, np.random.default_rng(0)).sample()
    np.testing.assert_array_equal(b.actions, b2.actions)


def test_sampler_needs_two_demos(rng):
    with pytest.raises(ValueError, match="fewer than 2 demonstrations"):
        PairedSampler({"a": [_demo(rng)]}, 4, 2, rng)


def test_paired_sampler_with_extras_and_padding(rng):
    demos = {"a": [_demo(rng, T=5, k=i) for i in range(2)]}
    wide = StoredDemo(obs={"x": np.ones((8, 3), np.float32), "y": np.ones((8, 4, 2), np.float32)},
                actions=np.full((7, 2), 9.0, np.float32), attrs={"seed": 99})
    s = PairedSampler(demos, 64, 2, np.random.default_rng(0), extra={"a": [wide]}, pad=True)
    b = s.sample()
    from_extra = (b.actions == 9.0).all(1)
    assert 0 < from_extra.mean() < 1  # pairs come from the other expert demo or the rollout
    assert all(any(c is d for d in demos["a"]) for c in b.cond)  # conditioning: experts only
    assert b.obs["y"].shape == (128, 4, 2)
    np.testing.assert_array_equal(b.obs["y"][~from_extra][:, 2:], 0)  # zero padding
    plain = PairedSampler(demos, 8, 2, np.random.default_rng(5)).sample()
    again = PairedSampler(demos, 8, 2, np.random.default_rng(5), extra={}).sample()
    np.testing.assert_array_equal(plain.actions, again.actions)
