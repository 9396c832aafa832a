"""osil.stacking.learning.run_state: a run's cache folder packed into the repository and
restored on another machine, byte for byte, or refused with a reason."""

from __future__ import annotations

import gzip
import json
import os

import pytest

from osil import cli
from osil.config import load_config
from osil.io import CorruptFileError, save_pickle
from osil.stacking.learning import run_state
from osil.stacking.learning.runs import Run


@pytest.fixture
def machine(tmp_path, monkeypatch):
    """A cache on 'this machine' (OSIL_CACHE_DIR), a run folder with the kinds of files a run
    writes, and a repository folder for the packs."""
    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "cache_here"))
    cfg = load_config("stacking", "ci")
    run = Run.of(cfg)
    d = run.folder()
    save_pickle(d / "eval_bc_0123.pkl", {"rows": list(range(100))})
    (d / "full_discrete_round0.pt").write_bytes(os.urandom(50_000))  # incompressible
    parts = d / "eval_dagger_4567.pkl.parts"
    parts.mkdir()
    save_pickle(parts / "part_00000.pkl", [1, 2, 3])
    (d / "train_0.log").write_text("iteration 100 loss 1.0\n" * 200)
    (d / ".full_discrete_round1.pt.abc.tmp").write_bytes(b"half a write")  # in progress
    return cfg, run, tmp_path / "repo_runs"


def _files(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_packed_run_unpacks_byte_for_byte_on_another_machine(machine, tmp_path, monkeypatch):
    cfg, run, root = machine
    here = _files(run.dir)
    dest = run_state.pack(cfg, root, verbose=False)
    assert dest == root / "stacking" / run.dir.name
    state = json.loads((dest / "state.json").read_text())
    assert state["run"] == run.dir.name and state["run_key"] == json.loads(json.dumps(run.key))
    packed = {e["path"] for e in state["files"]}
    assert ".full_discrete_round1.pt.abc.tmp" not in packed  # a write in progress stays behind
    assert packed == set(here) - {".full_discrete_round1.pt.abc.tmp"}

    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "cache_there"))  # the other machine
    there = Run.of(cfg)
    assert there.dir != run.dir and there.dir.name == run.dir.name
    written = run_state.unpack(cfg, root, verbose=False)
    assert sorted(written) == sorted(packed)
    got = _files(there.dir)
    assert got == {k: v for k, v in here.items() if k in packed}
    assert run_state.unpack(cfg, root, verbose=False) == []  # everything already there
    s = run_state.show(cfg, root)
    assert s["only_pack"] == s["only_cache"] == s["different"] == [] and len(s["same"]) == 4


def test_packing_again_follows_the_run(machine):
    cfg, run, root = machine
    dest = run_state.pack(cfg, root, verbose=False)
    log_gz = dest / "files" / "train_0.log.gz"
    pt_gz = dest / "files" / "full_discrete_round0.pt.gz"
    first = pt_gz.stat().st_mtime_ns
    # the run goes on: its evaluation finishes (the parts go), the log grows
    import shutil
    shutil.rmtree(run.dir / "eval_dagger_4567.pkl.parts")
    save_pickle(run.dir / "eval_dagger_4567.pkl", {"done": True})
    with open(run.dir / "train_0.log", "a") as f:
        f.write("iteration 200 loss 0.9\n")
    run_state.pack(cfg, root, verbose=False)
    state = json.loads((dest / "state.json").read_text())
    assert {e["path"] for e in state["files"]} == {
        "eval_bc_0123.pkl", "eval_dagger_4567.pkl", "full_discrete_round0.pt", "train_0.log"}
    assert not (dest / "files" / "eval_dagger_4567.pkl.parts").exists()
    assert gzip.decompress(log_gz.read_bytes()) == (run.dir / "train_0.log").read_bytes()
    assert pt_gz.stat().st_mtime_ns == first  # unchanged files are not compressed again


def test_a_pack_of_another_run_is_refused_with_the_fields_that_differ(machine, tmp_path,
                                                                      monkeypatch):
    cfg, run, root = machine
    dest = run_state.pack(cfg, root, verbose=False)
    other = load_config("stacking", "ci", bc_iterations=cfg.bc_iterations + 1)
    assert Run.of(other).dir.name != run.dir.name
    with pytest.raises(FileNotFoundError, match="no packed state of run"):
        run_state.unpack(other, root, verbose=False)
    # a pack copied under the other run's name (or edited) still names its own key
    import shutil
    shutil.copytree(dest, run_state.pack_dir(Run.of(other), root))
    with pytest.raises(ValueError, match="bc_iterations"):
        run_state.unpack(other, root, verbose=False)


def test_a_damaged_pack_or_a_cache_that_went_on_is_refused_and_nothing_is_lost(
        machine, tmp_path, monkeypatch):
    cfg, run, root = machine
    dest = run_state.pack(cfg, root, verbose=False)
    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "cache_there"))
    there = Run.of(cfg).folder()
    # a checkpoint that went on past the pack is not overwritten
    (there / "full_discrete_round0.pt").write_bytes(b"trained further")
    with pytest.raises(ValueError, match="holds other bytes"):
        run_state.unpack(cfg, root, verbose=False)
    assert (there / "full_discrete_round0.pt").read_bytes() == b"trained further"
    (there / "full_discrete_round0.pt").unlink()
    # a packed file altered in git (valid gzip, other bytes) fails its sha256
    gz = dest / "files" / "eval_bc_0123.pkl.gz"
    gz.write_bytes(gzip.compress(b"something else", mtime=0))
    with pytest.raises(CorruptFileError, match="sha256"):
        run_state.unpack(cfg, root, verbose=False)
    assert not (there / "eval_bc_0123.pkl").exists()  # no partial or wrong file left
    assert not [p for p in there.rglob("*") if p.name.endswith(".tmp")]
    # a truncated one is not a readable gzip file
    gz.write_bytes(gzip.compress(b"x" * 1000, mtime=0)[:20])
    with pytest.raises(CorruptFileError, match="gzip"):
        run_state.unpack(cfg, root, verbose=False)
    (dest / "state.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable run state"):
        run_state.unpack(cfg, root, verbose=False)


def test_the_command_line(machine, capsys, tmp_path):
    cfg, run, root = machine
    assert cli.main(["run-state", "pack", "--scale", "ci", "--root", str(root)]) == 0
    assert "packed run " + run.dir.name in capsys.readouterr().out
    assert cli.main(["run-state", "show", "--scale", "ci", "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "only cache: 0" in out and "different: 0" in out
    # the settings name the run: another one has no pack
    assert cli.main(["run-state", "unpack", "--scale", "ci", "--root", str(root),
                     "--set", "bc_iterations=7"]) == 2
    assert "no packed state" in capsys.readouterr().err
    assert cli.main(["run-state", "pack", "--scale", "ci", "--set", "nofield=1"]) == 2
    assert "no field 'nofield'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["run-state", "pack", "--scale", "ci", "--set", "bc_iterations"])
    assert "FIELD=VALUE" in capsys.readouterr().err
    assert cli.main([]) == 0 and "run-state" in capsys.readouterr().out


def test_an_empty_run_has_nothing_to_pack(tmp_path, monkeypatch):
    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "empty"))
    with pytest.raises(FileNotFoundError, match="nothing to pack"):
        run_state.pack(load_config("stacking", "ci"), tmp_path / "runs", verbose=False)
