"""Every numbered notebook runs end to end at ``ci`` scale (papermill), writing only to scratch."""

import json
from pathlib import Path

import pytest

from osil.io import repo_root

NOTEBOOKS = sorted((repo_root() / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def _committed_figures():
    d = repo_root() / "figures"
    return {p.name: p.stat().st_mtime_ns for p in d.iterdir()} if d.exists() else {}


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_at_ci_scale(path: Path, tmp_path, monkeypatch):
    """The notebook runs at ci scale and, with no override set, its figures and tables land in
    the documented scratch folder (``scratch/figures-ci``), never in ``figures/``."""
    import datetime as dt

    import papermill

    monkeypatch.delenv("OSIL_FIGURES_DIR")  # ci scale must pick the scratch folder on its own
    figures = repo_root() / "scratch" / "figures-ci"
    start = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    before = _committed_figures()
    papermill.execute_notebook(
        str(path), str(tmp_path / path.name), parameters={"scale": "ci"},
        cwd=str(path.parent), progress_bar=False, kernel_name="python3",
    )
    manifest = json.loads((figures / "manifest.json").read_text())
    ours = {name: e for name, e in manifest.items() if e["notebook"] == path.name
            and dt.datetime.fromisoformat(e["date"]) >= start}
    assert ours, "the notebook wrote no figures or tables to scratch/figures-ci"
    for name, entry in ours.items():
        assert entry["scale"] == "ci" and name in entry["files"]
        assert (figures / name).stat().st_size > 0, name
    assert _committed_figures() == before


def test_notebooks_are_stripped_and_parameterised():
    for path in NOTEBOOKS:
        nb = json.loads(path.read_text())
        cells = nb["cells"]
        tagged = [i for i, c in enumerate(cells) if "parameters" in c["metadata"].get("tags", [])]
        assert len(tagged) == 1, f"{path.name}: exactly one parameters cell"
        assert "scale" in "".join(cells[tagged[0]]["source"])
        assert not any(c.get("outputs") for c in cells), f"{path.name} has outputs"
        # nbformat 4.5 cell ids (a missing one is a warning today, an error in nbformat 6)
        ids = [c.get("id") for c in cells]
        assert (nb["nbformat"], nb["nbformat_minor"]) >= (4, 5) and all(ids), \
            f"{path.name}: cells without ids; run nbformat.validator.normalize on it"
        assert len(set(ids)) == len(ids), f"{path.name}: repeated cell ids"
