import json

import pandas as pd
import pytest

from osil import reference
from osil.config import SCALES, config_hash, load_config
from osil.figures import Outputs, figures_dir
from osil.io import repo_root
from osil.stats import Rate, wilson_interval


def test_presets_and_overrides():
    for scale in SCALES:
        assert load_config("particle", scale).landmarks
    cfg = load_config("particle", "small", eval_episodes=7, landmarks=[3, 4], seed=None)
    assert cfg.eval_episodes == 7 and cfg.landmarks == (3, 4)
    assert cfg.seed == load_config("particle", "small").seed


def test_bad_scale_field_and_landmarks():
    with pytest.raises(ValueError, match="unknown scale 'huge': choose one of ci, small, paper"):
        load_config("particle", "huge")
    with pytest.raises(ValueError, match="no field 'epochs'; valid fields"):
        load_config("particle", "ci", epochs=3)
    with pytest.raises(ValueError, match="between 2 and 10 landmarks"):
        load_config("particle", "ci", landmarks=[2, 11])
    with pytest.raises(ValueError, match="unknown experiment"):
        load_config("juggling", "ci")


def test_paper_stacking_preset_takes_none_of_smalls_budget_choices():
    """`paper` keeps the paper's recipe (the dataclass defaults) where `small` trades it for
    budget: temporal dropout 0.95, uniformly drawn batches, the last iterate (no weight
    averaging); neither caps the frames per stage (the cap reads stage ends)."""
    from osil.stacking.config import StackingConfig

    paper, small, default = (load_config("stacking", "paper"), load_config("stacking", "small"),
                             StackingConfig())
    for name in ("dropout_p", "ema_decay", "batch_grouping"):
        assert getattr(paper, name) == getattr(default, name) != getattr(small, name), name
    assert paper.max_frames_per_stage == small.max_frames_per_stage == 0


def test_env_switch_shrinks_a_run(monkeypatch):
    monkeypatch.setenv("OSIL_SCALE", "ci")
    assert load_config("particle", "paper") == load_config("particle", "ci")


def test_config_hash_is_stable_and_sensitive():
    a, b = load_config("particle", "ci"), load_config("particle", "ci", seed=1)
    assert config_hash(a) == config_hash(load_config("particle", "ci"))
    assert config_hash(a) != config_hash(b)


def test_wilson_interval():
    lo, hi = wilson_interval(97, 100)
    assert lo < 0.97 < hi and 0 <= lo and hi <= 1
    lo2, hi2 = wilson_interval(3, 100)
    assert (lo2, hi2) == pytest.approx((1 - hi, 1 - lo))
    assert wilson_interval(100, 100)[1] == 1.0 and wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(50, 1000)[1] - wilson_interval(50, 1000)[0] < hi - lo
    assert "n=100" in str(Rate(97, 100))
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


def test_outputs_write_files_and_manifest(tmp_path):
    out = Outputs("99_test.ipynb", "small", {"seed": 3}, {"x": 1}, directory=tmp_path)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1])
    out.save_figure(fig, "fig")
    out.save_table(pd.DataFrame({"a": [1.0]}), "tab", caption="cap")
    names = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert names == ["fig.pdf", "fig.png", "manifest.json", "tab.csv", "tab.md"]
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert sorted(manifest) == ["fig.pdf", "fig.png", "tab.csv", "tab.md"]  # keyed by file
    assert manifest["fig.png"]["notebook"] == "99_test.ipynb"
    assert manifest["fig.pdf"]["files"] == ["fig.png", "fig.pdf"]
    assert manifest["tab.md"]["seeds"] == {"seed": 3}
    assert manifest["tab.csv"]["caption"] == "cap"
    assert {"commit", "date", "scale", "config"} <= set(manifest["fig.png"])


@pytest.mark.parametrize("scale", ["ci", "small"])
def test_every_ci_table_and_figure_says_it_is_a_smoke_run(tmp_path, scale, capsys):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from osil.figures import SMOKE_NOTE

    out = Outputs("99_test.ipynb", scale, {"seed": 3}, directory=tmp_path)
    fig, ax = plt.subplots()
    out.save_figure(fig, "fig", caption="a figure")
    out.save_figure(fig, "fig2")  # saved twice: marked once
    out.save_table(pd.DataFrame({"a": [1.0]}), "tab", caption="cap")
    smoke = scale == "ci"
    marks = [t for t in fig.texts if "SMOKE RUN" in t.get_text()]
    assert len(marks) == (1 if smoke else 0)
    assert (SMOKE_NOTE in (tmp_path / "tab.md").read_text()) == smoke
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert (SMOKE_NOTE in manifest["tab.md"]["caption"]) == smoke
    assert (SMOKE_NOTE in manifest["fig.png"]["caption"]) == smoke
    assert manifest["tab.md"]["caption"].endswith("cap")
    assert (SMOKE_NOTE in capsys.readouterr().out) == smoke  # beside it in the notebook


def test_the_manifest_names_the_policies_behind_each_learned_result(tmp_path):
    from osil.figures import policies_of

    for notebook, policies in (("03_stacking.ipynb", "run1"), ("04_ensembles_failures.ipynb",
                                                              "run1"), ("01_data.ipynb", None)):
        out = Outputs(notebook, "small", {"seed": 0}, directory=tmp_path, policies=policies)
        out.save_table(pd.DataFrame({"a": [1.0]}), notebook[:2])
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["03.md"]["policies"] == "run1" and "policies" not in manifest["01.md"]
    assert policies_of(manifest) == {"run1": ["03.csv", "03.md", "04.csv", "04.md"]}
    Outputs("04_ensembles_failures.ipynb", "small", {"seed": 0}, directory=tmp_path,
            policies="run2").save_table(pd.DataFrame({"a": [1.0]}), "04")
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert policies_of(manifest) == {"run1": ["03.csv", "03.md"], "run2": ["04.csv", "04.md"]}
    manifest["03.md"].pop("policies")
    assert policies_of(manifest)["(none named)"] == ["03.md"]


def test_a_table_and_a_figure_of_one_name_keep_both_entries(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Outputs("99_test.ipynb", "small", {"seed": 0}, directory=tmp_path)
    out.save_table(pd.DataFrame({"a": [1.0]}), "same", caption="the table")
    fig, ax = plt.subplots()
    out.save_figure(fig, "same", caption="the figure")
    plt.close(fig)
    text = (tmp_path / "manifest.json").read_text()
    manifest = json.loads(text)
    assert sorted(manifest) == ["same.csv", "same.md", "same.pdf", "same.png"]
    for name in ("same.csv", "same.md"):
        assert manifest[name]["kind"] == "table" and manifest[name]["caption"] == "the table"
        assert manifest[name]["files"] == ["same.csv", "same.md"]
    for name in ("same.png", "same.pdf"):
        assert manifest[name]["kind"] == "figure" and manifest[name]["caption"] == "the figure"
    assert text == json.dumps(dict(sorted(manifest.items())), indent=2) + "\n"  # the style


def test_a_family_member_a_run_no_longer_writes_is_retired(tmp_path):
    """One video per outcome class found: a class the new run did not find loses its old file
    and manifest entry; what the run wrote, other prefixes and other notebooks' files stay."""
    t = pd.DataFrame({"a": [1.0]})
    first = Outputs("04_x.ipynb", "small", {"seed": 0}, directory=tmp_path, policies="old")
    for name in ("video_a", "video_b", "table"):
        first.save_table(t, name)
    Outputs("03_x.ipynb", "small", {"seed": 0}, directory=tmp_path).save_table(t, "video_c")
    second = Outputs("04_x.ipynb", "small", {"seed": 0}, directory=tmp_path, policies="new")
    second.save_table(t, "video_a")
    assert second.retire_unwritten("video_") == ["video_b.csv", "video_b.md"]
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert sorted(manifest) == ["table.csv", "table.md", "video_a.csv", "video_a.md",
                                "video_c.csv", "video_c.md"]
    assert manifest["video_a.md"]["policies"] == "new"
    assert not (tmp_path / "video_b.md").exists() and (tmp_path / "video_c.md").exists()
    assert second.retire_unwritten("video_") == []


def test_committed_manifest_lists_exactly_the_committed_files():
    """Every committed figure and table has its provenance entry, and every entry its file."""
    figures = repo_root() / "figures"
    manifest = json.loads((figures / "manifest.json").read_text())
    for name, entry in manifest.items():
        assert name in entry["files"], name
        for f in entry["files"]:
            assert (figures / f).exists(), f
    files = {p.name for p in figures.iterdir() if p.is_file() and not p.name.startswith(".")}
    assert files - {"manifest.json"} == set(manifest)


def test_every_committed_learned_result_comes_from_the_shipped_policies():
    """No two learned figures or tables in ``figures/`` come from different policies: every
    file of notebooks 03 and 04 names the one set of policies shipped for ``small``."""
    from osil.figures import policies_of
    from osil.stacking.learning import shipped

    manifest = json.loads((repo_root() / "figures" / "manifest.json").read_text())
    card = shipped.card("small")
    assert card is not None and card.get("run"), "policies/stacking/small ships no card run"
    behind = policies_of(manifest)
    assert list(behind) == [card["run"]], {k: v[:3] for k, v in behind.items()}


def test_ci_scale_never_writes_figures(monkeypatch):
    monkeypatch.delenv("OSIL_FIGURES_DIR")
    assert figures_dir("ci") != repo_root() / "figures"
    assert figures_dir("small") == repo_root() / "figures"


def test_relative_cache_and_figures_dirs_are_taken_from_the_repository_root(tmp_path,
                                                                          monkeypatch):
    """A notebook's kernel runs in ``notebooks/``: a relative OSIL_CACHE_DIR or OSIL_FIGURES_DIR
    still names the folder under the repository root, wherever the process runs."""
    from osil.io import cache_dir

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("OSIL_FIGURES_DIR", "scratch/figures-try")
    assert figures_dir("small") == repo_root() / "scratch" / "figures-try"
    monkeypatch.setenv("OSIL_FIGURES_DIR", str(tmp_path / "abs"))
    assert figures_dir("ci") == tmp_path / "abs"
    monkeypatch.setenv("OSIL_CACHE_DIR", "scratch/cache-try")
    try:
        assert cache_dir() == repo_root() / "scratch" / "cache-try"
    finally:
        (repo_root() / "scratch" / "cache-try").rmdir()
    assert not (tmp_path / "scratch").exists()


def test_printed_paths_inside_the_checkout_are_relative_to_it(tmp_path, monkeypatch):
    """What a run prints (and a committed executed notebook keeps) names folders of the
    checkout as ``cache/...``, the same on every machine; other paths stay as they are."""
    from osil.io import shown_path

    monkeypatch.chdir(tmp_path)
    assert shown_path(repo_root() / "cache" / "stacking" / "x.log") == "cache/stacking/x.log"
    assert shown_path(tmp_path / "elsewhere") == str(tmp_path / "elsewhere")
    link = repo_root() / "scratch" / "shown-path-link"  # a symlinked folder keeps its name
    link.parent.mkdir(exist_ok=True)
    link.symlink_to(tmp_path)
    try:
        assert shown_path(link / "f") == "scratch/shown-path-link/f"
    finally:
        link.unlink()


def test_reference_tables_cover_the_paper():
    assert set(reference.TABLES) == set(range(1, 12))
    assert list(reference.table(2).index) == list(range(2, 11))
    assert len(reference.table(6)) == 24
    with pytest.raises(ValueError, match="Tables 1-11"):
        reference.table(12)


def test_the_recorded_commit_is_dirty_for_code_changes_not_for_figures(tmp_path, monkeypatch):
    """A rerun over uncommitted figures (their manifest is tracked), over the executed copy
    papermill is writing and over shipped policies still records a clean commit; an edited
    source does not."""
    import subprocess

    from osil import figures as F

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "manifest.json").write_text("{}")
    (tmp_path / "notebooks" / "executed").mkdir(parents=True)
    (tmp_path / "notebooks" / "executed" / "03.ipynb").write_text("{}")
    (tmp_path / "policies" / "stacking").mkdir(parents=True)
    (tmp_path / "policies" / "stacking" / "card.json").write_text("{}")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    monkeypatch.setattr(F, "repo_root", lambda: tmp_path)
    (tmp_path / "figures" / "manifest.json").write_text('{"a": 1}')
    (tmp_path / "notebooks" / "executed" / "03.ipynb").write_text('{"cells": []}')
    (tmp_path / "policies" / "stacking" / "card.json").write_text('{"run": "r"}')
    assert not F.git_commit().endswith("-dirty")
    (tmp_path / "code.py").write_text("x = 2\n")
    assert F.git_commit().endswith("-dirty")


def test_a_figure_drawn_again_writes_the_same_bytes(tmp_path, monkeypatch):
    """The PDF carries no creation date: the same figure saved a second later is byte for byte
    the file it was, so a cached rerun leaves the committed figures unchanged."""
    import time

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Outputs("99_test.ipynb", "small", {"seed": 0}, directory=tmp_path)
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    out.save_figure(fig, "fig")
    first = {ext: (tmp_path / f"fig.{ext}").read_bytes() for ext in ("png", "pdf")}
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)  # matplotlib's fixed date, if set
    time.sleep(1.1)  # the PDF's date has a resolution of a second
    out.save_figure(fig, "fig")
    plt.close(fig)
    for ext, data in first.items():
        assert (tmp_path / f"fig.{ext}").read_bytes() == data, ext
