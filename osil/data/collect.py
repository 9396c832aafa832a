"""Resumable, parallel collection of demonstrations into one file of the project's layout.

A collection is a list of *shards*: small, picklable job descriptions (say, one task and a range
of seeds). The executor (:mod:`osil.executor`: a local process pool, or Ray) runs
``worker(shard) -> {task: [StoredDemo, ...]}``; each finished shard is
written atomically to ``<out>.shards/shard_<i>.h5``. When all shards exist they are merged, in
shard order, into ``<out>`` (atomically) and the shard folder is removed. A killed collection
therefore resumes on rerun: finished shards are kept, unfinished ones are redone from their own
seeds, so nothing is lost or duplicated and the result does not depend on the number of workers.

Locking: everything a collection does to ``<out>``, its temporary files and its shard folder
happens while holding the file lock ``.<out name>.lock`` next to ``<out>`` (``filelock``; the lock
file itself stays, so that every waiter locks the same file). A second process collecting the same
file waits for the first (saying so on stderr) and then loads the finished file instead of
collecting it again. Holding the lock, a run first deletes what a killed run left: temporary files
(``.<out name>.*.tmp`` and ``.shard_*.tmp``: no live writer can own them, since writers hold the
lock) and stray shards (any shard when ``<out>`` is complete, or one beyond the shard list).
Local pool workers are killed with their parent (Linux), and Ray stops a dead driver's tasks, so
a killed collector leaves no worker writing.

An existing ``<out>`` is validated, not trusted: its schema, family and stored ``config_hash``
must match what is asked for, else :class:`SchemaError` says how to fix it. Shards kept from a
killed run are checked the same way and read in full against their checksums (a stale or damaged
one is redone).
"""

from __future__ import annotations

import glob
import shutil
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from filelock import FileLock, Timeout

from osil.data.hdf5 import DemoFile, SchemaError, StoredDemo, write_demos
from osil.executor import run_jobs


def _shard_path(shard_dir: Path, i: int) -> Path:
    return shard_dir / f"shard_{i:05d}.h5"


def lock_path(out_path: str | Path) -> Path:
    """The lock file guarding the collection of ``out_path``."""
    out_path = Path(out_path)
    return out_path.with_name(f".{out_path.name}.lock")


def _run_shard(args):
    worker, shard, path, meta = args
    demos = worker(shard)
    write_demos(path, demos, **meta)
    return path


def _unlink(paths) -> None:
    for path in paths:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def _check_existing(out_path: Path, family: str, config_hash: str) -> Path:
    stored = DemoFile(out_path, family=family).attrs.get("config_hash")  # SchemaError if stale
    if stored != config_hash:
        raise SchemaError(
            f"{out_path} was collected for config hash {stored!r}, but config hash "
            f"{config_hash!r} was asked for: delete it (it will be collected again for the "
            "config asked for), or ask for the config it was collected with"
        )
    return out_path


def collect_sharded(
    out_path: str | Path,
    shards: Sequence[Any],
    worker: Callable[[Any], Mapping[str, list[StoredDemo]]],
    *,
    family: str,
    env_kwargs: Mapping[str, Any],
    config: Mapping[str, Any] | None = None,
    config_hash: str = "",
    task_attrs: Mapping[str, Mapping[str, Any]] | None = None,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Collect ``shards`` with ``worker`` into ``out_path``; resume if interrupted.

    ``worker`` must be a module-level function: shards run as jobs of
    :func:`osil.executor.run_jobs` (the local pool or Ray; on a cluster ``out_path`` must be on
    storage every worker can write).
    Returns ``out_path``. If ``out_path`` already exists it is validated (schema, family,
    ``config_hash``) and returned as is. Concurrent calls for one ``out_path`` (threads or
    processes) run one after the other: the later ones find the finished file.
    """
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(lock_path(out_path))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        print(f"waiting for another process collecting {out_path} (lock {lock.lock_file})",
              file=sys.stderr, flush=True)
        lock.acquire()
    except OSError:
        if out_path.exists():  # a read-only cache: nothing to write or clean, only to check
            return _check_existing(out_path, family, config_hash)
        raise
    try:
        return _collect_locked(out_path, shards, worker, family=family, env_kwargs=env_kwargs,
                               config=config, config_hash=config_hash, task_attrs=task_attrs,
                               workers=workers, progress=progress)
    finally:
        lock.release()


def _collect_locked(out_path: Path, shards, worker, *, family, env_kwargs, config, config_hash,
                    task_attrs, workers, progress) -> Path:
    shard_dir = out_path.with_name(out_path.name + ".shards")
    # what a killed run left (the lock is ours, so no live writer owns any of it)
    _unlink(out_path.parent.glob(f".{glob.escape(out_path.name)}.*.tmp"))
    if out_path.exists():
        shutil.rmtree(shard_dir, ignore_errors=True)  # killed between the merge and this
        return _check_existing(out_path, family, config_hash)
    shard_dir.mkdir(parents=True, exist_ok=True)
    expected = {_shard_path(shard_dir, i) for i in range(len(shards))}
    _unlink(shard_dir.glob(".shard_*.tmp"))
    _unlink(p for p in shard_dir.glob("shard_*.h5") if p not in expected)
    meta = dict(family=family, env_kwargs=env_kwargs, config=config, config_hash=config_hash)

    todo = []
    for i, shard in enumerate(shards):
        path = _shard_path(shard_dir, i)
        if path.exists():
            try:
                found = DemoFile(path, family=family)
                if found.attrs.get("config_hash") == config_hash:
                    found.load_all()  # every array against its checksum, before trusting it
                    continue
            except SchemaError:  # another schema, or damaged (CorruptDemoFileError): redo it
                pass
            path.unlink()
        todo.append((worker, shard, path, meta))

    bar = None
    if progress and todo:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(shards), initial=len(shards) - len(todo), desc="collect shards")
    run_jobs(_run_shard, todo, max(1, workers), progress=False,
             on_done=(lambda _: bar.update(1)) if bar else None)
    if bar:
        bar.close()

    merged: dict[str, list[StoredDemo]] = {}
    for i in range(len(shards)):
        for task, demos in DemoFile(_shard_path(shard_dir, i), family=family).load_all().items():
            merged.setdefault(task, []).extend(demos)
    write_demos(out_path, merged, task_attrs=task_attrs, **meta)
    shutil.rmtree(shard_dir, ignore_errors=True)
    return out_path
