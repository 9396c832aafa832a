import h5py
import numpy as np
import pandas as pd
import pytest

from osil.config import load_config
from osil.data.hdf5 import SchemaError
from osil.stacking.data import dataset as D


@pytest.fixture
def cfg():
    # two 1-stage layouts, 2 demonstrations each in shards of 1: four shards, in one process
    return load_config("stacking_data", "ci", layouts_per_stage=2, demos_per_task=2,
                       demos_per_shard=1, workers=1)


def test_layouts_for_respects_limits(cfg):
    lays = D.layouts_for(cfg)
    assert len(lays["train"]) == 2 and all(lay.num_stages == 1 for lay in lays["train"])
    assert {lay.num_stages for lay in lays["test"]} == {2}
    full = D.task_set()
    assert len(full["train"]) == 140 and len(full["test"]) == 43


@pytest.mark.slow
def test_collected_demonstrations_and_resume(cfg, monkeypatch, tmp_path):
    clean = D.load_dataset(cfg, "train", progress=False)
    assert sorted(clean) == sorted(D.task_name(lay) for lay in D.layouts_for(cfg)["train"])
    for task, demos in clean.items():
        layout = D.layout_of(task)
        assert len(demos) == 2
        for d in demos:
            T = d.num_steps
            assert d.obs["block_rel"].shape == (T + 1, layout.num_blocks, 3)
            assert d.obs["gripper_state"].shape == (T + 1, 2)
            assert d.actions.shape == (T, 4) and d.extras["actions_clean"].shape == (T, 4)
            assert set(d.extras) == {"actions_clean", "stage_ends"}
            assert len(d.extras["stage_ends"]) == layout.num_stages
            assert d.extras["stage_ends"][-1] <= T and d.attrs["success"]
            # the relative observation is the absolute one minus the gripper's
            np.testing.assert_allclose(
                d.obs["block_rel"], d.obs["block_pos"] - d.obs["gripper_pos"][:, None], atol=1e-5)

    # a killed collection resumes: nothing lost, nothing duplicated, same demonstrations
    monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / "second"))
    real = D.collect_shard
    calls = []

    def dying(shard):
        calls.append(shard["seed"])
        if len(calls) == 3:
            raise KeyboardInterrupt("killed")
        return real(shard)

    monkeypatch.setattr(D, "collect_shard", dying)
    with pytest.raises(KeyboardInterrupt):
        D.get_dataset(cfg, "train", progress=False)
    shard_dir = D.dataset_path(cfg, "train").with_name("train.h5.shards")
    assert len(list(shard_dir.glob("shard_*.h5"))) == 2
    redone = []

    def counting(shard):
        redone.append(shard["seed"])
        return real(shard)

    monkeypatch.setattr(D, "collect_shard", counting)
    resumed = D.load_dataset(cfg, "train", progress=False)
    # only the two shards that had not finished ran again (the killed one and the one after)
    assert sorted(redone) == sorted(s["seed"] for s in D.collection_shards(cfg, "train")[2:])
    for task in clean:
        assert len(resumed[task]) == len(clean[task])
        for a, b in zip(clean[task], resumed[task]):
            np.testing.assert_array_equal(a.actions, b.actions)

    # a file of another schema version is refused with the fix
    path = D.dataset_path(cfg, "train")
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 0
    with pytest.raises(SchemaError, match="collect the demonstrations again"):
        D.get_dataset(cfg, "train", progress=False)


def test_summaries_count_episodes():
    df = pd.DataFrame({
        "stages": [1, 1, 1, 2, 2],
        "success": [True, True, False, True, False],
        "outcome": ["success", "success", "manipulation failure", "success", "wrong move"],
    })
    s = D.success_by(df)
    assert s.loc[1, "episodes"] == 3 and s.loc[1, "success"] == pytest.approx(2 / 3)
    assert s.loc[2, "ci_low"] < 0.5 < s.loc[2, "ci_high"]
    b = D.breakdown_by(df)
    assert list(b.columns[:4]) == D.OUTCOME_ORDER
    assert b.loc[1, "manipulation failure"] == pytest.approx(100 / 3)
    assert b.loc[2, "wrong move"] == 50 and b.loc[2, "recoverable failure"] == 0
    np.testing.assert_allclose(b[D.OUTCOME_ORDER].sum(axis=1), 100)


def test_a_change_of_the_collecting_code_moves_datasets_and_policies(monkeypatch):
    """The dataset key holds the version of the code that collects (osil.provenance), and the
    policies' key holds the dataset's key: new collection code recollects and retrains instead
    of reusing old demonstrations (tests/test_provenance.py edits the real source)."""
    from osil import provenance
    from osil.stacking.learning.runs import Run

    dcfg, pcfg = load_config("stacking_data", "ci"), load_config("stacking", "ci")
    before = D.dataset_path(dcfg, "train"), Run.of(pcfg).folder()
    assert D.data_key(dcfg)["code"] == provenance.code_version("stacking_data")
    real = provenance.code_version
    monkeypatch.setattr(D, "code_version",
                        lambda kind: "edited" if kind == "stacking_data" else real(kind))
    after = D.dataset_path(dcfg, "train"), Run.of(pcfg).folder()
    assert after[0] != before[0] and after[1] != before[1]
