"""The frozen-episode stop (``freeze_stop_steps``, osil.stacking.learning.lockstep): an episode
whose policy stands still ends as the time-out it would become; one that moves again in time,
or is recorded, runs on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from osil.config import load_config
from osil.stacking.data.dataset import task_name
from osil.stacking.learning import evaluation as EV
from osil.stacking.learning import lockstep, runs
from osil.stacking.world.layouts import Layout


def _episodes(layout: str, n: int = 1, **kw) -> list[dict]:
    return EV.make_episodes({task_name(Layout.parse(layout)): [None]}, n, seed=0, **kw)


def _obs(blocks=((0.0, 0.0, 0.42),), gripper=(0.0, 0.0, 0.6), opening=0.08) -> dict:
    return {"block_pos": np.asarray(blocks, float), "gripper_pos": np.asarray(gripper, float),
            "gripper_state": np.asarray([opening, 1.0])}


def test_the_count_restarts_on_motion_a_closed_grip_another_action_and_anything_moving():
    still, anchor, last = 0, None, None
    hold = np.array([0, 0, 0, 1], np.float32)
    for k in range(1, 6):  # the same zero-motion open-grip action, nothing moving: counts up
        still, anchor = lockstep.still_steps(still, anchor, last, hold, _obs())
        last = hold
        assert still == k
    # drift below the tolerance keeps counting; a block moving past it restarts the stretch
    still, anchor = lockstep.still_steps(still, anchor, last, hold,
                                         _obs(blocks=((0.0, 0.0, 0.42005),)))
    assert still == 6
    still, anchor = lockstep.still_steps(still, anchor, last, hold,
                                         _obs(blocks=((0.0, 0.0002, 0.42),)))
    assert still == 1 and anchor[1] == pytest.approx(0.0002)
    # so do the gripper and the fingers
    s, _ = lockstep.still_steps(3, anchor, last, hold, _obs(blocks=((0.0, 0.0002, 0.42),),
                                                             opening=0.0798))
    assert s == 1
    s, _ = lockstep.still_steps(3, anchor, last, hold, _obs(blocks=((0.0, 0.0002, 0.42),),
                                                             gripper=(0.0, 0.0002, 0.6)))
    assert s == 1
    assert lockstep.still_steps(3, anchor, last, hold,
                                _obs(blocks=((0.0, 0.0002, 0.42),)))[0] == 4  # nothing moved
    # another open-grip zero-motion action starts a new stretch, the state unchanged
    half = np.array([0, 0, 0, 0.5], np.float32)
    assert lockstep.still_steps(still, anchor, hold, half,
                                _obs(blocks=((0.0, 0.0002, 0.42),)))[0] == 1
    # a closed grip never counts (a held block can creep), nor does motion
    close = np.array([0, 0, 0, -1], np.float32)
    assert lockstep.still_steps(still, anchor, close, close, _obs()) == (0, None)
    move = np.array([0.1, 0, 0, 1], np.float32)
    assert lockstep.still_steps(still, anchor, hold, move, _obs()) == (0, None)


def test_a_still_policy_ends_frozen_as_the_time_out_it_would_become():
    """A do-nothing policy: with the stop, the same rows (outcome, success, stages, steps = the
    limit) as run to the limit, from far fewer steps; the row says where it stopped."""
    limit = 60
    full = _episodes("ab", 2, steps_per_stage=limit) + _episodes("abc", 1, steps_per_stage=limit)
    stop = _episodes("ab", 2, steps_per_stage=limit, freeze_steps=20) + _episodes(
        "abc", 1, steps_per_stage=limit, freeze_steps=20)
    rows0, st0 = lockstep.run_lockstep(EV.ZeroSpec().actor(full), full, batch_envs=2)
    rows1, st1 = lockstep.run_lockstep(EV.ZeroSpec().actor(stop), stop, batch_envs=2)
    for a, b in zip(rows0, rows1):
        for k in ("outcome", "success", "stages_completed", "steps"):
            assert a[k] == b[k], k
        assert "frozen_at" not in a
        assert 20 <= b["frozen_at"] < b["steps"]
    assert [r["steps"] for r in rows1] == [limit, limit, 2 * limit]
    assert st1["steps"] == sum(r["frozen_at"] for r in rows1) < st0["steps"] / 2


def test_a_frozen_final_failure_ends_at_the_tasks_next_failure_check():
    """Run on, a frozen manipulation failure or wrong move would have ended at the task's next
    failure check (its blocks at rest), anything else at the limit."""
    from osil.stacking.world.outcomes import Outcome
    from osil.stacking.world.task import OUTCOME_FAILURE_CHECK_EVERY as every

    for fail in (Outcome.MANIPULATION_FAILURE.value, Outcome.WRONG_MOVE.value):
        assert lockstep.frozen_end(fail, 63, 180) == 2 * every
        assert lockstep.frozen_end(fail, 2 * every, 180) == 3 * every  # its check did not end it
        assert lockstep.frozen_end(fail, 170, 180) == 180
    assert lockstep.frozen_end(Outcome.RECOVERABLE.value, 63, 180) == 180


def test_the_stop_needs_the_tasks_success_check_inside_its_stretch():
    from osil.stacking.config import MIN_FREEZE_STOP_STEPS
    from osil.stacking.world.task import OUTCOME_CHECK_EVERY

    assert MIN_FREEZE_STOP_STEPS == OUTCOME_CHECK_EVERY
    for k in (1, OUTCOME_CHECK_EVERY - 1):
        with pytest.raises(ValueError, match="freeze_steps must be 0"):
            _episodes("ab", 1, freeze_steps=k)
        with pytest.raises(ValueError, match="freeze_stop_steps must be 0"):
            load_config("stacking", "small", freeze_stop_steps=k)
    assert _episodes("ab", 1, freeze_steps=OUTCOME_CHECK_EVERY)[0]["freeze_steps"] == 5


class _StillOrStack(lockstep.Actor):
    """Even episodes stand still; odd ones act as the noise-free scripted demonstrator."""

    def __init__(self):
        self.e, self.demo = {}, {}

    def begin(self, slot, e, env, episode):
        from osil.stacking.world.demonstrator import ScriptedPolicy

        self.e[slot], self.demo[slot] = e, ScriptedPolicy.for_env(env)

    def act(self, slots, episodes, observations):
        return np.asarray([[0, 0, 0, 1] if self.e[s] % 2 == 0 else self.demo[s](o)
                           for s, o in zip(slots, observations)], np.float32)


def test_a_reused_environment_keeps_no_freeze_of_the_episode_before():
    """One environment runs a frozen episode, then a moving one, then a frozen one: the moving
    one is the same as without the stop."""
    stop = _episodes("ab", 3, steps_per_stage=90, freeze_steps=20)
    full = _episodes("ab", 3, steps_per_stage=90)
    rows1, _ = lockstep.run_lockstep(_StillOrStack(), stop, batch_envs=1)
    rows0, _ = lockstep.run_lockstep(_StillOrStack(), full, batch_envs=1)
    assert rows1[0]["frozen_at"] is not None and rows1[2]["frozen_at"] is not None
    assert rows1[1]["frozen_at"] is None and rows1[1]["success"]
    for k in ("outcome", "success", "stages_completed", "steps"):
        assert [r[k] for r in rows1] == [r[k] for r in rows0], k


class _PauseThenStack(lockstep.Actor):
    """Stands still (zero motion, open) for ``pause`` steps, then acts as the noise-free
    scripted demonstrator: a policy that hesitates and goes on."""

    def __init__(self, pause: int):
        self.pause, self.t, self.demo = pause, {}, {}

    def begin(self, slot, e, env, episode):
        from osil.stacking.world.demonstrator import ScriptedPolicy

        self.t[slot], self.demo[slot] = 0, ScriptedPolicy.for_env(env)

    def act(self, slots, episodes, observations):
        out = []
        for s, o in zip(slots, observations):
            self.t[s] += 1
            out.append([0, 0, 0, 1] if self.t[s] <= self.pause else self.demo[s](o))
        return np.asarray(out, np.float32)


def test_a_pause_shorter_than_the_stop_goes_on_and_a_longer_one_is_cut():
    eps = {k: _episodes("ab", 1, steps_per_stage=90, freeze_steps=k) for k in (0, 10, 20)}
    rows = {k: lockstep.run_lockstep(_PauseThenStack(15), e, batch_envs=1)[0][0]
            for k, e in eps.items()}
    assert rows[0]["success"] and rows[20]["success"]
    assert rows[20]["steps"] == rows[0]["steps"] and rows[20]["frozen_at"] is None
    assert not rows[10]["success"] and 10 <= rows[10]["frozen_at"] <= 15
    assert rows[10]["steps"] == 90  # recorded as the time-out


def test_recorded_episodes_run_to_the_limit():
    """DAgger's rollouts keep every visited state: the stop never cuts a recorded episode."""
    eps = _episodes("ab", 1, steps_per_stage=30, freeze_steps=5)
    (row,), st = lockstep.run_lockstep(EV.ZeroSpec().actor(eps), eps, batch_envs=1, record=True)
    assert row["steps"] == st["steps"] == 30 and len(row["trajectory"]["actions"]) == 30
    assert "frozen_at" not in row
    # a stretch that reaches the stop at the limit itself is a plain time-out, not a freeze
    eps = _episodes("ab", 1, steps_per_stage=20, freeze_steps=20)
    (row,), _ = lockstep.run_lockstep(EV.ZeroSpec().actor(eps), eps, batch_envs=1)
    assert row["steps"] == 20 and row["frozen_at"] is None
    with pytest.raises(ValueError, match="freeze_steps must be >= 0"):
        _episodes("ab", 1, freeze_steps=-1)


def test_the_stop_is_in_the_run_key_and_on_at_small():
    cfg = load_config("stacking", "small")
    assert cfg.freeze_stop_steps == 20 and load_config("stacking", "paper").freeze_stop_steps == 0
    assert runs.run_key(cfg) != runs.run_key(dataclasses.replace(cfg, freeze_stop_steps=0))
    with pytest.raises(ValueError, match="freeze_stop_steps"):
        load_config("stacking", "small", freeze_stop_steps=-1)
