"""A block-stacking evaluation killed with SIGKILL resumes where it stopped: the parts it
finished are kept, only the rest run again, and the result is exactly an uninterrupted
evaluation's."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from osil.config import load_config, seed_for
from osil.stacking.data import splits
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning import experiment
from osil.stacking.learning.runs import Run

# Evaluates the Demo policy of the ci config into the cache in parts of 4 episodes, counting
# the episodes it runs; "started" is printed once the data is loaded.
_SCRIPT = """
from osil.config import load_config
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning import experiment

EV.PART_EPISODES = 4
ran = []
real = EV.run_episodes
EV.run_episodes = lambda spec, eps, **kw: ran.extend(eps) or real(spec, eps, **kw)
cfg = load_config("stacking", "ci", eval_episodes_per_task=6)
data = experiment.load_data(cfg, progress=False)
print("started", flush=True)
experiment.evaluate_scripted(cfg, data, progress=False)
print("ran", len(ran), flush=True)
"""


@pytest.mark.slow
def test_an_evaluation_killed_midway_resumes_to_the_same_numbers(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    env = {**os.environ, "OSIL_CACHE_DIR": str(cache), "MUJOCO_GL": "egl"}
    cmd = [sys.executable, "-c", _SCRIPT]
    monkeypatch.setenv("OSIL_CACHE_DIR", str(cache))
    cfg = load_config("stacking", "ci", eval_episodes_per_task=6)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        run = Run.of(cfg).folder()
        deadline = time.monotonic() + 120
        while not list(run.glob("*.parts/part_*.pkl")) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the evaluation ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not list(run.glob("eval_*.pkl")), "a killed evaluation left a result"
    kept = len(list(run.glob("*.parts/part_*.pkl")))
    total = 6 * (len(splits.task_layouts(cfg)["train"]) + len(splits.task_layouts(cfg)["test"]))
    assert 1 <= kept < -(-total // 4), kept
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    assert f"ran {total - 4 * kept}" in rerun.stdout  # only the parts not yet done
    assert not list(run.glob("*.parts")) and not list(run.glob(".*.tmp"))

    data = experiment.load_data(cfg, progress=False)
    # read back from the rerun's file
    cached = experiment.evaluate_scripted(cfg, data, progress=False)
    fresh = EV.evaluate(EV.ScriptedSpec(data.data_config.noise_std), data.heldout, 6,
                        seed_for(cfg.seed, "evaluation"), data.split_of, batch_envs=5,
                        steps_per_stage=cfg.eval_steps_per_stage)
    cols = ["task", "episode", "seed", "outcome", "success", "steps", "stages_completed"]
    assert len(cached) == total
    pd.testing.assert_frame_equal(cached[cols].reset_index(drop=True),
                                  fresh[cols].reset_index(drop=True))
