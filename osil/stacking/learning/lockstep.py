"""The one episode loop of the stacking policies: evaluation, DAgger's recorded rollouts and
watching one episode all run here (:func:`run_lockstep`), each seeing what it needs through its
actor and an :class:`EpisodeObserver`.

* Lockstep: up to ``batch_envs`` environments run at once and the actor gives the actions of
  all of them in ONE call (for a learned policy one network forward); a finished environment
  is refilled with the next episode. Environments are reused per block count (reseeded, so an
  episode is the same as in a fresh environment).
* Time limit: an episode spec carries ``steps_per_stage`` (default the environment's
  ``STEPS_PER_STAGE``): a full episode from stage ``k`` of an ``S``-stage task runs at most
  ``steps_per_stage * (S - k)`` control steps, a one-stage episode ``steps_per_stage``. The
  runner sets it on the environment before each reset, so a pooled environment never keeps
  another episode's limit and the environment's own termination agrees with the runner's.
* Frozen episodes: a spec with ``freeze_steps = K > 0`` ends, as the time-out it would become,
  once the policy has executed the same zero-motion action with the grip open for ``K`` steps
  in a row while no block, the gripper and its fingers moved more than :data:`FREEZE_TOL`
  (:func:`still_steps`). A learned policy's failures mostly end so: it stops, and the
  unchanged observation keeps its greedy action unchanged to the time limit. The row then
  records the end the episode would have had (:func:`frozen_end`: ``outcome`` classified as
  at a time-out, ``steps`` the limit, or for a final failure the task's next failure check)
  and the step it stopped at (``frozen_at``). It is a measured rule, not a proof (the state still
  drifts by float rounding): ``benchmarks/stacking_freeze_stop.py`` compares its outcomes with
  full-length runs. Recorded episodes (DAgger's rollouts, watching) always run to the limit.

The scripted demonstrator's data collection keeps its own loop
(:func:`osil.stacking.world.demonstrator.run_episode`): it reuses one environment and one
generator across a shard's attempts, which fixes the stored datasets' random streams.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Mapping, Sequence

import numpy as np

from osil.stacking.world.layouts import Layout
from osil.stacking.world.outcomes import Outcome
from osil.stacking.world.task import OUTCOME_FAILURE_CHECK_EVERY

SUCCESS = Outcome.SUCCESS.value


class Actor:
    """Acts for environment slots; ``begin`` is called when a slot starts episode ``e``."""

    def begin(self, slot: int, e: int, env, episode: dict) -> None:
        pass

    def act(self, slots: list[int], episodes: list[int], observations: list[dict]) -> np.ndarray:
        return np.zeros((len(slots), 4), np.float32)



# ------------------------------------------------------------------------------ lockstep runner

# Metres (and metres of finger opening) that nothing may move from the start of a frozen
# stretch: settling contacts move a resting block by ~1e-6 m a step (~2e-5 m over 20 steps). A
# policy holding a block closed above its target let it sag 0.9 mm over 60 still steps and then
# released it, a success: such creep restarts the stretch at 0.1 mm, and a closed grip never
# counts (see still_steps).
FREEZE_TOL = 1e-4


def _pose(observation: Mapping) -> np.ndarray:
    """What must stand still for a freeze: every block's position, the gripper's position and
    its finger opening, flat."""
    return np.concatenate([np.ravel(observation["block_pos"]), np.ravel(observation["gripper_pos"]),
                           np.ravel(observation["gripper_state"])[:1]])


def still_steps(still: int, anchor: np.ndarray | None, last: np.ndarray | None,
                action: np.ndarray, observation: Mapping) -> tuple[int, np.ndarray]:
    """One step of the freeze count: ``(still, anchor)`` after executing ``action`` (``last``:
    the action before it) into ``observation``. ``still`` counts the identical zero-motion
    actions with the grip open (``action[3] >= 0``, as the environment reads it) in a row since
    ``anchor`` (the :func:`_pose` where the stretch began); it restarts at 1 with a new anchor
    when the action changes or anything has moved more than :data:`FREEZE_TOL` from the
    anchor, and is 0 after an action that moves or closes the grip (a held block can creep)."""
    if action[:3].any() or action[3] < 0:  # moving, or the grip closed (the env: >= 0 opens)
        return 0, None
    pose = _pose(observation)
    if (anchor is None or last is None or not np.array_equal(action, last)
            or np.abs(pose - anchor).max() > FREEZE_TOL):
        return 1, pose
    return still + 1, anchor


_FINAL_FAILURES = (Outcome.MANIPULATION_FAILURE.value, Outcome.WRONG_MOVE.value)


def frozen_end(outcome: str, frozen_at: int, limit: int) -> int:
    """The step at which an episode frozen at step ``frozen_at`` would have ended, run on: a
    final failure (manipulation failure, wrong move; its blocks at rest) at the task's next
    failure check (every ``OUTCOME_FAILURE_CHECK_EVERY`` steps, ``task.after_step``; the check
    at ``frozen_at`` itself, if any, did not end it), anything else at the time ``limit``."""
    if outcome in _FINAL_FAILURES:
        every = OUTCOME_FAILURE_CHECK_EVERY
        return min(limit, (frozen_at // every + 1) * every)
    return limit


# Second seed word of an episode's expert-mixing generator (DAgger's mixture policy): a stream of
# its own, independent of the environment's placements drawn from the same episode seed.
_MIX_STREAM = 7


class EpisodeObserver:
    """What :func:`run_lockstep` shows an observer; override what you need. ``slot``: the
    environment slot, ``e``: the episode's index in the list run."""

    def begin(self, slot: int, e: int, env) -> None:
        """Episode ``e`` has started in ``env`` (reset, before its first step)."""

    def before_act(self, slots: list[int], envs: list) -> None:
        """The policy is about to act for ``slots`` (their environments before the step)."""

    def after_act(self, actor: Actor, slots: list[int]) -> None:
        """The policy has acted for ``slots`` (its passes' state is the step's)."""

    def end(self, slot: int, e: int, env, row: dict) -> None:
        """Episode ``e`` has ended with ``row`` (``env`` after its last step)."""


def _new_env(layout: str, seed: int, start_stage: int):
    from osil.stacking.world.task import load

    return load(layout, seed=seed, start_stage=start_stage)


def _set_time_limit(env, ep: Mapping) -> None:
    """Give ``env`` the episode's ``steps_per_stage`` (the environment's own default when the
    spec has none) before its reset: the task reads it when the episode starts."""
    from osil.stacking.world.task import STEPS_PER_STAGE

    sps = ep.get("steps_per_stage")
    env.task.steps_per_stage = STEPS_PER_STAGE if sps is None else int(sps)


def _num_blocks(ep: dict) -> int:
    return int(ep["blocks"]) if "blocks" in ep else Layout.parse(ep["layout"]).num_blocks


def run_lockstep(
    actor: Actor,
    episodes: Sequence[dict],
    batch_envs: int = 16,
    record: bool = False,
    labeller=None,
    expert_beta: float = 0.0,
    observer: EpisodeObserver | None = None,
) -> tuple[list[dict], dict]:
    """Run ``episodes`` (dicts: ``layout``, ``seed``, ``start_stage``, ``one_stage``, plus any
    metadata copied to the row) with up to ``batch_envs`` environments stepped together.

    ``record=True`` also returns each episode's visited observations, executed actions and the
    scripted demonstrator's noise-free label of every visited state (for DAgger), under
    ``row["trajectory"]``; ``labeller`` (a ``DemoParams``) tunes that demonstrator
    (default ``LABEL_PARAMS``, the rule the datasets' labels follow). ``expert_beta > 0``
    (DAgger's mixture policy, Ross et al. 2011): at each step of a recorded episode the
    labeller's action is executed instead of the policy's with this probability (drawn from a
    generator seeded by the episode's seed).
    ``observer`` (an :class:`EpisodeObserver`) sees every episode's start, every policy call and
    every episode's end (watching one episode: its attention maps and frames); with one, every
    episode's ``stage_ends`` are tracked.

    Returns (rows in episode order, timing stats: ``policy_s``, ``env_s``, ``steps``, ``calls``).
    """
    from osil.stacking.world.demonstrator import LABEL_PARAMS, ScriptedPolicy

    # Episodes start grouped by block count (rows still come back in episode order), and a
    # finished environment waits for the next episode with as many blocks, whatever its layout
    # (``StackingTask.set_layout``): building one costs ~0.2 s, and an evaluation over 36
    # layouts at 16 lockstep slots builds 112 (557 if each environment served one layout). An
    # environment no episode left can use is closed, not pooled (~500 kept environments held
    # 10-13 GB), so about two block counts' worth are alive at a time.
    pending = sorted(range(len(episodes)), key=lambda e: (_num_blocks(episodes[e]), e))[::-1]
    free_envs: dict[int, list] = {}
    left = Counter(_num_blocks(ep) for ep in episodes)  # episodes not yet started, per count

    def _close(env) -> None:
        close = getattr(env, "close", None)
        if close is not None:
            close()
    slots: dict[int, dict] = {}  # slot -> state
    rows: list[dict | None] = [None] * len(episodes)
    stats = {"policy_s": 0.0, "env_s": 0.0, "steps": 0, "calls": 0}

    def start(slot: int) -> None:
        e = pending.pop()
        ep = episodes[e]
        k = int(ep.get("start_stage", 0))
        n = _num_blocks(ep)
        pool = free_envs.setdefault(n, [])
        left[n] -= 1
        if pool:
            env = pool.pop()
            env.task.set_layout(ep["layout"])
            env.random_state.seed(int(ep["seed"]) % (2**32))
        else:
            env = _new_env(ep["layout"], int(ep["seed"]) % (2**32), k)
        if not left[n]:
            while pool:
                _close(pool.pop())
        env.task.set_start_stage(k)
        _set_time_limit(env, ep)
        ts = env.reset()
        task = env.task
        limit = task.steps_per_stage if ep.get("one_stage") else task.time_limit_steps
        st = {"e": e, "env": env, "ts": ts, "steps": 0, "limit": limit, "start": k,
              "best": task.stages_completed(), "boundaries": [], "frozen_at": None,
              "freeze": 0 if record else int(ep.get("freeze_steps") or 0),
              "still": 0, "last": None, "anchor": None}
        if record:
            st["obs"] = [ts.observation]
            st["actions"] = []
            st["labeller"] = ScriptedPolicy.for_env(
                env, params=LABEL_PARAMS if labeller is None else labeller)
            if expert_beta > 0:
                st["mix_rng"] = np.random.default_rng([int(ep["seed"]) % (2**32), _MIX_STREAM])
        slots[slot] = st
        actor.begin(slot, e, env, ep)
        if observer is not None:
            observer.begin(slot, e, env)

    def finish(slot: int) -> None:
        st = slots.pop(slot)
        ep, env = episodes[st["e"]], st["env"]
        task = env.task
        done = task.stages_completed()
        timed_out = st["steps"] >= st["limit"] or st["frozen_at"] is not None
        if ep.get("one_stage"):
            success = done >= st["start"] + 1
            outcome = SUCCESS if success else task.outcome(timed_out=timed_out).value
            if not success and outcome == SUCCESS:  # cannot happen; keep the classes consistent
                outcome = Outcome.RECOVERABLE.value
        else:
            outcome = task.outcome(timed_out=timed_out).value
            success = outcome == SUCCESS
        row = {k: v for k, v in ep.items() if k not in ("demo", "layout_obj")}
        steps = st["steps"] if st["frozen_at"] is None else frozen_end(outcome, st["frozen_at"],
                                                                       st["limit"])
        row.update(outcome=outcome, success=bool(success), steps=steps,
                   stages_completed=int(done), stage_ends=list(st["boundaries"]))
        if st["freeze"]:
            row["frozen_at"] = st["frozen_at"]
        if record:
            obs = st["obs"]
            labels = [st["labeller"].act(o) for o in obs[:-1]]
            row["trajectory"] = {
                "observations": {k: np.stack([o[k] for o in obs]) for k in obs[0]},
                "actions": np.asarray(st["actions"], np.float32).reshape(-1, 4),
                "labels": np.asarray(labels, np.float32).reshape(-1, 4),
            }
        rows[st["e"]] = row
        if observer is not None:
            observer.end(slot, st["e"], env, row)
        n = _num_blocks(ep)
        if left[n]:
            free_envs.setdefault(n, []).append(env)
        else:
            _close(env)

    for slot in range(min(batch_envs, len(pending))):
        start(slot)
    while slots:
        active = sorted(slots)
        if observer is not None:
            observer.before_act(active, [slots[s]["env"] for s in active])
        tic = time.perf_counter()
        actions = actor.act(active, [slots[s]["e"] for s in active],
                            [slots[s]["ts"].observation for s in active])
        stats["policy_s"] += time.perf_counter() - tic
        if observer is not None:
            observer.after_act(actor, active)
        stats["calls"] += 1
        tic = time.perf_counter()
        for s, a in zip(active, actions):
            st = slots[s]
            a = np.asarray(a, np.float32)
            if record and expert_beta > 0 and st["mix_rng"].random() < expert_beta:
                a = st["labeller"].act(st["ts"].observation)
            st["ts"] = st["env"].step(a)
            st["steps"] += 1
            stats["steps"] += 1
            if st["freeze"]:
                st["still"], st["anchor"] = still_steps(st["still"], st["anchor"], st["last"],
                                                        a, st["ts"].observation)
                st["last"] = a
            if record:
                st["actions"].append(a)
                st["obs"].append(st["ts"].observation)
            task = st["env"].task
            one = episodes[st["e"]].get("one_stage")
            track = one or record or observer is not None
            done = task.stages_completed() if track else st["best"]
            while done > st["best"]:
                st["best"] += 1
                if st["best"] > st["start"]:
                    st["boundaries"].append(st["steps"])
            one_done = one and done >= st["start"] + 1
            # at the limit the environment's own time-out ends it (ts.last()): not a freeze
            if st["freeze"] and st["still"] >= st["freeze"] and not (st["ts"].last() or one_done):
                st["frozen_at"] = st["steps"]
            if (st["ts"].last() or st["steps"] >= st["limit"] or one_done
                    or st["frozen_at"] is not None):
                finish(s)
                if pending:
                    start(s)
        stats["env_s"] += time.perf_counter() - tic
    return rows, stats  # type: ignore[return-value]


