"""A full disk stops a write with one clear error (osil.io.DiskFullError: the path, the space
left, what to do), leaves no partial file and crashes nothing; a collection then resumes from
its finished shards once space is freed, to the same file.

Two ways in: a full device injected at the one call every write goes through (always run), and
a real size-limited tmpfs, mounted where this machine permits it (root with the right to mount;
skipped otherwise), for what an injection cannot show: HDF5, worker processes and ffmpeg
meeting a real full device.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import textwrap
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from osil import io
from osil.data.hdf5 import DemoFile, StoredDemo, write_demos

ROOT = Path(__file__).resolve().parents[1]


def _demos(n: int = 2, steps: int = 50, seed: int = 0) -> dict[str, list[StoredDemo]]:
    rng = np.random.default_rng(seed)
    return {"t": [StoredDemo(obs={"x": rng.normal(size=(steps + 1, 8)).astype(np.float32)},
                             actions=rng.normal(size=(steps, 4)).astype(np.float32),
                             extras={}, attrs={"seed": i}) for i in range(n)]}


def _no_partial(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


# ------------------------------------------------------------------------------ injected

@pytest.fixture
def full_device(monkeypatch):
    """Every write of osil.io's atomic writer fails as a full device does (at the flush to
    disk, after the bytes went to the page cache)."""
    def fsync(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(io.os, "fsync", fsync)


def _assert_disk_full(exc_info, path: Path) -> None:
    msg = str(exc_info.value)
    assert isinstance(exc_info.value, io.DiskFullError) and exc_info.value.errno == errno.ENOSPC
    assert str(path) in msg and "free there" in msg and "OSIL_CACHE_DIR" in msg, msg
    assert not path.exists() and _no_partial(path.parent) == []


def test_a_pickle_a_checkpoint_a_table_and_a_figure_stop_on_a_full_device(tmp_path,
                                                                         full_device):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    from osil.figures import Outputs
    from osil.train import save_checkpoint

    for path, write in [
        (tmp_path / "result.pkl", lambda p: io.save_pickle(p, {"x": 1})),
        (tmp_path / "model.pt", lambda p: save_checkpoint(p, {"model": {}})),
        (tmp_path / "cached.pkl", lambda p: io.cached_pickle(p, lambda parts: [1, 2])),
        (tmp_path / "demos.h5", lambda p: write_demos(p, _demos(), family="x", env_kwargs={})),
    ]:
        with pytest.raises(io.DiskFullError) as exc_info:
            write(path)
        _assert_disk_full(exc_info, path)
    out = Outputs("test.ipynb", "ci", {}, directory=tmp_path / "figures")
    with pytest.raises(io.DiskFullError) as exc_info:
        out.save_table(pd.DataFrame({"a": [1]}), "table")
    _assert_disk_full(exc_info, tmp_path / "figures" / "table.csv")
    fig = plt.figure()
    with pytest.raises(io.DiskFullError) as exc_info:
        out.save_figure(fig, "figure")
    plt.close(fig)
    _assert_disk_full(exc_info, tmp_path / "figures" / "figure.png")


def test_the_error_crosses_a_process_pool_whole():
    import pickle

    err = pickle.loads(pickle.dumps(io.DiskFullError("/data/x.h5", free=123)))
    assert isinstance(err, io.DiskFullError) and err.path == Path("/data/x.h5")
    assert err.free == 123 and "123 B free there" in str(err)


def test_only_a_full_device_is_taken_for_one():
    assert io.is_disk_full(OSError(errno.ENOSPC, "No space left on device"))
    assert io.is_disk_full(RuntimeError("Can't write data (file write failed: errno = 28, "
                                        "error message = 'No space left on device')"))
    try:
        try:
            raise OSError(errno.ENOSPC, "full")
        except OSError as inner:
            raise RuntimeError("remote failure") from inner
    except RuntimeError as outer:
        assert io.is_disk_full(outer)
    assert not io.is_disk_full(OSError(errno.EACCES, "Permission denied"))
    assert not io.is_disk_full(RuntimeError("something else"))


def test_a_video_on_a_full_device_stops_with_the_same_error(tmp_path, monkeypatch):
    """ffmpeg says "No space left on device" only on its own stderr; imageio then raises a
    broken pipe, which on a device left full is the full device."""
    import imageio.v2 as imageio

    from osil.figures import Outputs

    def mimsave(path, frames, **kw):
        Path(path).write_bytes(b"\0" * 10)  # the part ffmpeg wrote
        raise OSError(errno.EPIPE, "Broken pipe")

    monkeypatch.setattr(imageio, "mimsave", mimsave)
    monkeypatch.setattr(io, "free_bytes", lambda path: 0)
    out = Outputs("test.ipynb", "ci", {}, directory=tmp_path)
    with pytest.raises(io.DiskFullError) as exc_info:
        out.save_video([np.zeros((4, 4, 3), np.uint8)], "video")
    assert str(tmp_path / "video.mp4") in str(exc_info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ a real tmpfs

@dataclass
class TinyFs:
    path: Path
    resize: Callable[[str], None]


@pytest.fixture
def tiny_fs(tmp_path):
    """A tmpfs of 512 KiB mounted at a fresh folder (skipped where mounting is not allowed);
    ``resize(n)`` changes its size, as freeing space does."""
    mount = tmp_path / f"tiny-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    try:
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mount)],
                       check=True, capture_output=True, timeout=20)
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.skip(f"cannot mount a tmpfs here ({exc})")

    def resize(size: str) -> None:
        subprocess.run(["mount", "-o", f"remount,size={size}", str(mount)], check=True,
                       capture_output=True, timeout=20)

    try:
        yield TinyFs(mount, resize)
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True, timeout=20)


_COLLECT = """
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from osil.data.collect import collect_sharded
from osil.io import DiskFullError
import test_disk_full as T
out = Path({out!r})
try:
    collect_sharded(out, list(range({shards})), T.shard_worker, family="x", env_kwargs={{}},
                    config_hash="k", workers={workers}, progress=False)
except DiskFullError as e:
    print("DiskFullError:", e)
else:
    print("collected")
"""


def shard_worker(shard: int) -> dict[str, list[StoredDemo]]:
    """A collection job: ~100 KiB of demonstrations from the shard's own seed."""
    return {f"task{shard % 2}": _demos(n=3, steps=1000, seed=shard)["t"]}


def _collect(out: Path, shards: int, workers: int) -> subprocess.CompletedProcess:
    script = _COLLECT.format(tests=str(Path(__file__).parent), out=str(out), shards=shards,
                             workers=workers)
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


@pytest.mark.parametrize("shards, workers", [(3, 2), (12, 2)],
                         ids=["merge fills the device", "shards fill the device"])
def test_a_collection_on_a_full_device_stops_cleanly_and_resumes_after_space_is_freed(
        tmp_path, tiny_fs, shards, workers):
    out = tiny_fs.path / "demos.h5"
    run = _collect(out, shards, workers)
    assert run.returncode == 0, run.stderr[-2000:]  # no crash (HDF5 used to segfault at exit)
    assert run.stdout.startswith("DiskFullError:"), (run.stdout, run.stderr[-2000:])
    assert str(out) in run.stdout and "free there" in run.stdout
    assert run.stderr.count("Traceback") == 0, run.stderr[-2000:]
    assert not out.exists() and _no_partial(tiny_fs.path) == []
    tiny_fs.resize("64m")  # space freed
    again = _collect(out, shards, workers)
    assert again.stdout.strip() == "collected", again.stderr[-2000:]
    reference = _collect(tmp_path / "reference.h5", shards, 1)
    assert reference.stdout.strip() == "collected"
    got, want = DemoFile(out).load_all(), DemoFile(tmp_path / "reference.h5").load_all()
    assert sorted(got) == sorted(want)
    for task in want:
        assert [d.attrs["seed"] for d in got[task]] == [d.attrs["seed"] for d in want[task]]
        for a, b in zip(got[task], want[task]):
            np.testing.assert_array_equal(a.obs["x"], b.obs["x"])
            np.testing.assert_array_equal(a.actions, b.actions)


def test_a_checkpoint_on_a_full_device_names_its_path(tiny_fs):
    import torch

    from osil.train import Trainer

    model = torch.nn.Linear(300, 300)  # ~350 KiB of weights and as much optimiser state
    path = tiny_fs.path / "run" / "model.pt"
    trainer = Trainer(model, lambda rng: torch.zeros(1, 300),
                      lambda m, b: m(b).pow(2).mean(), seed=0, checkpoint_path=path,
                      iterations_per_epoch=1, checkpoint_every=1)
    with pytest.raises(io.DiskFullError) as exc_info:
        trainer.fit(1, progress=False)
    assert str(path) in str(exc_info.value) and not path.exists()
    assert _no_partial(path.parent) == []


def test_a_video_on_a_real_full_device(tiny_fs):
    from osil.figures import Outputs

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(60)]
    out = Outputs("test.ipynb", "ci", {}, directory=tiny_fs.path)
    with pytest.raises(io.DiskFullError) as exc_info:
        out.save_video(frames, "video")
    assert str(tiny_fs.path / "video.mp4") in str(exc_info.value)
    assert [p.name for p in tiny_fs.path.iterdir() if p.suffix in (".mp4", ".tmp")] == []


def test_the_message_says_what_to_do():
    msg = str(io.DiskFullError(Path("/nowhere/x.pkl"), free=5 * 2**20))
    assert textwrap.dedent(msg).startswith("no space left on the device of /nowhere/x.pkl")
    assert "5.0 MiB free there" in msg and "run again" in msg
    assert os.fspath(io.DiskFullError("/a/b").path) == "/a/b"
