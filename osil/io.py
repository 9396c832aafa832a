"""Atomic file writes, checked files and the project's standard locations (repository root,
cache).

Checked files (:func:`atomic_write_checked`, :func:`read_checked`; pickles and checkpoints are
written this way) start with a 48-byte header::

    magic b"OSILCHK1" (8 bytes) | payload length, uint64 little-endian (8) | sha256(payload) (32)

followed by the payload. Reading compares the length and the digest, so a truncated, overwritten
or foreign file raises :class:`CorruptFileError` (naming the file and the fix) instead of loading
wrong values or failing inside the unpickler.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import pickle
import shutil
import struct
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def repo_root() -> Path:
    """The checkout's root (the folder holding ``pyproject.toml``), or the working directory."""
    here = Path(__file__).resolve().parent.parent
    if (here / "pyproject.toml").exists():
        return here
    return Path.cwd()


def env_path(name: str) -> Path | None:
    """The folder an environment variable names, or None if it is unset or empty. A relative
    path is taken from the repository root, not from the working directory: notebooks run with
    their kernel in ``notebooks/`` (papermill ``--cwd notebooks``, JupyterLab), and a relative
    ``OSIL_CACHE_DIR=mycache`` must name one folder for them and for scripts alike."""
    value = os.environ.get(name)
    if not value:
        return None
    path = Path(value).expanduser()
    return path if path.is_absolute() else repo_root() / path


def shown_path(path) -> str:
    """``path`` as printed to a reader: relative to the repository root when it lies inside it
    (``cache/stacking/...``, the same in every checkout and in a committed executed notebook),
    else as given."""
    given = Path(os.path.abspath(path))  # first unresolved: a symlinked cache stays cache/
    for candidate in (given, given.resolve()):
        try:
            return str(candidate.relative_to(repo_root()))
        except ValueError:
            pass
    return str(path)


def cache_dir() -> Path:
    """Where datasets and checkpoints are cached: ``$OSIL_CACHE_DIR`` (a relative path from the
    repository root) or ``<repo>/cache``."""
    path = env_path("OSIL_CACHE_DIR") or repo_root() / "cache"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def temp_path_for(path: str | Path) -> Path:
    """A fresh temporary path in the same folder as ``path`` (so ``os.replace`` is atomic),
    with the permissions a plain ``open(path, "w")`` would give (mkstemp's are 0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())
    os.close(fd)
    return Path(tmp)


class DiskFullError(OSError):
    """A write that found no space left on its device. The message names the file, the space
    left there and what to do; the write left no partial file (writes are atomic), and a long
    job keeps its finished parts, so running it again after freeing space resumes it."""

    def __init__(self, path: str | Path, free: int | None = None):
        self.path = Path(path)
        self.free = free_bytes(self.path) if free is None else int(free)
        self.message = (
            f"no space left on the device of {self.path} ({_size(self.free)} free there): "
            "free some space, or point OSIL_CACHE_DIR (caches) or OSIL_FIGURES_DIR (figures) "
            "at a larger disk, then run again; no partial file was kept, and a long job "
            "resumes from its finished parts")
        super().__init__(errno.ENOSPC, self.message, str(self.path))

    def __str__(self) -> str:
        return self.message

    def __reduce__(self):  # rebuilt from its parts when it crosses a process pool
        return type(self), (self.path, self.free)


def free_bytes(path: str | Path) -> int:
    """Bytes free on the device that holds ``path`` (or its nearest existing folder)."""
    path = Path(path)
    for folder in (path, *path.parents):
        if folder.exists():
            try:
                return shutil.disk_usage(folder).free
            except OSError:
                return 0
    return 0


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


# errno 28 (ENOSPC) and 122 (EDQUOT, a full quota), and how the HDF5 library reports them
_FULL_ERRNOS = {errno.ENOSPC, getattr(errno, "EDQUOT", 122)}
_FULL_TEXT = ("No space left on device", "errno = 28", "Disk quota exceeded")


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` (or an exception it was raised from) is a device or quota running out."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, DiskFullError):
            return True
        if isinstance(exc, OSError) and exc.errno in _FULL_ERRNOS:
            return True
        if isinstance(exc, (OSError, RuntimeError)) and any(t in str(exc) for t in _FULL_TEXT):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


@contextlib.contextmanager
def disk_full_as_error(path: str | Path):
    """Turn a full device met while writing ``path`` into :class:`DiskFullError`."""
    try:
        yield
    except DiskFullError:
        raise
    except (OSError, RuntimeError) as exc:
        if is_disk_full(exc):
            raise DiskFullError(path) from exc
        raise


def atomic_write_bytes(path: str | Path, data: bytes, *more: bytes) -> None:
    """Write ``data`` (then each of ``more``) to ``path`` so that readers see the old file or the
    new one, never half; a full device raises :class:`DiskFullError` and leaves no file."""
    with disk_full_as_error(path):
        tmp = temp_path_for(path)
        try:
            with open(tmp, "wb") as f:
                for chunk in (data, *more):
                    f.write(chunk)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


class CorruptFileError(ValueError):
    """A cached file that cannot be trusted: truncated, overwritten, not the expected format, or
    written by code that can no longer read it. ``CorruptFileError(path, reason, fix)``; the
    message names the file, what is wrong and the fix (by default: delete it; the project
    rebuilds it on the next run)."""

    def __init__(self, path: str | Path, reason: str = "is corrupt",
                 fix: str = "delete it; it will be rebuilt"):
        self.path = Path(path)
        self.reason = reason
        self.fix = fix
        super().__init__(f"{self.path} {reason}: {fix}")

    def __reduce__(self):  # rebuilt from its parts when it crosses a process pool
        return type(self), (self.path, self.reason, self.fix)


CHECKED_MAGIC = b"OSILCHK1"
# A header claiming more data than this (1 TiB) was damaged, not written: no osil file is that
# long, so the file is not "truncated" but carries a broken length field.
_MAX_PLAUSIBLE_BYTES = 1 << 40
_HEADER = struct.Struct(f"<{len(CHECKED_MAGIC)}sQ32s")


def atomic_write_checked(path: str | Path, data: bytes) -> None:
    """Write ``data`` atomically behind a header carrying its length and sha256 (read it back
    with :func:`read_checked`)."""
    data = memoryview(data).cast("B")
    header = _HEADER.pack(CHECKED_MAGIC, len(data), hashlib.sha256(data).digest())
    atomic_write_bytes(path, header, data)


def read_checked(path: str | Path) -> memoryview:
    """The payload of a file written by :func:`atomic_write_checked` (a view of the bytes read,
    not a copy: a large pickle is held once, not twice); raises
    :class:`CorruptFileError` if it is truncated, longer, altered or has no header (written in
    another format), ``FileNotFoundError`` if it does not exist."""
    path = Path(path)
    with open(path, "rb") as f:
        raw = f.read()
    if not raw.startswith(CHECKED_MAGIC):
        if CHECKED_MAGIC.startswith(raw):
            raise CorruptFileError(path, f"is truncated ({len(raw)} bytes, not even a header)")
        raise CorruptFileError(
            path, "has no osil checksum header (written by an older osil version, or not an "
            "osil file)")
    if len(raw) < _HEADER.size:
        raise CorruptFileError(path, f"is truncated ({len(raw)} bytes, not even a header)")
    _, length, digest = _HEADER.unpack_from(raw)
    payload = memoryview(raw)[_HEADER.size:]
    if len(payload) != length:
        if hashlib.sha256(payload).digest() == digest or length > _MAX_PLAUSIBLE_BYTES:
            # the data is whole (or no file is that long): the header's length is what broke
            raise CorruptFileError(
                path, f"has a damaged header (its length field is unreadable; the file holds "
                f"{len(payload)} bytes of data)")
        what = "truncated" if len(payload) < length else "longer than written"
        raise CorruptFileError(
            path, f"is {what} ({len(payload)} bytes of data, its header says {length})")
    if hashlib.sha256(payload).digest() != digest:
        raise CorruptFileError(path, "does not match its sha256 checksum (the file is corrupted)")
    return payload


def save_pickle(path: str | Path, obj: Any) -> None:
    """Pickle ``obj`` to ``path`` atomically, as a checked file."""
    atomic_write_checked(path, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def load_pickle(path: str | Path) -> Any:
    """Unpickle a file written by :func:`save_pickle`; :class:`CorruptFileError` if the file is
    damaged or cannot be unpickled by this code (its classes changed since it was written)."""
    data = read_checked(path)
    try:
        return pickle.loads(data)
    except Exception as exc:  # intact bytes this code cannot rebuild: a stale cache entry
        raise CorruptFileError(
            path, f"cannot be unpickled by this code ({type(exc).__name__}: {exc})") from exc


def parts_dir(path: str | Path) -> Path:
    """Where the finished parts of ``path``'s computation wait until ``path`` is written."""
    path = Path(path)
    return path.with_name(path.name + ".parts")


def cached_pickle(path: str | Path, fn: Callable[[Path], Any]) -> Any:
    """``path``'s result, or ``fn(parts_dir)`` saved there: the computation keeps its finished
    parts under :func:`parts_dir` (a killed run resumes from them), removed once the whole
    result is saved."""
    path = Path(path)
    if path.exists():
        return load_pickle(path)
    parts = parts_dir(path)
    result = fn(parts)
    save_pickle(path, result)
    shutil.rmtree(parts, ignore_errors=True)
    return result
