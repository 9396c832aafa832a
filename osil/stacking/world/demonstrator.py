"""Scripted stacking demonstrator: a state machine over the *current state only*.

:class:`ScriptedPolicy` keeps no memory between calls: every action is a function of the
observation (``block_pos``, ``block_quat``, ``gripper_pos``, ``gripper_state``), so it can
label any state a learned policy reaches (DAgger).  Each call:

1. finds the first stage of ``layout.stages`` not yet done (``outcomes.stages_completed``
   on positions/orientations; speeds are ignored so that a block just released on its
   target counts as placed and the policy moves on);
2. works out the phase of that stage from the geometry -- which block is held (finger gap
   against the block width, block between the pads), where the gripper is -- and
   returns the action of that phase:

   * **approach**: fingers open; rise to the travel height (fingertips above every block
     top plus ``clearance``) before moving sideways, move above the source block, descend
     to grasp height once aligned; a gripper already within ``recenter_tol`` of the grasp
     point (open fingers) slides over it in place instead (**recenter**);
   * **grasp**: aligned at grasp height -> close; keep closing while the block is between
     the pads and the fingers have not reached it;
   * **carry**: holding the source block: rise until its bottom clears every other block,
     move it above the target, descend;
   * **release**: block just above the target top, aligned within a tolerance that grows
     with the tower height (``place_tol + place_tol_per_level * level``) -> open;
   * **retreat**: fingers still around a block that is not to be held -> open in place,
     then the next stage's approach starts by rising.

Collection noise is scaled down (``contact_noise_scale``) in the phases where the fingers
are at a block (``CONTACT_PHASES``).

Motion uses a proportional law on the observed position error: the mocap target integrates
the actions (``task.py``), so the law is integral control of the gripper position and the
arm does not sag under a carried block.  ``noise_std`` adds Gaussian noise to the actions
(section 3.3) from an explicit ``numpy.random.Generator``.

:func:`run_episode` rolls a policy out in an environment from ``task.load`` and returns the
observations, actions, stage boundaries and the outcome.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from osil.stacking.world import outcomes
from osil.stacking.world.layouts import Layout
from osil.stacking.world.task import MAX_DELTA, grasped_block

# Collection noise (section 3.3): std of Gaussian noise on the actions in [-1, 1] (0.1 is
# 3 mm of mocap motion per step).  Measured (benchmarks/stacking_env.py --success 25):
# 25/25 successes at every stage count 1..8 with 0.1, like without noise; at 0.2 the
# episodes get ~2x longer and some 5-stage ones time out.
DEFAULT_NOISE_STD = 0.1

# Phases in which the fingers touch or nearly touch a block: the collection noise is
# scaled by DemoParams.contact_noise_scale there.  With full noise, a 2-3 sigma sideways
# step while the fingers open around a just-placed block pushes it off its tower.
CONTACT_PHASES = frozenset({"close", "closing", "release", "open", "settle_place", "drop_wrong"})

# Finger pad tips are this far below the grip site (pads span +5.85 .. -1.85 cm around it).
FINGERTIP_BELOW_SITE = 0.0185


@dataclasses.dataclass(frozen=True)
class DemoParams:
    """Tuning of the scripted demonstrator (metres unless stated)."""

    gain: float = 0.6  # fraction of the position error commanded per control step
    clearance: float = 0.03  # vertical margin above block tops while travelling
    align_tol: float = 0.01  # xy error below which the gripper may descend
    recenter_tol: float = 0.0  # > 0: open fingers this close (xy) to the grasp point, below
    # the travel height, slide over it in place instead of rising (0: off, LABEL_PARAMS)
    funnel_slope: float = 0.0  # > 0: approach inside a cone around the grasp point instead of
    # the rise / approach / descend thresholds: the height allowed above the grasp point is
    # funnel_slope x (xy error - align_tol), capped at the travel height, and sideways motion
    # fades in as the gripper reaches that height, so the label is a continuous function of the
    # state (0: off, LABEL_PARAMS)
    funnel_fade: float = 0.02  # below the allowed height by this much: no sideways motion
    track_goal: bool = False  # True: while closing on the source block or releasing it on the
    # target, keep moving towards the grasp / place point instead of standing still, so the
    # motion label does not jump to zero where the grip label flips (False: LABEL_PARAMS)
    grasp_tol_xy: float = 0.005  # xy error to start closing
    grasp_tol_z: float = 0.006  # z error to start closing
    grasp_z_offset: float = 0.008  # grip site above the block centre at grasp (tips clear)
    open_margin: float = 0.02  # opening beyond the block width needed before descending
    place_tol: float = 0.004  # xy alignment to release at level 1 ...
    place_tol_per_level: float = 0.0008  # ... plus this per level of the target
    release_gap: float = 0.003  # release when the block bottom is this close above target
    place_drop: float = 0.002  # aim the block bottom this far above the target top
    slow_zone: float = 0.02  # hover this high above the target top, then ...
    slow_speed: float = 0.003  # ... creep down this far per control step
    straighten: float = 0.005  # max offset from the target towards the tower's bottom
    retreat_open: float = 0.03  # opening beyond the block width before rising off a block
    retreat_height: float = 0.08  # rise this far above the tallest block when done
    contact_noise_scale: float = 0.3  # collection noise factor in CONTACT_PHASES


# The one label rule: the parameters of the demonstrator that collects the datasets, labels
# DAgger's rollouts (learning.lockstep, record=True), is the Demo column, and that the learners'
# ceiling (learning.ceiling) acts with. A variant with labels continuous where a policy of ~1 cm
# precision lives (funnel_slope=2.0, align_tol=0.012, grasp_tol_xy=0.01, place_tol=0.008,
# track_goal=True) once labelled DAgger on one- and two-stage tasks; on its own it knocks over
# towers of 6 blocks and more (noise-free: 7 / 6 / 3 of 8 episodes at 6 / 7 / 8 stages, every
# failure a manipulation failure, unquantised and at 11 or 21 bins alike), so it cannot label
# the long tasks (docs/methods.md#one-label-rule).
LABEL_PARAMS = DemoParams()


class ScriptedPolicy:
    """Stateless scripted demonstrator for one layout.

    ``policy(obs)`` (an observation dict or a ``dm_env.TimeStep``) returns a float32
    action (4,) in [-1, 1].  ``noise_std > 0`` adds Gaussian noise from ``rng`` (a
    ``numpy.random.Generator``, required then; ``policy(obs, rng=...)`` overrides it).
    :meth:`act` returns the noise-free action, :meth:`phase` the name of the phase.
    """

    def __init__(
        self,
        layout: str | Layout,
        geometry: outcomes.Geometry | None = None,
        params: DemoParams | None = None,
        *,
        max_delta: float = MAX_DELTA,
        noise_std: float = 0.0,
        rng: np.random.Generator | None = None,
    ):
        self.layout = layout if isinstance(layout, Layout) else Layout.parse(layout)
        self.geometry = geometry if geometry is not None else outcomes.Geometry()
        self.params = params if params is not None else LABEL_PARAMS
        self.max_delta = float(max_delta)
        self.noise_std = float(noise_std)
        self.rng = rng
        if self.noise_std > 0 and rng is None:
            raise ValueError("noise_std > 0 needs an explicit numpy.random.Generator rng")

    @classmethod
    def for_env(cls, env, **kwargs) -> ScriptedPolicy:
        """A policy matching ``env``'s task (layout, geometry, action scale)."""
        task = env.task
        return cls(task.layout, task.geometry, max_delta=task.max_delta, **kwargs)

    # ------------------------------------------------------------------ public API
    def __call__(self, timestep_or_obs, physics=None, *, rng=None) -> np.ndarray:
        return self.act_and_label(timestep_or_obs, rng=rng)[0]

    def act_and_label(self, timestep_or_obs, *, rng=None) -> tuple[np.ndarray, np.ndarray]:
        """``(action, label)``: the action ``__call__`` returns (with the collection noise) and
        the noise-free action :meth:`act` gives for the same observation, from one decision."""
        obs = getattr(timestep_or_obs, "observation", timestep_or_obs)
        action, phase = self._decide(obs)
        clean = np.clip(action, -1.0, 1.0).astype(np.float32)
        if self.noise_std > 0:
            rng = rng if rng is not None else self.rng
            if rng is None:
                raise ValueError("noise_std > 0 needs an explicit numpy.random.Generator")
            std = self.noise_std
            if phase in CONTACT_PHASES:
                std *= self.params.contact_noise_scale
            action = action + rng.normal(0.0, std, size=4)
        return np.clip(action, -1.0, 1.0).astype(np.float32), clean

    def act(self, obs) -> np.ndarray:
        """Noise-free action (the label for DAgger)."""
        obs = getattr(obs, "observation", obs)
        return np.clip(self._decide(obs)[0], -1.0, 1.0).astype(np.float32)

    def phase(self, obs) -> str:
        obs = getattr(obs, "observation", obs)
        return self._decide(obs)[1]

    def stage(self, obs) -> int:
        """Index of the first stage not yet done (``num_stages`` when all are)."""
        obs = getattr(obs, "observation", obs)
        s = self._state(obs)
        return self._stage(s)

    # ------------------------------------------------------------------ internals
    def _state(self, obs: Mapping[str, np.ndarray]):
        p = np.asarray(obs["block_pos"], dtype=np.float64).reshape(-1, 3)
        quat = obs.get("block_quat")
        quat = None if quat is None else np.asarray(quat, dtype=np.float64).reshape(-1, 4)
        g = np.asarray(obs["gripper_pos"], dtype=np.float64)
        opening, cmd = (float(x) for x in obs["gripper_state"])
        held = grasped_block(p, g, opening, cmd, self.geometry.block_size)
        return p, quat, g, opening, cmd, held

    def _stage(self, s) -> int:
        p, quat, g, opening, cmd, held = s
        return outcomes.stages_completed(
            self.layout, p, quat, None, self.geometry, grasped=held
        )

    def _move(self, err: np.ndarray) -> np.ndarray:
        return np.clip(self.params.gain * err / self.max_delta, -1.0, 1.0)

    def _between_fingers(self, p, g, opening):
        rel = p - g
        half = 0.5 * max(opening, self.geometry.block_size)
        return (np.abs(rel[:, 0]) < 0.02) & (np.abs(rel[:, 1]) < half + 0.004) & (
            np.abs(rel[:, 2]) < 0.035
        )

    def _decide(self, obs) -> tuple[np.ndarray, str]:
        prm, geo = self.params, self.geometry
        size = geo.block_size
        s = self._state(obs)
        p, quat, g, opening, cmd, held = s
        k = self._stage(s)
        n = len(p)
        tops = p[:, 2] + size / 2
        action = np.zeros(4)

        if k >= self.layout.num_stages:  # done: let go, rise and hold
            between = self._between_fingers(p, g, opening)
            action[3] = 1.0
            if held is not None or (np.any(between) and opening < size + prm.retreat_open):
                return action, "release"
            z = tops.max() + FINGERTIP_BELOW_SITE + prm.retreat_height
            err = np.array([0.0, 0.0, max(0.0, z - g[2])])
            action[:3] = self._move(err)
            return action, "done"

        src, tgt = self.layout.stages[k]
        others = np.arange(n) != src

        if held is not None and held != src:  # holding the wrong block: put it down
            action[3] = -1.0
            below = p[held, 2] - size / 2 - geo.table_z
            if below < prm.release_gap:
                action[3] = 1.0
                return action, "drop_wrong"
            action[:3] = self._move(np.array([0.0, 0.0, -below]))
            return action, "lower_wrong"

        if held == src:  # carry to the target
            action[3] = -1.0
            level = int(round((p[tgt, 2] - geo.rest_z) / size)) + 1
            goal = p[tgt] + np.array([0.0, 0.0, size + prm.place_drop])
            # pull the tower straight: aim towards its bottom block, at most straighten mm
            base = tgt
            while self.layout.support[base] is not None:
                base = self.layout.support[base]
            goal[:2] += np.clip(p[base, :2] - p[tgt, :2], -prm.straighten, prm.straighten)
            travel = tops[others].max() + size / 2 + prm.clearance
            exy = goal[:2] - p[src, :2]
            dxy = float(np.hypot(*exy))
            gap = p[src, 2] - size / 2 - tops[tgt]
            tol = prm.place_tol + prm.place_tol_per_level * level
            if dxy <= tol and gap <= prm.release_gap:
                action[3] = 1.0
                if prm.track_goal:  # keep creeping onto the target while opening
                    action[:3] = self._move(np.array([exy[0], exy[1], -prm.slow_speed / prm.gain]))
                return action, "release"
            if dxy > prm.align_tol:
                if p[src, 2] < travel - 0.01:
                    # rise first; sideways only once the block clears the neighbours
                    action[:3] = self._move(np.array([0.0, 0.0, travel + 0.01 - p[src, 2]]))
                    return action, "lift"
                err = np.array([exy[0], exy[1], travel - p[src, 2]])
                action[:3] = self._move(err)
                return action, "carry"
            if gap > prm.slow_zone + 0.005:
                # proportional descent to a hover point slow_zone above the target; the
                # mocap lead (the gripper lags the integrated target) decays on the way
                hover = tops[tgt] + prm.slow_zone + size / 2
                action[:3] = self._move(np.array([exy[0], exy[1], hover - p[src, 2]]))
                return action, "descend_place"
            # slow zone: creep down at slow_speed so that the block arrives (and is
            # released) quietly; if misaligned, hold or back up a little while correcting
            if dxy > tol:
                ez = max(0.0, 0.5 * prm.slow_zone - gap)
            else:
                ez = -prm.slow_speed / prm.gain
            action[:3] = self._move(np.array([exy[0], exy[1], ez]))
            return action, "settle_place"

        # nothing (useful) held: approach and grasp src
        between = self._between_fingers(p, g, opening)
        grasp = p[src] + np.array([0.0, 0.0, prm.grasp_z_offset])
        e = grasp - g
        dxy = float(np.hypot(e[0], e[1]))
        if cmd < 0.0:
            if between[src] and opening > size - 0.012:
                action[3] = -1.0  # closing on the source block: wait
                if prm.track_goal:
                    action[:3] = self._move(e)
                return action, "closing"
            if np.any(between):
                action[3] = 1.0  # fingers closed around something else: open in place
                return action, "open"
        elif np.any(between) and opening < size + prm.retreat_open:
            action[3] = 1.0  # opening around a released block: do not drag it
            return action, "open"
        action[3] = 1.0
        travel = tops.max() + FINGERTIP_BELOW_SITE + prm.clearance
        if prm.funnel_slope > 0:
            return self._funnel(e, dxy, g, grasp, travel, opening, tops[src])
        if dxy > prm.align_tol:
            low = g[2] < travel - 0.01
            if low and dxy <= prm.recenter_tol and opening >= size + 0.5 * prm.open_margin:
                # near the grasp point with the fingers open (a policy a little off): slide
                # over it at this height rather than rising to the travel height and back
                action[:3] = self._move(np.array([e[0], e[1], 0.0]))
                return action, "recenter"
            if low:
                action[:3] = self._move(np.array([0.0, 0.0, travel + 0.01 - g[2]]))
                return action, "rise"
            action[:3] = self._move(np.array([e[0], e[1], travel - g[2]]))
            return action, "approach"
        if dxy <= prm.grasp_tol_xy and abs(e[2]) <= prm.grasp_tol_z:
            action[3] = -1.0
            if prm.track_goal:
                action[:3] = self._move(e)
            return action, "close"
        z_goal = grasp[2]
        if opening < size + prm.open_margin:  # wait above the block until open
            z_goal = max(z_goal, tops[src] + FINGERTIP_BELOW_SITE + 0.01)
        action[:3] = self._move(np.array([e[0], e[1], z_goal - g[2]]))
        return action, "descend_grasp"


    def _funnel(self, e, dxy, g, grasp, travel, opening, src_top) -> tuple[np.ndarray, str]:
        """Approach and grasp inside a cone around the grasp point (``funnel_slope > 0``)."""
        prm, size = self.params, self.geometry.block_size
        action = np.zeros(4)
        action[3] = 1.0
        if dxy <= prm.grasp_tol_xy and abs(e[2]) <= prm.grasp_tol_z:
            action[3] = -1.0
            if prm.track_goal:
                action[:3] = self._move(e)
            return action, "close"
        allowed = grasp[2] + prm.funnel_slope * max(0.0, dxy - prm.align_tol)
        z_goal = min(max(travel, grasp[2]), allowed)
        if opening < size + prm.open_margin:  # wait above the block until open
            z_goal = max(z_goal, src_top + FINGERTIP_BELOW_SITE + 0.01)
        low = z_goal - g[2]  # > 0: below the allowed height
        side = float(np.clip(1.0 - low / prm.funnel_fade, 0.0, 1.0))
        action[:3] = self._move(np.array([side * e[0], side * e[1], z_goal - g[2]]))
        if allowed >= travel:
            return action, ("approach" if side > 0 else "rise")
        return action, "descend_grasp"


def run_episode(env, policy, rng: np.random.Generator | None = None, *, max_steps=None) -> dict:
    """Roll ``policy`` out for one episode of ``env`` (from ``task.load``).

    Returns a dict with
    ``observations`` (dict of arrays with a leading time axis, ``num_steps + 1`` entries:
    the reset observation and one per step), ``actions`` (num_steps, 4) float32,
    ``stage_boundaries`` (list: the step index -- 1-based count of steps taken -- at which
    each stage beyond ``start_stage`` was first completed, in order), ``stages_completed``
    (at the end), ``outcome`` (``outcomes.Outcome`` of the final state), ``success``,
    ``num_steps``, ``layout`` and ``start_stage``.
    """
    task = env.task
    ts = env.reset()
    obs_list = [ts.observation]
    actions = []
    start = task.start_stage
    best = task.stages_completed()
    boundaries: list[int] = []
    limit = task.time_limit_steps if max_steps is None else int(max_steps)
    steps = 0
    while not ts.last() and steps < limit:
        if rng is not None:
            a = policy(ts.observation, rng=rng)
        else:
            a = policy(ts.observation)
        ts = env.step(a)
        steps += 1
        actions.append(np.asarray(a, dtype=np.float32))
        obs_list.append(ts.observation)
        done = task.stages_completed()
        while done > best:
            best += 1
            if best > start:
                boundaries.append(steps)
    timed_out = steps >= task.time_limit_steps
    outcome = task.outcome(timed_out=timed_out)
    keys = obs_list[0].keys()
    return {
        "observations": {k: np.stack([o[k] for o in obs_list]) for k in keys},
        "actions": np.stack(actions) if actions else np.zeros((0, 4), np.float32),
        "stage_boundaries": boundaries,
        "stages_completed": int(task.stages_completed()),
        "outcome": outcome,
        "success": outcome == outcomes.Outcome.SUCCESS,
        "num_steps": steps,
        "layout": str(task.layout),
        "start_stage": start,
    }
