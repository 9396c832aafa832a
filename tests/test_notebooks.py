"""Every numbered notebook runs end to end at ``ci`` scale (papermill), writing only to scratch."""

import json
import re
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


def _source(cell) -> str:
    return cell["source"] if isinstance(cell["source"], str) else "".join(cell["source"])


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_every_notebook_refuses_a_parameter_it_does_not_know(path: Path):
    """Each notebook arms the guard before its parameters and checks right after them (where
    papermill's injected cell lands); the guard refuses a misspelled name, naming the real
    ones, and lets the notebook's own parameters through."""
    from osil.notebooks import ParameterGuard, notebook_parameters

    cells = json.loads(path.read_text())["cells"]
    at = next(i for i, c in enumerate(cells) if "parameters" in c["metadata"].get("tags", []))
    assert f'guard = ParameterGuard(globals(), "{path.name}")' in _source(cells[at - 1])
    after = next(c for c in cells[at + 1:] if c["cell_type"] == "code")
    assert _source(after).startswith("guard.check(globals())")
    known = notebook_parameters(path.name)
    assert "scale" in known
    namespace = {"load_config": object()}
    guard = ParameterGuard(namespace, path.name)
    namespace.update({"guard": guard, "_i3": "history", **dict.fromkeys(known)})
    guard.check(namespace)  # its own parameters (and IPython's names) pass
    namespace["scael"] = "ci"
    with pytest.raises(ValueError, match=r"no parameter 'scael' \(did you mean 'scale'\?\)"):
        guard.check(namespace)


@pytest.mark.slow
def test_a_misspelled_papermill_parameter_stops_the_run(tmp_path):
    import papermill

    path = next(p for p in NOTEBOOKS if p.name.startswith("03_"))
    with pytest.raises(papermill.PapermillExecutionError,
                       match="has no parameter 'eval_episode'"):
        papermill.execute_notebook(str(path), str(tmp_path / path.name),
                                   parameters={"scale": "ci", "eval_episode": 3},
                                   cwd=str(path.parent), progress_bar=False,
                                   kernel_name="python3")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_every_notebook_is_stored_as_nbformat_writes_it(path: Path):
    """The layout JupyterLab saves (nbformat's writer): opening and saving a notebook leaves
    git's working tree clean."""
    import nbformat

    text = path.read_text()
    written = nbformat.writes(nbformat.reads(text, as_version=4))
    assert text in (written, written + "\n"), \
        f"{path.name}: store it as nbformat writes it (nbformat.write(nbformat.read(p, 4), p))"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_every_notebook_carries_the_kernel_metadata_jupyterlab_writes(path: Path):
    """JupyterLab writes the running kernel's name and language_info into a notebook when it
    opens one (and saves it): stored that way, opening and closing a notebook changes nothing
    (scripts/jupyterlab_check.py checks it in a browser). Only the Python patch release may
    differ from machine to machine (one line: ``language_info.version``)."""
    from ipykernel.ipkernel import IPythonKernel
    from ipykernel.kernelspec import get_kernel_dict

    meta = json.loads(path.read_text())["metadata"]
    spec = get_kernel_dict()
    assert meta["kernelspec"] == {"display_name": spec["display_name"],
                                  "language": spec["language"], "name": "python3"}, path.name
    info = dict(meta["language_info"])
    want = dict(IPythonKernel.language_info)
    assert info.pop("version").split(".")[:2] == want.pop("version").split(".")[:2], path.name
    assert info == want, path.name


EXECUTED = repo_root() / "notebooks" / "executed"
# an absolute path into a checkout's own folders (/home/me/osil/cache/...), which an executed
# copy would carry to every reader
ABSOLUTE_REPO_PATH = re.compile(r"(?<![\w.])/(?:[\w.-]+/)+(?:cache|figures|policies|notebooks)\b")
# The notebooks whose executed copies ship for readers: the run behind the learned figures.
SHIPPED_EXECUTED = ("03_stacking.ipynb", "04_ensembles_failures.ipynb")


def test_the_executed_copies_are_the_committed_notebooks_run_at_small():
    """``notebooks/executed/`` holds notebooks 03 and 04 (and whatever else ``make figures``
    ran) as the run behind ``figures/`` executed them: the same code cells as the source
    notebooks (papermill's injected parameters apart), every code cell run, no error, at
    ``small``; the first cell of 03's and 04's sources links its copy."""
    import nbformat

    present = sorted(p.name for p in EXECUTED.glob("*.ipynb"))
    assert set(SHIPPED_EXECUTED) <= set(present), present
    for name in present:
        source = nbformat.read(repo_root() / "notebooks" / name, as_version=4)
        run = nbformat.read(EXECUTED / name, as_version=4)
        if name in SHIPPED_EXECUTED:
            assert f"(executed/{name})" in source.cells[0].source, name
        injected = [c for c in run.cells if "injected-parameters" in c.metadata.get("tags", [])]
        assert len(injected) == 1 and 'scale = "small"' in injected[0].source, name
        code = [c for c in run.cells if c.cell_type == "code" and c not in injected]
        assert [c.source for c in code] == \
            [c.source for c in source.cells if c.cell_type == "code"], \
            f"{name}: rerun the notebook (make figures) so its executed copy matches the source"
        for cell in code:
            assert cell.execution_count is not None, (name, cell.source[:60])
            assert not [o for o in cell.outputs if o.output_type == "error"], name
            printed = "".join(o.get("text", "") for o in cell.outputs)
            assert not ABSOLUTE_REPO_PATH.findall(printed), \
                f"{name} prints a path of the machine that ran it: use osil.io.shown_path"
