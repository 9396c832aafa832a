"""Resumable, parallel collection of demonstrations into one file of the project's layout.

A collection is a list of *shards*: small, picklable job descriptions (say, one task and a range
of seeds). A process pool runs ``worker(shard) -> {task: [Demo, ...]}``; each finished shard is
written atomically to ``<out>.shards/shard_<i>.h5``. When all shards exist they are merged, in
shard order, into ``<out>`` (atomically) and the shard folder is removed. A killed collection
therefore resumes on rerun: finished shards are kept, unfinished ones are redone from their own
seeds, so nothing is lost or duplicated and the result does not depend on the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from osil.data.hdf5 import Demo, DemoFile, SchemaError, write_demos


def _shard_path(shard_dir: Path, i: int) -> Path:
    return shard_dir / f"shard_{i:05d}.h5"


def _run_shard(args):
    worker, shard, path, meta = args
    demos = worker(shard)
    write_demos(path, demos, **meta)
    return path


def collect_sharded(
    out_path: str | Path,
    shards: Sequence[Any],
    worker: Callable[[Any], Mapping[str, list[Demo]]],
    *,
    family: str,
    env_kwargs: Mapping[str, Any],
    config: Mapping[str, Any] | None = None,
    config_hash: str = "",
    task_attrs: Mapping[str, Mapping[str, Any]] | None = None,
    workers: int = 1,
    progress: bool = True,
    mp_context: str = "spawn",
) -> Path:
    """Collect ``shards`` with ``worker`` into ``out_path``; resume if interrupted.

    ``worker`` must be a module-level function (it is pickled to the pool's processes).
    Returns ``out_path``. If ``out_path`` already exists it is validated and returned as is.
    """
    out_path = Path(out_path)
    if out_path.exists():
        DemoFile(out_path, family=family)  # raises a SchemaError for a stale file
        return out_path
    shard_dir = out_path.with_name(out_path.name + ".shards")
    shard_dir.mkdir(parents=True, exist_ok=True)
    meta = dict(family=family, env_kwargs=env_kwargs, config=config, config_hash=config_hash)

    todo = []
    for i, shard in enumerate(shards):
        path = _shard_path(shard_dir, i)
        if path.exists():
            try:
                if DemoFile(path, family=family).attrs.get("config_hash") == config_hash:
                    continue
            except SchemaError:
                pass
            path.unlink()
        todo.append((worker, shard, path, meta))

    bar = None
    if progress and todo:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(shards), initial=len(shards) - len(todo), desc="collect shards")
    if workers <= 1 or len(todo) <= 1:
        for job in todo:
            _run_shard(job)
            if bar:
                bar.update(1)
    else:
        ctx = mp.get_context(mp_context)
        with ctx.Pool(processes=min(workers, len(todo))) as pool:
            for _ in pool.imap_unordered(_run_shard, todo):
                if bar:
                    bar.update(1)
    if bar:
        bar.close()

    merged: dict[str, list[Demo]] = {}
    for i in range(len(shards)):
        for task, demos in DemoFile(_shard_path(shard_dir, i), family=family).load_all().items():
            merged.setdefault(task, []).extend(demos)
    write_demos(out_path, merged, task_attrs=task_attrs, **meta)
    shutil.rmtree(shard_dir, ignore_errors=True)
    return out_path
