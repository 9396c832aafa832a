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
    import papermill

    figures = tmp_path / "figures"
    monkeypatch.delenv("OSIL_FIGURES_DIR")  # ci scale must pick the scratch folder on its own
    monkeypatch.setenv("OSIL_FIGURES_DIR", str(figures))
    before = _committed_figures()
    papermill.execute_notebook(
        str(path), str(tmp_path / path.name), parameters={"scale": "ci"},
        cwd=str(path.parent), progress_bar=False, kernel_name="python3",
    )
    manifest = json.loads((figures / "manifest.json").read_text())
    assert manifest, "the notebook wrote no figures or tables"
    for entry in manifest.values():
        assert entry["notebook"] == path.name and entry["scale"] == "ci"
        for f in entry["files"]:
            assert (figures / f).stat().st_size > 0, f
    assert _committed_figures() == before


def test_notebooks_are_stripped_and_parameterised():
    for path in NOTEBOOKS:
        nb = json.loads(path.read_text())
        cells = nb["cells"]
        tagged = [i for i, c in enumerate(cells) if "parameters" in c["metadata"].get("tags", [])]
        assert len(tagged) == 1, f"{path.name}: exactly one parameters cell"
        assert "scale" in "".join(cells[tagged[0]]["source"])
        assert not any(c.get("outputs") for c in cells), f"{path.name} has outputs"
