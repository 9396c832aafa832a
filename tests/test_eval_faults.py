"""A block-stacking evaluation killed with SIGKILL leaves nothing half-written: the rerun
evaluates again and gives exactly the numbers of an uninterrupted evaluation."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from osil.config import load_config, seed_for
from osil.stacking import evaluation as EV
from osil.stacking import experiment as X

# Evaluates the Demo policy of the ci config into the cache; "started" is printed once the
# data is loaded, just before the episodes run.
_SCRIPT = """
import sys
from osil.config import load_config
from osil.stacking import experiment as X
cfg = load_config("stacking", "ci", eval_episodes_per_task=6)
data = X.load_data(cfg, progress=False)
print("started", flush=True)
X.evaluate_demo(cfg, data, progress=False)
print("done", flush=True)
"""


@pytest.mark.slow
def test_an_evaluation_killed_midway_reruns_to_the_same_numbers(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    env = {**os.environ, "OSIL_CACHE_DIR": str(cache), "MUJOCO_GL": "egl"}
    cmd = [sys.executable, "-c", _SCRIPT]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        time.sleep(1.0)  # inside the episodes (they take several seconds)
        assert proc.poll() is None, "the evaluation ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    monkeypatch.setenv("OSIL_CACHE_DIR", str(cache))
    cfg = load_config("stacking", "ci", eval_episodes_per_task=6)
    run = X.run_dir(cfg)
    assert not list(run.glob("eval_*.pkl")), "a killed evaluation left a result"
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0 and "done" in rerun.stdout, rerun.stderr
    assert not list(run.glob(".*.tmp")), "a temporary file was left behind"

    monkeypatch.setenv("OSIL_CACHE_DIR", str(cache))
    data = X.load_data(cfg, progress=False)
    cached = X.evaluate_demo(cfg, data, progress=False)  # read back from the rerun's file
    fresh = EV.evaluate(EV.ScriptedSpec(data.data_config.noise_std), data.heldout, 6,
                        seed_for(cfg.seed, "evaluation"), data.split_of, batch_envs=5)
    cols = ["task", "episode", "seed", "outcome", "success", "steps", "stages_completed"]
    outcomes = set(cached["outcome"])
    assert len(cached) == 6 * len(data.heldout)
    pd.testing.assert_frame_equal(cached[cols].reset_index(drop=True),
                                  fresh[cols].reset_index(drop=True))
    assert outcomes  # the comparison covered real episodes
