"""The one helper that writes figures (PNG + PDF) and tables (CSV + Markdown), with a manifest.

Every artefact in ``figures/`` is written through :class:`Outputs`, and ``figures/manifest.json``
has one entry per written file, keyed by its file name (``"fig3_stacking_success.png"``): its
``kind`` (figure or table), ``files`` (every file of the save call that wrote it, itself
included), ``caption``, and the ``notebook``, ``scale``, ``seeds``, ``commit``, ``date`` and
``config`` that produced it, and, for results of learned policies, ``policies``: the run that
trained them (:func:`osil.stacking.learning.shipped.policies_id`, the name of the shipped card's
run), so that :func:`policies_of` can tell whether two learned figures share their policies.
Keys are file names, not save names, because a figure and a table
may share a name (``stacking_task_set.png`` and ``stacking_task_set.csv``) and must not
overwrite each other's entries. Runs at ``ci`` scale write into a scratch folder
(``scratch/figures-ci`` or ``$OSIL_FIGURES_DIR``) and never touch ``figures/``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import subprocess
from pathlib import Path
from typing import Any

from osil.io import atomic_write_bytes, atomic_write_text, env_path, repo_root

MANIFEST = "manifest.json"


def figures_dir(scale: str) -> Path:
    """Where a run at ``scale`` writes: ``$OSIL_FIGURES_DIR`` (a relative path from the
    repository root), else ``figures/``, or ``scratch/figures-ci`` at ``ci``."""
    override = env_path("OSIL_FIGURES_DIR")
    if override:
        return override
    if scale == "ci":
        return repo_root() / "scratch" / "figures-ci"
    return repo_root() / "figures"


def git_commit() -> str:
    """The current commit (with ``-dirty`` if the tree has uncommitted changes outside
    ``figures/``, ``notebooks/executed/`` and ``policies/``), or 'unknown'."""
    try:
        root = repo_root()
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            # a run's outputs do not make the code dirty: figures/ with its manifest, the
            # executed copy that papermill rewrites cell by cell while the notebook runs, and
            # the policies notebook 03 ships (a rerun over uncommitted ones finds them changed)
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
             ":(exclude)figures", ":(exclude)notebooks/executed", ":(exclude)policies"],
            cwd=root, capture_output=True, text=True, check=True,
        ).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# What every ci table and figure says of itself: ci runs a few iterations and episodes to show
# that the code runs end to end, and its numbers are not results (small's are).
SMOKE_NOTE = ("ci smoke run: a few iterations and episodes to check that the code runs, "
              "not a result (the results are the small run's, in figures/)")


class Outputs:
    """Writes a notebook's figures and tables and records them in the manifest.

    Args:
        notebook: the notebook's file name, e.g. ``"02_particle.ipynb"``.
        scale: the scale preset the run used.
        seeds: the seeds that determine the run (a dict, e.g. ``{"seed": 0}``).
        config: the run's config (a dict), recorded with each entry.
        directory: where to write; defaults to :func:`figures_dir`.
        policies: the learned policies behind every result this notebook writes (their run's
            id), recorded in each entry; None for a notebook of no learned policy.
    """

    def __init__(
        self,
        notebook: str,
        scale: str,
        seeds: dict[str, Any],
        config: dict[str, Any] | None = None,
        directory: str | Path | None = None,
        policies: str | None = None,
    ):
        self.notebook = notebook
        self.policies = policies
        self.scale = scale
        self.seeds = dict(seeds)
        self.config = config or {}
        self.directory = Path(directory) if directory is not None else figures_dir(scale)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.commit = git_commit()
        self._written: set[str] = set()  # files this instance wrote (retire_unwritten)

    @property
    def smoke(self) -> bool:
        """Whether this is a ``ci`` run, whose tables and figures each say they are a smoke
        run (:data:`SMOKE_NOTE`): in the file, in its manifest caption and where it is shown."""
        return self.scale == "ci"

    def _caption(self, caption: str) -> str:
        return f"[{SMOKE_NOTE}] {caption}".rstrip() if self.smoke else caption

    @contextlib.contextmanager
    def _manifest(self):
        """The manifest as a dict, written back (sorted, atomically) when the block ends; the
        read-modify-write holds a lock, since notebooks may run side by side."""
        with open(self.directory / ".manifest.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            path = self.directory / MANIFEST
            manifest = json.loads(path.read_text()) if path.exists() else {}
            yield manifest
            text = json.dumps(dict(sorted(manifest.items())), indent=2, default=str) + "\n"
            atomic_write_text(path, text)

    def _record(self, files: list[str], kind: str, caption: str) -> None:
        entry = {
            "kind": kind,
            "files": files,
            "caption": caption,
            "notebook": self.notebook,
            "scale": self.scale,
            "seeds": self.seeds,
            "commit": self.commit,
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "config": self.config,
        }
        if self.policies is not None:
            entry["policies"] = self.policies
        with self._manifest() as manifest:
            for file in files:  # one entry per file: see the module docstring
                manifest[file] = entry
        self._written.update(files)

    def save_figure(self, fig, name: str, caption: str = "") -> list[Path]:
        """Save a matplotlib figure as ``<name>.png`` and ``<name>.pdf``."""
        import io

        if self.smoke:
            if not getattr(fig, "_osil_smoke_mark", False):  # shown, saved, marked once
                fig._osil_smoke_mark = True
                fig.text(0.5, 1.0, "ci SMOKE RUN: not a result", ha="center", va="bottom",
                         color="#b00", fontsize=12, fontweight="bold")
            print(f"{name}: {SMOKE_NOTE}")
        paths = []
        for ext in ("png", "pdf"):
            buf = io.BytesIO()
            # no creation date in the PDF: a rerun that draws the same figure writes the same
            # bytes, so git shows only figures whose content changed
            meta = {"CreationDate": None} if ext == "pdf" else None
            fig.savefig(buf, format=ext, dpi=150, bbox_inches="tight", metadata=meta)
            path = self.directory / f"{name}.{ext}"
            atomic_write_bytes(path, buf.getvalue())
            paths.append(path)
        self._record([p.name for p in paths], "figure", self._caption(caption))
        return paths

    def save_table(self, df, name: str, caption: str = "", float_format: str = "%.1f"):
        """Save a pandas DataFrame as ``<name>.csv`` and ``<name>.md``."""
        csv_path = self.directory / f"{name}.csv"
        md_path = self.directory / f"{name}.md"
        atomic_write_text(csv_path, df.to_csv())
        flat = df.copy()
        if flat.columns.nlevels > 1:  # Markdown has one header row: "Plain LSTM / ours"
            flat.columns = [" / ".join(str(c) for c in col) for col in flat.columns]
        if flat.index.nlevels > 1:
            flat.index = [" / ".join(str(c) for c in row) for row in flat.index]
        md = (f"{caption}\n\n" if caption else "") + flat.to_markdown(floatfmt=float_format[1:])
        if self.smoke:
            md = f"> **{SMOKE_NOTE}**\n\n{md}"
            print(f"{name}: {SMOKE_NOTE}")
        atomic_write_text(md_path, md + "\n")
        self._record([csv_path.name, md_path.name], "table", self._caption(caption))
        return [csv_path, md_path]

    def save_video(self, frames, name: str, caption: str = "", fps: float = 25.0) -> Path:
        """Save ``frames`` ((H, W, 3) uint8 arrays, H and W even) as ``<name>.mp4`` (H.264
        through imageio's ffmpeg plugin, ``imageio-ffmpeg``), written to a temporary file and
        moved into place."""
        import imageio.v2 as imageio

        from osil.io import DiskFullError, free_bytes, is_disk_full, temp_path_for

        if not len(frames):
            raise ValueError(f"video {name!r} has no frames")
        path = self.directory / f"{name}.mp4"
        reserved = temp_path_for(path)
        tmp = reserved.with_suffix(".mp4")  # ffmpeg picks the container by the suffix
        try:
            try:
                imageio.mimsave(tmp, [_even(f) for f in frames], fps=fps, codec="libx264",
                                quality=6, macro_block_size=1)
            except (OSError, RuntimeError) as exc:
                # ffmpeg reports a full device on its own stderr; here it is a broken pipe
                if is_disk_full(exc) or free_bytes(tmp) < _NEARLY_FULL:
                    raise DiskFullError(path) from exc
                raise
            if free_bytes(tmp) < _NEARLY_FULL:  # ffmpeg may fail on its trailer silently
                raise DiskFullError(path)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
            reserved.unlink(missing_ok=True)
        self._record([path.name], "video", self._caption(caption))
        return path

    def retire_unwritten(self, prefix: str) -> list[str]:
        """Remove this notebook's files named ``<prefix>...`` that this instance did not write,
        with their manifest entries, and return their names.

        For a family of outputs whose members depend on the results (one video per outcome
        class the evaluation found): a member the run no longer writes would otherwise stay
        in ``figures/`` from an earlier run, beside the new ones. Files of other notebooks are
        never touched."""
        with self._manifest() as manifest:
            stale = sorted(name for name, entry in manifest.items()
                           if name.startswith(prefix) and name not in self._written
                           and entry.get("notebook") == self.notebook)
            for name in stale:
                del manifest[name]
        for name in stale:  # after the manifest: never an entry without its file
            (self.directory / name).unlink(missing_ok=True)
            print(f"removed {name}: this run did not write it")
        return stale


# Free bytes below which a video write is taken for one that met a full device: ffmpeg, which
# writes the file itself, says so only on its stderr, and may even exit without an error when
# only its trailer failed.
_NEARLY_FULL = 1 << 20


def _even(frame):
    """``frame`` cropped to even height and width (H.264 with yuv420p needs both)."""
    import numpy as np

    f = np.asarray(frame, np.uint8)
    return f[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2]


# The notebooks whose every figure and table is a result of learned stacking policies.
LEARNED_NOTEBOOKS = ("03_stacking.ipynb", "04_ensembles_failures.ipynb")


def policies_of(manifest: dict, notebooks=LEARNED_NOTEBOOKS) -> dict[str, list[str]]:
    """The learned policies behind the files of ``notebooks`` in ``manifest`` (a manifest's
    dict): ``{policies id: [files]}``, with the files that name none under ``"(none named)"``.
    One key means every learned figure and table comes from one set of policies."""
    out: dict[str, list[str]] = {}
    for name, entry in sorted(manifest.items()):
        if entry.get("notebook") in notebooks:
            out.setdefault(entry.get("policies") or "(none named)", []).append(name)
    return out
