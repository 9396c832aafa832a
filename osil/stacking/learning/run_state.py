"""A stacking run's resume state, carried between machines in the repository.

A run resumes exactly from its cache folder (``Run.of(cfg).dir``: checkpoints, DAgger
rollouts, evaluations and their finished parts; ``docs/caches.md``). That folder
lives on one machine. To go on with a run elsewhere, pack the folder into the repository, commit
it, and unpack it on the other machine before running the notebook again:

    osil run-state pack --scale small       # here: runs/stacking/<run id>/, then git add + commit
    osil run-state unpack --scale small     # there, on a checkout of that commit
    osil run-state show --scale small       # what the pack and the cache each hold

The pack is every file of the folder, gzip-compressed, with its size and sha256 in
``state.json`` beside the run key it belongs to. Unpacking refuses a pack of another run (it
names the fields that differ), checks every file against its sha256 before moving it into place
(atomically), keeps the cache files that already hold the same bytes, and refuses to overwrite
one that holds other bytes. The datasets are not packed: the run rebuilds them from their seeds
(the run key holds the data key, so they are the same data) on the first call that needs them.

The unpacked files are the ones the run wrote, byte for byte, so the run resumes as it would have
on the first machine: the same losses and weights from every checkpoint. Results computed after
the move can differ only where the two machines' floating-point arithmetic does (another CPU's
BLAS kernels); ``osil run-state show`` prints the machines' processors for the record.

A pack is for a run in progress: once its policies ship (``policies/stacking/<scale>/``),
delete ``runs/stacking/<run id>/`` in the same commit. It grows with the run (a DAgger round's
rollouts are ~16 MB compressed; a finished ``small`` run packs to ~130 MB): commit it only while
the run needs it.
"""

from __future__ import annotations

import argparse
import ast
import datetime as _dt
import gzip
import hashlib
import json
import platform
import sys
import zlib
from collections.abc import Sequence
from pathlib import Path

from osil.io import atomic_write_bytes, atomic_write_text, repo_root

FORMAT = 1


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _run_files(folder: Path) -> list[str]:
    """The files of a run folder (paths relative to it, sorted), without the temporary files of
    writes in progress (``.name.XXXX.tmp``, ``osil.io.temp_path_for``)."""
    if not folder.is_dir():
        return []
    out = []
    for path in folder.rglob("*"):
        rel = path.relative_to(folder)
        if path.is_file() and not any(part.startswith(".") for part in rel.parts):
            out.append(rel.as_posix())
    return sorted(out)


def _processor() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def default_root() -> Path:
    """Where packs go: ``<repo>/runs``."""
    return repo_root() / "runs"


def pack_dir(run, root: str | Path | None = None) -> Path:
    """The pack of ``run`` (a :class:`~.runs.Run`): ``<root>/stacking/<run id>``."""
    from osil.stacking.learning.runs import FAMILY

    return Path(root or default_root()) / FAMILY / run.dir.name


def _read_state(folder: Path) -> dict | None:
    path = folder / "state.json"
    if not path.exists():
        return None
    try:
        state = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not a readable run state ({exc}): check it out again from "
                         "git, or pack the run again where its cache is") from None
    if state.get("format") != FORMAT:
        raise ValueError(f"{path} is a run state of format {state.get('format')!r}; this osil "
                         f"reads format {FORMAT}: use the osil version that packed it")
    return state


def pack(cfg, root: str | Path | None = None, verbose: bool = True) -> Path:
    """Pack the cache folder of ``cfg``'s run (a ``StackingConfig`` or ``Run``) into
    :func:`pack_dir`; returns it. Packing again updates it: only files that changed are
    compressed again, and files the run no longer has (finished evaluation parts) leave."""
    from osil.figures import git_commit
    from osil.stacking.learning.runs import Run

    run = Run.of(cfg)
    files = _run_files(run.dir)
    if not files:
        raise FileNotFoundError(f"the run {run.dir.name} has no files in {run.dir}: nothing to "
                                "pack (run the notebook here first, or check OSIL_CACHE_DIR)")
    dest = pack_dir(run, root)
    old = _read_state(dest) if dest.exists() else None
    if old is not None and old.get("run") != run.dir.name:
        raise ValueError(f"{dest} holds the state of run {old.get('run')!r}, not {run.dir.name}")
    old_files = {f["path"]: f for f in (old or {}).get("files", [])}
    entries = []
    for rel in files:
        src = run.dir / rel
        digest, size = _sha256(src), src.stat().st_size
        target = dest / "files" / (rel + ".gz")
        prev = old_files.get(rel)
        if not (prev and prev["sha256"] == digest and target.exists()):
            # mtime=0 (and no name in the header): the same file packs to the same bytes
            atomic_write_bytes(target, gzip.compress(src.read_bytes(), mtime=0))
        entries.append({"path": rel, "bytes": size, "sha256": digest})
    keep = {e["path"] + ".gz" for e in entries}
    for path in sorted((dest / "files").rglob("*.gz")):
        if path.relative_to(dest / "files").as_posix() not in keep:
            path.unlink()
    for folder in sorted((dest / "files").rglob("*"), reverse=True):
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()
    state = {
        "format": FORMAT, "family": "stacking", "run": run.dir.name,
        "run_key": json.loads(json.dumps(run.key)), "commit": git_commit(),
        "packed_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "processor": _processor(), "files": entries,
    }
    atomic_write_text(dest / "state.json", json.dumps(state, indent=1) + "\n")
    if verbose:
        packed = sum(p.stat().st_size for p in (dest / "files").rglob("*.gz"))
        print(f"packed run {run.dir.name}: {len(entries)} files, "
              f"{sum(e['bytes'] for e in entries) / 2**20:.1f} MiB in the cache, "
              f"{packed / 2**20:.1f} MiB in {dest}")
    return dest


def unpack(cfg, root: str | Path | None = None, verbose: bool = True) -> list[str]:
    """Restore the pack of ``cfg``'s run into its cache folder; returns the files written
    (those already there with the same bytes are kept). Raises ``FileNotFoundError`` if there is
    no pack, ``ValueError`` if the pack is of another run key or a cache file holds other bytes,
    ``osil.io.CorruptFileError`` if a packed file does not match its sha256."""
    from osil.io import CorruptFileError
    from osil.stacking.learning.runs import Run
    from osil.stacking.learning.shipped import key_differences

    run = Run.of(cfg)
    src = pack_dir(run, root)
    state = _read_state(src)
    if state is None:
        raise FileNotFoundError(
            f"no packed state of run {run.dir.name} in {src}: pack it where the run's cache is "
            "(osil run-state pack, with the same scale and settings), commit and check out "
            "runs/, or check the settings: they name the run")
    diff = key_differences(state["run_key"], json.loads(json.dumps(run.key)))
    if diff:
        raise ValueError(f"{src} is the state of another run: its key differs in "
                         f"{', '.join(diff[:8])}{' ...' if len(diff) > 8 else ''}")
    # every refusal before the first write: a refused unpack leaves the cache as it was
    todo = []
    for entry in state["files"]:
        target = run.dir / entry["path"]
        if not target.exists():
            todo.append(entry)
        elif _sha256(target) != entry["sha256"]:
            raise ValueError(
                f"{target} holds other bytes than the packed file: the cache has gone on past "
                "the pack (pack it again here instead), or the file is stale; move it away "
                "to restore the pack's")
    written = []
    for entry in todo:
        rel = entry["path"]
        target = run.dir / rel
        packed = src / "files" / (rel + ".gz")
        if not packed.exists():
            raise CorruptFileError(packed, "is missing from the pack",
                                   "check out runs/ again from git, or pack the run again")
        try:
            data = gzip.decompress(packed.read_bytes())
        except (gzip.BadGzipFile, EOFError, zlib.error) as exc:
            raise CorruptFileError(packed, f"is not a readable gzip file ({exc})",
                                   "check out runs/ again from git") from None
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise CorruptFileError(packed, "does not match the sha256 in state.json",
                                   "check out runs/ again from git")
        atomic_write_bytes(target, data)  # makes the folder; a full disk leaves no file
        written.append(rel)
    if verbose:
        print(f"unpacked run {run.dir.name} into {run.dir}: {len(written)} files written, "
              f"{len(state['files']) - len(written)} already there (packed at "
              f"{state.get('packed_at')}, commit {state.get('commit')}, "
              f"on {state.get('processor')})")
    return written


def show(cfg, root: str | Path | None = None) -> dict:
    """What the pack and the cache folder of ``cfg``'s run hold: ``{"run", "pack", "cache",
    "same", "only_pack", "only_cache", "different", "packed_on", "here"}``."""
    from osil.stacking.learning.runs import Run

    run = Run.of(cfg)
    src = pack_dir(run, root)
    state = _read_state(src) if src.exists() else None
    packed = {e["path"]: e["sha256"] for e in (state or {}).get("files", [])}
    cached = {rel: _sha256(run.dir / rel) for rel in _run_files(run.dir)}
    return {
        "run": run.dir.name, "pack": str(src) if state else None, "cache": str(run.dir),
        "same": sorted(k for k in packed if cached.get(k) == packed[k]),
        "only_pack": sorted(set(packed) - set(cached)),
        "only_cache": sorted(set(cached) - set(packed)),
        "different": sorted(k for k in packed if k in cached and cached[k] != packed[k]),
        "packed_on": (state or {}).get("processor"), "here": _processor(),
    }


def _value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a bare word: a string (scale names, "discrete")


def main(argv: Sequence[str] | None = None) -> int:
    """``osil run-state {pack,unpack,show} --scale SCALE [--set field=value ...]``."""
    p = argparse.ArgumentParser(
        prog="osil run-state",
        description="Carry a stacking run's resume state (its cache folder) between machines "
                    "through the repository (runs/stacking/<run id>/).")
    p.add_argument("action", choices=("pack", "unpack", "show"))
    p.add_argument("--scale", default="small", help="the preset (ci | small | paper)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a StackingConfig field the run was started with, as notebook 03's "
                        "parameter of the same name (e.g. --set bc_iterations=20000); repeat")
    p.add_argument("--root", default=None, help="where packs are (default: <repo>/runs)")
    args = p.parse_args(argv)
    from osil.config import load_config

    overrides = {}
    for item in args.set:
        field, eq, value = item.partition("=")
        if not eq or not field:
            p.error(f"--set {item!r}: write FIELD=VALUE, e.g. --set bc_iterations=20000")
        overrides[field.strip()] = _value(value.strip())
    try:
        cfg = load_config("stacking", args.scale, **overrides)
        if args.action == "pack":
            pack(cfg, args.root)
        elif args.action == "unpack":
            unpack(cfg, args.root)
        else:
            s = show(cfg, args.root)
            print(f"run {s['run']}\n  cache: {s['cache']}\n  pack:  {s['pack'] or '(none)'}")
            for name in ("same", "only_pack", "only_cache", "different"):
                print(f"  {name.replace('_', ' ')}: {len(s[name])}"
                      + "".join(f"\n    {f}" for f in s[name] if name != "same"))
            print(f"  packed on: {s['packed_on']}\n  here:      {s['here']}")
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"osil run-state: error: {exc}", file=sys.stderr)
        return 2
    return 0


__all__ = ["default_root", "main", "pack", "pack_dir", "show", "unpack"]
