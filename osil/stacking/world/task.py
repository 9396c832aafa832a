"""The block-stacking composer task and its ``load`` entry point.

One module (~700 lines) because it is one ``composer.Task``, as dm_control splits a task: it
owns the action mapping, reward, success, termination and initialisation of the episode, and
those share the task's physics handles; the entities own their MJCF (``entities.py``).

``load("ab cde", seed=0)`` returns a :class:`StackingEnvironment` (a ``composer.Environment``
and so a ``dm_env.Environment``) whose task is a :class:`StackingTask`:

* entities (``entities.py``): :class:`~osil.stacking.world.entities.TableArena`, one
  :class:`~.entities.FetchArm` and ``B`` :class:`~.entities.Block`
  props labelled ``a..``;
* the initialiser :class:`BlockInitializer` places the blocks (or, after
  ``start_stage=k``, the first ``k`` stackings already done) on the table;
* the task owns the action mapping, reward, success and termination (via
  ``osil.stacking.world.outcomes``).

Action (4,) in [-1, 1]: ``(dx, dy, dz, grip)``.  ``dx, dy, dz`` move the mocap target of the
gripper by at most :data:`MAX_DELTA` metres per control step (relative to the current mocap
target, as in the Fetch environments, so a zero action holds still; the target is kept
within :data:`LEASH` of the gripper so it cannot wind up when the gripper is blocked, and
inside a workspace box above the table).  ``grip`` is binary, like the paper's gripper
state: ``grip >= 0`` opens the fingers to :data:`GRIPPER_OPENING` (8.5 cm between the
pads, enough for a 5 cm block and narrow enough to pass neighbours 10 cm away),
``grip < 0`` closes them (force-limited servos squeeze the block).  A binary command is
robust to discretisation (any bin centre >= 0 opens) and to action noise.

Every action is checked before any state changes (:meth:`StackingTask.check_action`): numeric
(not bool, None, strings or objects), of shape exactly (4,) and finite, else ``ValueError`` and
the environment is as before the call.  Finite values outside [-1, 1] are accepted as before:
``dx, dy, dz`` are clipped to [-1, 1] (a saturated move; noisy demonstrators and regression
policies overshoot the bounds by design) and ``grip`` is read by its sign only.

Observation (all float32, blocks in label order):

* ``block_rel`` (B, 3): block centre minus gripper position (Appendix B.1.1);
* ``gripper_state`` (2,): ``(opening, grip_closed)`` -- the distance between the finger
  pads in metres (~0.002 closed on nothing, 0.05 on a block, 0.085 open) and the last
  grip command as +1 (open) / -1 (close);
* ``block_pos`` (B, 3) absolute centres, ``block_quat`` (B, 4) orientations (w, x, y, z);
* ``gripper_pos`` (3,): the grip site between the finger pads.

Control runs at 25 Hz (``CONTROL_TIMESTEP = 0.04`` s, 20 physics substeps of 2 ms).  An
episode lasts ``STEPS_PER_STAGE * (num_stages - start_stage)`` control steps.
"""

from __future__ import annotations

import dm_env
import mujoco
import numpy as np
from dm_control import composer
from dm_env import specs

from osil.stacking.world import entities, outcomes
from osil.stacking.world.layouts import Layout, LayoutError
from osil.validate import check_action, check_float, check_int, check_seed
from osil.validate import short_repr as _short

PHYSICS_TIMESTEP = 0.002
CONTROL_TIMESTEP = 0.04  # 20 substeps per control step, as in the Fetch environments
MAX_DELTA = 0.03  # metres of mocap motion per control step at |action| = 1 (0.75 m/s)
LEASH = 0.04  # max distance (per axis) of the mocap target from the gripper
GRIPPER_OPENING = 0.085  # distance between the finger pads when open (m)
# Episode length: the scripted demonstrator needs 45-62 control steps per stage on average
# (more for tall towers and with collection noise; measured over 1-8 stages); about twice
# that leaves room for recoveries and for slower learned policies.
STEPS_PER_STAGE = 120
OUTCOME_CHECK_EVERY = 5  # control steps between success checks (see after_step)
OUTCOME_FAILURE_CHECK_EVERY = 50  # control steps between failure checks
# noslip_iterations (measured with benchmarks/stacking_env.py --noslip and a drift test):
# 0 is kept.  noslip 5 / 10 cut the control-step rate at 5 blocks from ~1340 to ~620 / ~560
# steps/s (about -55%), while without noslip an 8-block tower placed by the initialiser
# (offset levels, stiff contacts) already settles in 1-2 control steps and then creeps by
# < 0.06 mm in 10 s (noslip 5: < 0.005 mm); demonstrator success at 6 stages with noise was
# the same (10/10 both).  Not worth halving the speed.
NOSLIP_ITERATIONS = 0

# Block placement: sampled inside this box on the table and within REACH of the shoulder
# pan axis, at least MIN_SEPARATION apart (open fingers hit neighbours at 7 cm).
SPAWN_X = (1.12, 1.46)
SPAWN_Y = (0.46, 1.04)
SHOULDER_XY = (entities.ROBOT_BASE_POS[0] + 0.0326, entities.ROBOT_BASE_POS[1])
REACH = 0.74
MIN_SEPARATION = 0.10
# The gripper palm (the collision hull of gripper_link) is 8 x 12.6 cm (x by y) and hangs
# 5 cm above the grip site, so when the gripper grasps or places a block it overhangs
# neighbours: two columns must also be apart by PALM_CLEAR_X in x or PALM_CLEAR_Y in y
# (palm half-width + half a block + 2 cm for towers leaning a little), or the palm knocks
# over a neighbouring tower.
PALM_CLEAR_X = 0.085
PALM_CLEAR_Y = 0.108
TOWER_JITTER = 0.003  # random sideways offset (m) of each tower level w.r.t. the one below
YAW_JITTER = 0.05  # radians, random yaw of each block
# The gripper starts parked here (grip site), beside the spawn area, fingers open.
PARK_POS = (1.0, 0.75, entities.TABLE_Z + 0.30)
# Workspace box for the grip site (the mocap target is clipped to it).
WORKSPACE_LO = (0.95, 0.35, entities.TABLE_Z + 0.024)  # fingertips >= 5 mm above table
WORKSPACE_HI = (1.60, 1.15, entities.TABLE_Z + 0.62)


def _as_layout(layout: str | Layout) -> Layout:
    if isinstance(layout, Layout):
        return layout
    if isinstance(layout, str):
        return Layout.parse(layout)
    raise LayoutError(f"expected a layout string or Layout, got {type(layout).__name__}")


def columns_after(layout: Layout, k: int) -> list[list[int]]:
    """Block columns (bottom-up block indices) after the first ``k`` stages of ``layout``."""
    if not 0 <= k <= layout.num_stages:
        raise ValueError(f"start_stage must be in 0..{layout.num_stages}, got {k}")
    above = {tgt: src for src, tgt in layout.stages[:k]}  # block -> the block on it
    stacked = set(above.values())  # blocks sitting on another block
    cols = []
    for b in range(layout.num_blocks):
        if b in stacked:
            continue
        col = [b]
        while col[-1] in above:
            col.append(above[col[-1]])
        cols.append(col)
    return cols


class BlockInitializer(composer.Initializer):
    """Places block columns on the table without overlap, inside the arm's reach.

    Each column (a tower already built, or a single block) gets an xy position at least
    ``min_separation`` from every other one and clear of the gripper palm (see
    ``PALM_CLEAR_X/Y``) (rejection sampling; a new draw of all columns after 200
    failures), its levels offset sideways by up to ``tower_jitter`` each.
    """

    def __init__(self, task: "StackingTask"):
        self._task = task

    def sample_xy(self, n: int, random_state) -> np.ndarray:
        sep2 = self._task.min_separation ** 2
        for _ in range(100):
            pts: list[np.ndarray] = []
            fails = 0
            while len(pts) < n and fails < 200:
                p = np.array([random_state.uniform(*SPAWN_X), random_state.uniform(*SPAWN_Y)])
                if np.sum((p - SHOULDER_XY) ** 2) > REACH**2:
                    continue
                if all(
                    np.sum((p - q) ** 2) >= sep2
                    and (abs(p[0] - q[0]) >= PALM_CLEAR_X or abs(p[1] - q[1]) >= PALM_CLEAR_Y)
                    for q in pts
                ):
                    pts.append(p)
                else:
                    fails += 1
            if len(pts) == n:
                return np.array(pts)
        raise composer.EpisodeInitializationError("could not place the blocks")

    def __call__(self, physics, random_state):
        task = self._task
        cols = columns_after(task.layout, task.start_stage)
        xy = self.sample_xy(len(cols), random_state)
        size = task.block_size
        qpos = physics.data.qpos
        for (x, y), col in zip(xy, cols):
            off = np.zeros(2)
            for level, b in enumerate(col):
                if level:
                    off = off + random_state.uniform(-task.tower_jitter, task.tower_jitter, 2)
                z = entities.TABLE_Z + size * (level + 0.5) + 2e-4 * level
                yaw = random_state.uniform(-task.yaw_jitter, task.yaw_jitter)
                adr = task._block_qposadr[b]
                qpos[adr : adr + 3] = (x + off[0], y + off[1], z)
                qpos[adr + 3 : adr + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))


class StackingTask(composer.Task):
    """Stack ``layout``'s blocks with a Fetch arm.  See the module docstring.

    The options are checked here, each error naming the option: ``start_stage`` an int in
    ``0..num_stages``; ``steps_per_stage`` an int >= 1; ``noslip_iterations`` an int >= 0;
    ``block_size`` in ``(0, GRIPPER_OPENING)`` (a wider block cannot be grasped);
    ``block_mass`` and ``max_delta`` > 0; ``min_separation``, ``tower_jitter`` and
    ``yaw_jitter`` finite and >= 0; ``terminate_on_outcome`` a bool.
    """

    def __init__(
        self,
        layout: str | Layout,
        *,
        start_stage: int = 0,
        block_size: float = entities.BLOCK_SIZE,
        block_mass: float = entities.BLOCK_MASS,
        steps_per_stage: int = STEPS_PER_STAGE,
        max_delta: float = MAX_DELTA,
        noslip_iterations: int = NOSLIP_ITERATIONS,
        min_separation: float = MIN_SEPARATION,
        tower_jitter: float = TOWER_JITTER,
        yaw_jitter: float = YAW_JITTER,
        terminate_on_outcome: bool = True,
    ):
        self.layout = _as_layout(layout)
        self.block_size = check_float(
            "block_size", block_size, min=0.0, max=GRIPPER_OPENING, min_open=True, max_open=True)
        block_mass = check_float("block_mass", block_mass, min=0.0, min_open=True)
        self.steps_per_stage = check_int("steps_per_stage", steps_per_stage, min=1)
        self.max_delta = check_float("max_delta", max_delta, min=0.0, min_open=True)
        noslip_iterations = check_int("noslip_iterations", noslip_iterations, min=0)
        self.min_separation = check_float("min_separation", min_separation, min=0.0)
        self.tower_jitter = check_float("tower_jitter", tower_jitter, min=0.0)
        self.yaw_jitter = check_float("yaw_jitter", yaw_jitter, min=0.0)
        if not isinstance(terminate_on_outcome, (bool, np.bool_)):
            raise TypeError(
                f"terminate_on_outcome must be a bool, got {_short(terminate_on_outcome)} "
                f"({type(terminate_on_outcome).__name__})")
        self.terminate_on_outcome = bool(terminate_on_outcome)
        self.set_start_stage(start_stage)

        self._arena = entities.TableArena()
        self.arm = entities.FetchArm()
        frame = self._arena.attach(self.arm)
        frame.pos = entities.ROBOT_BASE_POS
        self.arm.add_mocap(self._arena)
        self.blocks = [
            entities.Block(i, size=self.block_size, mass=block_mass)
            for i in range(self.layout.num_blocks)
        ]
        self._block_joints = []
        for b in self.blocks:
            f = self._arena.add_free_entity(b)
            self._block_joints.append(f.freejoint)
        opt = self._arena.mjcf_model.option
        opt.timestep = PHYSICS_TIMESTEP
        opt.noslip_iterations = noslip_iterations
        opt.flag.warmstart = "enable"
        self.set_timesteps(control_timestep=CONTROL_TIMESTEP, physics_timestep=PHYSICS_TIMESTEP)
        self.initializer = BlockInitializer(self)

        self.geometry = self._make_geometry()
        self._build_task_observables()
        self._outcome = None
        self._num_steps = 0
        self._limit = self.time_limit_steps

    # ------------------------------------------------------------------ configuration
    def _make_geometry(self) -> outcomes.Geometry:
        """``outcomes.Geometry`` of this world: block size, table height and table bounds."""
        return outcomes.Geometry.from_block_size(
            self.block_size,
            table_z=entities.TABLE_Z,
            table_xy_min=(entities.TABLE_POS[0] - entities.TABLE_HALF[0],
                          entities.TABLE_POS[1] - entities.TABLE_HALF[1]),
            table_xy_max=(entities.TABLE_POS[0] + entities.TABLE_HALF[0],
                          entities.TABLE_POS[1] + entities.TABLE_HALF[1]),
        )

    def set_layout(self, layout: str | Layout) -> None:
        """Stack ``layout`` from the next episode on, in this already compiled world (the MJCF
        depends on the number of blocks only, so an environment can serve every layout with as
        many blocks without the ~0.2 s of building another). The start stage goes back to 0.
        Raises ``ValueError`` for a layout with another number of blocks."""
        layout = _as_layout(layout)
        if layout.num_blocks != self.layout.num_blocks:
            raise ValueError(
                f"layout {str(layout)!r} has {layout.num_blocks} blocks but this environment was "
                f"built for {self.layout.num_blocks}: build one for it with load({str(layout)!r})")
        self.layout = layout
        self.set_start_stage(0)
        if hasattr(self, "_support_idx"):  # compiled: refresh the layout's compile-time caches
            self._set_support_caches()
        self._limit = self.time_limit_steps

    def _set_support_caches(self) -> None:
        sup = self.layout.support
        self._support_idx = np.array([i if t is None else t for i, t in enumerate(sup)])
        self._on_table = np.array([t is None for t in sup])

    def set_start_stage(self, k: int) -> None:
        """Start the following episodes with the first ``k`` stackings already done (an int in
        ``0..num_stages``)."""
        self.start_stage = check_int("start_stage", k, min=0, max=self.layout.num_stages)

    @property
    def time_limit_steps(self) -> int:
        """Episode length in control steps."""
        return self.steps_per_stage * max(1, self.layout.num_stages - self.start_stage)

    @property
    def num_blocks(self) -> int:
        return self.layout.num_blocks

    @property
    def root_entity(self):
        return self._arena

    @property
    def arena(self):
        return self._arena

    # ------------------------------------------------------------------ observables
    def _build_task_observables(self):
        from dm_control.composer.observation import observable as obs_lib

        def make(key, shape):
            o = obs_lib.Generic(lambda physics: self.observe(physics)[key])
            o.enabled = True
            self._obs_specs[key] = specs.Array(shape=shape, dtype=np.float32, name=key)
            return o

        self._obs_specs = {}

        B = self.num_blocks
        self._task_observables = {
            "block_rel": make("block_rel", (B, 3)),
            "gripper_state": make("gripper_state", (2,)),
            "block_pos": make("block_pos", (B, 3)),
            "block_quat": make("block_quat", (B, 4)),
            "gripper_pos": make("gripper_pos", (3,)),
        }

    @property
    def task_observables(self):
        return self._task_observables

    def observation_spec(self) -> dict:
        return dict(self._obs_specs)

    # ------------------------------------------------------------------ compile-time caches
    def after_compile(self, physics, random_state):
        m = physics.model.ptr
        d = physics.data.ptr
        self._m, self._d = m, d
        self._block_qposadr = np.array(
            [physics.bind(j).qposadr for j in self._block_joints], dtype=np.int64
        ).reshape(-1)
        self._block_dofadr = np.array(
            [physics.bind(j).dofadr for j in self._block_joints], dtype=np.int64
        ).reshape(-1)
        a = self._block_qposadr[:, None]
        self._pos_idx = (a + np.arange(3)).reshape(-1)
        self._quat_idx = (a + 3 + np.arange(4)).reshape(-1)
        self._vel_idx = (self._block_dofadr[:, None] + np.arange(3)).reshape(-1)
        self._arm_qposadr = np.array(
            [physics.bind(j).qposadr for j in self.arm.arm_joints + self.arm.finger_joints]
        ).reshape(-1)
        self._arm_dofadr = np.array(
            [physics.bind(j).dofadr for j in self.arm.arm_joints + self.arm.finger_joints]
        ).reshape(-1)
        self._finger_qposadr = self._arm_qposadr[-2:]
        self._set_support_caches()
        self._finger_ctrl = np.array(
            [physics.bind(a).element_id for a in self.arm.finger_actuators]
        )
        self._site_id = int(physics.bind(self.arm.grip_site).element_id)
        self._gripper_body_id = int(physics.bind(self.arm.gripper_body).element_id)
        self._mocap_id = int(m.body_mocapid[m.body(self.arm.mocap.full_identifier).id])
        self._finger_geom_ids = [physics.bind(g).element_id for g in self.arm.finger_geoms]
        # Offset grip site -> gripper link in the world frame with the gripper pointing down.
        site_local = np.array(m.site_pos[self._site_id])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, entities.GRIPPER_QUAT)
        self._site_offset = rot.reshape(3, 3) @ site_local  # body -> site
        self._ws_lo = np.array(WORKSPACE_LO) - self._site_offset
        self._ws_hi = np.array(WORKSPACE_HI) - self._site_offset
        # Finger pad inner faces: opening = 2 * (pad_inner + q), pad_inner = |finger body y|
        # - |pad geom y| - pad half-width (0.0159 - 0.008 - 0.007 = 0.0009 m in Fetch).
        fg = self._finger_geom_ids[0]
        self._pad_inner = float(
            abs(m.body_pos[m.geom_bodyid[fg]][1]) - abs(m.geom_pos[fg][1]) - m.geom_size[fg][1]
        )
        self._q_open = GRIPPER_OPENING / 2 - self._pad_inner
        self._grip_cmd = 1.0
        # Cached views into MjData (valid until the model is recompiled) and plain-float
        # bounds: numpy calls on 3-vectors cost ~1-3 us each, a budget that matters at
        # ~500 us per control step.
        self._mocap_row = d.mocap_pos[self._mocap_id]
        self._body_row = d.xpos[self._gripper_body_id]
        self._site_row = d.site_xpos[self._site_id]
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._ws_lo_f = [float(x) for x in self._ws_lo]
        self._ws_hi_f = [float(x) for x in self._ws_hi]
        self._fctrl = [int(i) for i in self._finger_ctrl]
        self._fq = [int(i) for i in self._finger_qposadr]
        self._pad_inner2 = 2.0 * self._pad_inner
        a0 = int(self._block_qposadr[0])
        contiguous = np.array_equal(self._block_qposadr, a0 + 7 * np.arange(self.num_blocks))
        self._blocks_slice = slice(a0, a0 + 7 * self.num_blocks) if contiguous else None
        self._settle_park_pose(physics)

    def _settle_park_pose(self, physics):
        """Drive the arm to the park pose once (at compile time) and store the state."""
        m, d = self._m, self._d
        mujoco.mj_resetData(m, d)
        for b in range(self.num_blocks):  # keep the blocks out of the way meanwhile
            adr = self._block_qposadr[b]
            d.qpos[adr : adr + 3] = (3.0 + b, 3.0, 0.5)
            d.qpos[adr + 3 : adr + 7] = (1, 0, 0, 0)
        d.mocap_quat[self._mocap_id] = entities.GRIPPER_QUAT
        d.ctrl[self._finger_ctrl] = self._q_open
        start = np.array(d.mocap_pos[self._mocap_id])
        target = np.array(PARK_POS) - self._site_offset
        mujoco.mj_forward(m, d)
        start = np.array(d.xpos[self._gripper_body_id])
        for i in range(60):  # move there smoothly, then hold
            s = min(1.0, (i + 1) / 30.0)
            d.mocap_pos[self._mocap_id] = start + s * (target - start)
            mujoco.mj_step(m, d, nstep=20)
        self._park_qpos = np.array(d.qpos[self._arm_qposadr])
        self._park_mocap = target.copy()

    # ------------------------------------------------------------------ episode
    def initialize_episode(self, physics, random_state):
        d = self._d
        d.qpos[self._arm_qposadr] = self._park_qpos
        d.qvel[:] = 0.0
        d.mocap_pos[self._mocap_id] = self._park_mocap
        d.mocap_quat[self._mocap_id] = entities.GRIPPER_QUAT
        d.ctrl[self._finger_ctrl] = self._q_open
        self._grip_cmd = 1.0
        self.initializer(physics, random_state)
        self._outcome = None
        self._num_steps = 0
        self._limit = self.time_limit_steps

    @staticmethod
    def check_action(action) -> list:
        """``action`` as a list of 4 numbers if it is numeric, of shape (4,) and finite; else
        ``ValueError`` naming the problem.  Values are not bounded (see the module docstring).

        :func:`osil.validate.check_action`: ~1 us, against a control step of ~0.4 ms at
        2 blocks.
        """
        try:
            return check_action(action, (4,)).tolist()
        except ValueError as e:
            if str(e).endswith("at index 3"):
                raise ValueError(f"{e} (grip)") from None
            raise

    def before_step(self, physics, action, random_state):
        """Check the action (:meth:`check_action`, before anything changes), then map it to the
        mocap target and the finger servo targets."""
        self._apply_action(self.check_action(action))

    def _apply_action(self, a: list) -> None:
        """``before_step`` for an already checked action (a list of 4 finite numbers)."""
        delta = self.max_delta
        mp = self._mocap_row
        lo, hi = self._ws_lo_f, self._ws_hi_f
        m = mp.tolist()
        b = self._body_row.tolist()
        for i in (0, 1, 2):
            ai = a[i]
            ai = 1.0 if ai > 1.0 else (-1.0 if ai < -1.0 else ai)
            v = min(m[i] + ai * delta, b[i] + LEASH, hi[i])
            mp[i] = max(v, b[i] - LEASH, lo[i])
        a3 = a[3]
        self._grip_cmd = 1.0 if a3 >= 0.0 else -1.0
        c = self._q_open if a3 >= 0.0 else 0.0
        ctrl = self._ctrl
        ctrl[self._fctrl[0]] = c
        ctrl[self._fctrl[1]] = c

    def advance(self, physics, n_substeps: int) -> None:
        """Advance the physics by one control step in one go.

        Same semantics as ``dm_control``'s legacy ``Physics.step(nstep)`` (positions,
        velocities and kinematics up to date afterwards) without the per-substep hooks.
        """
        m, d = self._m, self._d
        mujoco.mj_step2(m, d)
        if n_substeps > 1:
            mujoco.mj_step(m, d, n_substeps - 1)
        mujoco.mj_step1(m, d)

    def after_step(self, physics, random_state):
        self._num_steps += 1
        timed_out = self._num_steps >= self._limit
        # outcomes.classify costs ~0.2-0.5 ms, as much as a control step, so it is not run
        # every step.  Every OUTCOME_CHECK_EVERY steps, if no block moves (a state with a
        # moving block cannot be final: success needs all blocks at rest), a vectorised
        # pre-test (_maybe_success) decides whether to classify now; failures are checked
        # every OUTCOME_FAILURE_CHECK_EVERY steps; at the time limit always.
        n = self._num_steps
        if timed_out:
            self._outcome = self.outcome(timed_out=True)
        elif n % OUTCOME_CHECK_EVERY == 0:
            speeds = self.block_speeds()
            if np.all(speeds <= self.geometry.rest_speed) and (
                n % OUTCOME_FAILURE_CHECK_EVERY == 0 or self._maybe_success()
            ):
                self._outcome = self.outcome(timed_out=False)

    def _maybe_success(self) -> bool:
        """Cheap necessary condition of success: every block near its goal support."""
        p = self._qpos[self._pos_idx].reshape(-1, 3)
        g = self.geometry
        want = p[self._support_idx]
        want[:, 2] += g.block_size
        want[self._on_table] = p[self._on_table]
        want[self._on_table, 2] = g.rest_z
        err = p - want
        return bool(
            np.all(np.abs(err[:, 2]) <= g.z_tol)
            and np.all(np.sum(err[:, :2] ** 2, axis=1) <= g.xy_tol**2 + 1e-12)
        )

    @property
    def num_steps(self) -> int:
        """Control steps taken in the current episode."""
        return self._num_steps

    @property
    def last_outcome(self):
        """Outcome at the last check (``None`` before the first one); see ``after_step``."""
        return self._outcome

    # ------------------------------------------------------------------ state access
    def observe(self, physics=None) -> dict[str, np.ndarray]:
        """The observation dict (float32 copies) of the current physics state."""
        q = self._qpos
        if self._blocks_slice is not None:  # free joints are contiguous: one slice
            blk = q[self._blocks_slice].astype(np.float32).reshape(-1, 7)
            bp = blk[:, :3].copy()
            bq = blk[:, 3:].copy()
        else:
            bp = q[self._pos_idx].astype(np.float32).reshape(-1, 3)
            bq = q[self._quat_idx].astype(np.float32).reshape(-1, 4)
        gp = self._site_row.astype(np.float32)
        i0, i1 = self._fq
        opening = self._pad_inner2 + q[i0] + q[i1]
        return {
            "block_rel": bp - gp,
            "gripper_state": np.array((opening, self._grip_cmd), dtype=np.float32),
            "block_pos": bp,
            "block_quat": bq,
            "gripper_pos": gp,
        }

    def block_speeds(self) -> np.ndarray:
        v = self._qvel[self._vel_idx].reshape(-1, 3)
        return np.sqrt(np.einsum("ij,ij->i", v, v))

    def grasped_block(self, block_pos=None, gripper_pos=None, opening=None):
        """Index of the block held between the finger pads, or ``None``."""
        d = self._d
        if block_pos is None:
            block_pos = d.qpos[self._pos_idx].reshape(-1, 3)
            gripper_pos = d.site_xpos[self._site_id]
            fq = d.qpos[self._finger_qposadr]
            opening = 2.0 * self._pad_inner + fq[0] + fq[1]
        return grasped_block(block_pos, gripper_pos, opening, self._grip_cmd, self.block_size)

    def outcome(self, physics=None, timed_out: bool | None = None):
        """``outcomes.classify`` of the current state."""
        d = self._d
        if timed_out is None:
            timed_out = self._num_steps >= self._limit
        bp = np.array(d.qpos[self._pos_idx]).reshape(-1, 3)
        quat = np.array(d.qpos[self._quat_idx]).reshape(-1, 4)
        return outcomes.classify(
            self.layout, bp, quat, self.block_speeds(), self.geometry, timed_out,
            grasped=self.grasped_block(),
        )

    def stages_completed(self, physics=None) -> int:
        d = self._d
        bp = np.array(d.qpos[self._pos_idx]).reshape(-1, 3)
        quat = np.array(d.qpos[self._quat_idx]).reshape(-1, 4)
        return outcomes.stages_completed(
            self.layout, bp, quat, self.block_speeds(), self.geometry,
            grasped=self.grasped_block(),
        )

    def get_reward(self, physics):
        """1.0 once the layout is built (all blocks settled), else 0.0 (sparse)."""
        return 1.0 if self._outcome == outcomes.Outcome.SUCCESS else 0.0

    def should_terminate_episode(self, physics):
        """At the time limit, or (``terminate_on_outcome``) once a settled state is final:
        success, manipulation failure or wrong move."""
        if self._num_steps >= self._limit:
            return True
        return (
            self.terminate_on_outcome
            and self._outcome is not None
            and self._outcome != outcomes.Outcome.RECOVERABLE
        )

    def get_discount(self, physics):
        return 1.0

    def action_spec(self, physics):
        return specs.BoundedArray(
            shape=(4,), dtype=np.float32, minimum=-1.0, maximum=1.0, name="dx_dy_dz_grip"
        )


def grasped_block(block_pos, gripper_pos, opening, grip_cmd, block_size):
    """Index of the block held between the finger pads, or ``None``.

    A block is held when the gripper is commanded closed, the block centre lies between the
    pads (within the pad length vertically and the pad width along x) and the finger opening
    is close to the block width: not more than 8 mm above it (first-contact overshoot, the
    block sliding along the pads) and not far below it (the fingers closed on nothing).
    """
    if grip_cmd >= 0.0:  # commanded open
        return None
    if not (block_size - 0.012 <= opening <= block_size + 0.008):
        return None
    rel = np.asarray(block_pos) - np.asarray(gripper_pos)
    ok = (np.abs(rel[:, 0]) < 0.02) & (np.abs(rel[:, 1]) < 0.01 + 0.5 * (opening - block_size)
                                        + 0.006) & (np.abs(rel[:, 2]) < 0.03)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return None
    return int(idx[np.argmin(np.sum(rel[idx] ** 2, axis=1))])


class StackingEnvironment(composer.Environment):
    """``composer.Environment`` with a lean control step.

    ``step`` runs the task's ``before_step``, advances the physics by all substeps in one
    call (``StackingTask.advance``), runs ``after_step`` and reads the observation with
    cached indices -- instead of composer's per-substep hooks and observation buffers, which
    cost more than the physics at 2 blocks.  The MJCF is compiled once per environment
    (``recompile_mjcf_every_episode=False``); resets only re-place the props.

    ``step`` checks the action (:meth:`StackingTask.check_action`) before anything changes,
    also on the step that follows a LAST timestep, whose action dm_env ignores: a malformed
    action is a caller's bug wherever it appears.
    """

    def __init__(self, task: StackingTask, random_state=None, **kwargs):
        kwargs.setdefault("recompile_mjcf_every_episode", False)
        kwargs.setdefault("strip_singleton_obs_buffer_dim", True)
        super().__init__(task, random_state=random_state, **kwargs)
        self._n_sub = int(round(task.control_timestep / task.physics_timestep))
        # The MJCF was compiled by the constructor; composer would compile it again on the
        # first reset (~0.1 s) since no per-episode MJCF changes are made.
        self._mjcf_never_compiled = False
        # No entity defines step hooks: call the task's directly (saves ~10 us per step).
        h = self._hooks
        self._direct_hooks = not (
            h._before_step.entity_hooks or h._before_step.extra_hooks
            or h._after_step.entity_hooks or h._after_step.extra_hooks
        )
        self._badqacc = self._physics.data.ptr.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)]

    def reset(self):
        ts = super().reset()
        return ts._replace(observation=self._task.observe())

    def step(self, action):
        task = self._task
        a = task.check_action(action)
        if self._reset_next_step:
            self._reset_next_step = False
            return self.reset()
        physics = self._physics_proxy
        if self._direct_hooks:
            task._apply_action(a)
        else:
            self._hooks.before_step(physics, action, self._random_state)
        task.advance(physics, self._n_sub)
        if self._badqacc.number:
            raise composer.environment.control.PhysicsError("physics diverged (BADQACC)")
        if self._direct_hooks:
            task.after_step(physics, self._random_state)
        else:
            self._hooks.after_step(physics, self._random_state)
        obs = task.observe()
        reward = task.get_reward(physics)
        if task.should_terminate_episode(physics):
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, reward, 1.0, obs)
        return dm_env.TimeStep(dm_env.StepType.MID, reward, 1.0, obs)

    def observation_spec(self):
        return self._task.observation_spec()


def load(
    layout: str | Layout,
    *,
    seed: int | np.random.Generator | np.random.RandomState | None = None,
    start_stage: int = 0,
    **options,
) -> StackingEnvironment:
    """Build the stacking environment for ``layout`` (a string such as ``"ab cde"``).

    ``seed``: an int in ``[0, 2**32 - 1]``, a ``numpy.random.Generator`` (an int seed is drawn
    from it), a ``RandomState`` or ``None`` (fresh entropy); it drives the block placement of
    every episode.  ``start_stage=k`` starts each episode with the first ``k`` stackings done
    (also settable later with ``env.task.set_start_stage(k)``).  ``options`` go to
    :class:`StackingTask` (block_size, block_mass, steps_per_stage, max_delta,
    noslip_iterations, min_separation, tower_jitter, yaw_jitter, terminate_on_outcome).
    Raises ``LayoutError`` for an invalid layout, ``ValueError`` / ``TypeError`` naming the
    argument for an invalid seed or option.
    """
    layout = _as_layout(layout)
    if isinstance(seed, np.random.Generator):
        seed = int(seed.integers(2**31 - 1))
    elif seed is not None and not isinstance(seed, np.random.RandomState):
        seed = check_seed("seed", seed)
    task = StackingTask(layout, start_stage=start_stage, **options)
    return StackingEnvironment(task, random_state=seed)
