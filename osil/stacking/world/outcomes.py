"""Episode outcome classification for block stacking (paper appendix B.4), pure numpy.

The paper splits finished episodes into *success*, *recoverable failure* (ran out of time,
the layout is still reachable), *manipulation failure* (an irrecoverable state, e.g. a
block shaken off the table, that the hard-coded policy cannot handle) and *wrong move* (a
layout incompatible with the desired one).  This module makes those classes precise on the
state of the blocks at the end of an episode.

State
-----
* ``positions`` ``(n, 3)``: block centres (world frame, metres, z up), block ``i`` is the
  layout's letter ``i``.
* ``orientation``: either ``(n,)`` *uprightness* values, ``(n, 4)`` quaternions
  ``[w, x, y, z]``, ``(n, 3, 3)`` rotation matrices or ``(n, 9)`` row-major rotation
  matrices (MuJoCo ``xmat``); ``None`` means all upright.  Cubes are symmetric, so a cube
  lying on any face is upright: uprightness is ``max_k |z component of body axis k|``
  (1 = a face points straight up, ``1/sqrt(3)`` = balanced on a corner), see
  :func:`up_alignment`.  A ``(n,)`` input must already be this maximum, not the z
  component of one body axis.
* ``speeds``: ``(n,)`` linear speeds or ``(n, 3)`` linear velocities; ``None`` = at rest.
* ``grasped``: index of the block held by the gripper, or ``None``.  A grasped block rests
  neither on the table nor on a block and is exempt from the failure checks of rule 2
  (the gripper controls it).

Support relation (:func:`resting_on`)
-------------------------------------
Block ``i`` *rests on* block ``j`` if it is not grasped, its centre is ``block_size`` above
``j``'s within ``z_tol`` and horizontally within ``xy_tol + xy_tol_per_level * level(j)``
of ``j``'s centre (``level(j)`` = ``j``'s height above the table in blocks); the best
candidate (closest to the ideal position) wins.  Otherwise it rests on the table (``-1``)
if its centre is ``block_size / 2`` above the table top within ``z_tol`` and inside the
table bounds; otherwise ``-2`` (grasped, in the air, leaning, bridging, perched
off-centre, or off the table).  A block is *at rest* if its speed is ``<= rest_speed`` and
*upright* if its tilt (``arccos`` of the uprightness) is ``<= tilt_tol``.  All tolerance
comparisons are inclusive.

A goal relation of block ``i`` *holds* if ``i`` rests on its goal support
(:attr:`Layout.support`, the table for tower bottoms and single blocks) and is upright and
at rest.

Rules, in order of precedence (:func:`classify`, :func:`diagnose`)
------------------------------------------------------------------
1. **SUCCESS** if every goal relation of the layout holds (all blocks at rest, upright,
   none grasped), whatever ``timed_out`` says.
2. **MANIPULATION_FAILURE** if any block that is not grasped is

   a. *off the table*: its centre is below ``table_z + block_size/2 - z_tol`` (it fell
      past the table top) or its centre's xy is outside the table bounds, or
   b. *knocked over*: tilted by more than ``tilt_tol``, or
   c. *lodged*: at rest, not off the table, and resting neither on the table nor squarely
      on one block (``resting_on == -2``): leaning against a tower, bridging two blocks,
      perched beyond ``xy_tol`` off a block's centre, wedged.

   Why these are irrecoverable: success needs every block resting flat and squarely on its
   goal support, so each such block must still be moved, and the scripted policy (which
   only grasps the free top block of a tower standing flat on the table or squarely on
   another block, and places it on the table or on its goal) cannot pick it up.
3. **WRONG_MOVE** if some block (not grasped) rests on a block that the layout does not
   put it on.  (A block on the table that should be on a block is merely unfinished, and a
   correct pair such as ``a`` on ``b`` while ``b`` still waits on the table is reachable.)
4. **RECOVERABLE** otherwise: the episode ran out of time but every block is graspable and
   no wrong stacking exists, so the scripted policy could still finish the layout
   (blocks in the air or still moving are given the benefit of the doubt).

The rules look at the final state only; ``timed_out`` is recorded in :class:`Diagnosis`
but does not change the class.  Callers are expected to classify *finished* episodes
(success reached, or the time limit hit); classifying a state mid-episode returns the
class the episode would get if it stopped there.

:func:`stages_completed` measures progress along the demonstrator's plan: the length of
the longest prefix of :attr:`Layout.stages` whose relations hold together with the whole
chain of supports below each target down to the table.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from osil.stacking.world.layouts import Layout

ON_TABLE = -1  # resting_on code: the block rests on the table top
UNSUPPORTED = -2  # resting_on code: grasped, in the air, leaning, off-centre or off the table

DEFAULT_BLOCK_SIZE = 0.05  # cube edge (m); matches osil.stacking.world.entities.BLOCK_SIZE
DEFAULT_TABLE_Z = 0.4  # table top height (m) of the Fetch table (entities.TABLE_Z)
# Table top extents (m) of the Fetch table: x 1.05..1.55, y 0.40..1.10 (entities.TABLE_*).
DEFAULT_TABLE_XY_MIN = (1.05, 0.40)
DEFAULT_TABLE_XY_MAX = (1.55, 1.10)

# Tolerances as fractions of the block edge (scaled by Geometry.from_block_size).
# Horizontal centre offset for "resting on": a cube whose centre is less than half an edge
# from the lower cube's centre has its centre of mass above the lower top face for any yaw
# (inscribed circle); farther off it is not squarely on that block.
XY_TOL_FRACTION = 0.5
# Vertical slack for "resting on": covers soft-contact penetration (a few mm in MuJoCo)
# and the centre rise of slightly tilted cubes, while staying far below one block height
# so a block can never match two levels.
Z_TOL_FRACTION = 0.2
# A cube resting flat on a face tilts by a few degrees at most; beyond ~17 degrees it is
# leaning on an edge or on another block (the largest possible tilt is arccos(1/sqrt(3)),
# about 0.955 rad, balancing on a corner).
DEFAULT_TILT_TOL = 0.3  # rad
# Solver jitter of a resting block is ~1e-3 m/s; carried or falling blocks move at
# >= 0.05 m/s.  0.02 m/s separates the two.
DEFAULT_REST_SPEED = 0.02  # m/s


class Outcome(str, enum.Enum):
    """Episode outcome classes of appendix B.4 (values are the paper's column names)."""

    SUCCESS = "success"
    RECOVERABLE = "recoverable failure"
    MANIPULATION_FAILURE = "manipulation failure"
    WRONG_MOVE = "wrong move"


@dataclass(frozen=True)
class Geometry:
    """Sizes and tolerances of the stacking world (metres, radians, m/s).

    The defaults match the 5 cm cubes on the Fetch table; use :meth:`from_block_size` to
    get tolerances scaled to another block size.
    """

    block_size: float = DEFAULT_BLOCK_SIZE  # cube edge length
    table_z: float = DEFAULT_TABLE_Z  # z of the table top
    # Max horizontal centre offset for "resting on" (see XY_TOL_FRACTION).
    xy_tol: float = XY_TOL_FRACTION * DEFAULT_BLOCK_SIZE
    # Extra horizontal slack per level of the lower block above the table.  0 by default:
    # whether a cube stays on another depends only on their relative offset, not on the
    # tower height.  Raise it to tolerate sensor noise/compliance growing up a tall tower.
    xy_tol_per_level: float = 0.0
    # Vertical slack for "resting on" the table or a block (see Z_TOL_FRACTION); also the
    # depth below the resting height at which a block counts as fallen off the table.
    z_tol: float = Z_TOL_FRACTION * DEFAULT_BLOCK_SIZE
    tilt_tol: float = DEFAULT_TILT_TOL  # max tilt (rad) of an upright block
    rest_speed: float = DEFAULT_REST_SPEED  # max linear speed of a block at rest
    # Table top bounds of the block *centres*: a centre beyond them is not supported by the
    # table (the block falls off).
    table_xy_min: tuple[float, float] = DEFAULT_TABLE_XY_MIN
    table_xy_max: tuple[float, float] = DEFAULT_TABLE_XY_MAX

    def __post_init__(self) -> None:
        if self.block_size <= 0:
            raise ValueError(f"block_size must be positive, got {self.block_size}")
        for name in ("xy_tol", "xy_tol_per_level", "z_tol", "tilt_tol", "rest_speed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.z_tol < self.block_size / 2:
            raise ValueError("z_tol must be below half a block, or levels become ambiguous")
        lo, hi = tuple(self.table_xy_min), tuple(self.table_xy_max)
        if len(lo) != 2 or len(hi) != 2 or not (lo[0] < hi[0] and lo[1] < hi[1]):
            raise ValueError(f"table bounds must be 2-tuples with min < max, got {lo}, {hi}")
        object.__setattr__(self, "table_xy_min", (float(lo[0]), float(lo[1])))
        object.__setattr__(self, "table_xy_max", (float(hi[0]), float(hi[1])))

    @classmethod
    def from_block_size(cls, block_size: float, **kwargs: object) -> Geometry:
        """Geometry with ``xy_tol`` and ``z_tol`` scaled to ``block_size``."""
        kwargs.setdefault("xy_tol", XY_TOL_FRACTION * block_size)
        kwargs.setdefault("z_tol", Z_TOL_FRACTION * block_size)
        return cls(block_size=block_size, **kwargs)  # type: ignore[arg-type]

    @property
    def rest_z(self) -> float:
        """Centre height of a block resting on the table."""
        return self.table_z + self.block_size / 2

    @property
    def min_up(self) -> float:
        """Smallest uprightness (cosine of ``tilt_tol``) of an upright block."""
        return float(np.cos(self.tilt_tol))


DEFAULT_GEOMETRY = Geometry()


# ------------------------------------------------------------------------ state inputs
def up_alignment(quats: ArrayLike) -> np.ndarray:
    """Uprightness ``max_k |R[2, k]|`` of unit quaternions ``[w, x, y, z]``, shape (n,).

    ``R[2, k]`` is the world z component of body axis ``k``; the maximum is 1 for a cube
    lying flat on any face.  Quaternions are normalised first.
    """
    q = np.asarray(quats, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quaternions must have shape (n, 4), got {q.shape}")
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("zero quaternion")
    w, x, y, z = (q / norm).T
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    return np.max(np.abs(np.stack([r20, r21, r22], axis=1)), axis=1)


def _uprightness(orientation: ArrayLike | None, n: int) -> np.ndarray:
    if orientation is None:
        return np.ones(n)
    o = np.asarray(orientation, dtype=float)
    if o.shape == (n,):
        return np.clip(np.abs(o), 0.0, 1.0)
    if o.shape == (n, 4):
        return up_alignment(o)
    if o.shape == (n, 9):
        o = o.reshape(n, 3, 3)
    if o.shape == (n, 3, 3):
        return np.clip(np.max(np.abs(o[:, 2, :]), axis=1), 0.0, 1.0)
    raise ValueError(
        f"orientation must be (n,) uprightness, (n, 4) quaternions, (n, 3, 3) or (n, 9) "
        f"rotation matrices with n={n}, got shape {o.shape}"
    )


def tilt_angles(orientation: ArrayLike | None, n: int | None = None) -> np.ndarray:
    """Tilt (rad) of each block from the nearest upright pose, shape (n,)."""
    if n is None:
        n = len(np.asarray(orientation)) if orientation is not None else 0
    return np.arccos(_uprightness(orientation, n))


def _speeds(speeds: ArrayLike | None, n: int) -> np.ndarray:
    if speeds is None:
        return np.zeros(n)
    s = np.asarray(speeds, dtype=float)
    if s.shape == (n,):
        return np.abs(s)
    if s.shape == (n, 3):
        return np.linalg.norm(s, axis=1)
    raise ValueError(f"speeds must have shape ({n},) or ({n}, 3), got {s.shape}")


def _positions(positions: ArrayLike, n: int | None = None) -> np.ndarray:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or (n is not None and p.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(n, 3)"
        raise ValueError(f"positions must have shape {want}, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions contain non-finite values")
    return p


def _check_grasped(grasped: int | None, n: int) -> None:
    if grasped is not None and not 0 <= grasped < n:
        raise ValueError(f"grasped={grasped} is not a block index 0..{n - 1}")


# ------------------------------------------------------------------------ relations
def off_table(
    positions: ArrayLike, geometry: Geometry = DEFAULT_GEOMETRY, grasped: int | None = None
) -> np.ndarray:
    """Per block: centre below the table top's resting height by more than ``z_tol``, or
    centre xy outside the table bounds.  The grasped block is never off the table."""
    p = _positions(positions)
    _check_grasped(grasped, len(p))
    lo, hi = np.asarray(geometry.table_xy_min), np.asarray(geometry.table_xy_max)
    outside = np.any((p[:, :2] < lo) | (p[:, :2] > hi), axis=1)
    fallen = p[:, 2] < geometry.rest_z - geometry.z_tol
    out = outside | fallen
    if grasped is not None:
        out[grasped] = False
    return out


def resting_on(
    positions: ArrayLike, geometry: Geometry = DEFAULT_GEOMETRY, grasped: int | None = None
) -> np.ndarray:
    """Per block, the index of the block it rests on, ``-1`` (table) or ``-2`` (neither).

    Purely positional (orientation and speed are not looked at); see the module docstring.
    """
    p = _positions(positions)
    n = len(p)
    _check_grasped(grasped, n)
    g = geometry
    off = off_table(p, g)
    level = np.maximum(0, np.rint((p[:, 2] - g.rest_z) / g.block_size))
    out = np.full(n, UNSUPPORTED, dtype=int)
    for i in range(n):
        if i == grasped or off[i]:
            continue
        dz = p[i, 2] - p[:, 2] - g.block_size  # vs each candidate lower block
        dxy = np.linalg.norm(p[i, :2] - p[:, :2], axis=1)
        ok = (np.abs(dz) <= g.z_tol) & (dxy <= g.xy_tol + g.xy_tol_per_level * level)
        ok[i] = False
        if np.any(ok):
            err = np.where(ok, np.hypot(dz, dxy), np.inf)
            out[i] = int(np.argmin(err))
        elif abs(p[i, 2] - g.rest_z) <= g.z_tol:
            out[i] = ON_TABLE
    return out


def _goal_codes(layout: Layout) -> np.ndarray:
    return np.array([ON_TABLE if s is None else s for s in layout.support], dtype=int)


@dataclass(frozen=True)
class _State:
    support: np.ndarray  # resting_on codes
    upright: np.ndarray  # bool
    at_rest: np.ndarray  # bool
    off_table: np.ndarray  # bool (False for the grasped block)
    grasped: int | None


def _state(
    layout: Layout,
    positions: ArrayLike,
    orientation: ArrayLike | None,
    speeds: ArrayLike | None,
    geometry: Geometry,
    grasped: int | None,
) -> _State:
    n = layout.num_blocks
    p = _positions(positions, n)
    _check_grasped(grasped, n)
    return _State(
        support=resting_on(p, geometry, grasped),
        upright=_uprightness(orientation, n) >= geometry.min_up,
        at_rest=_speeds(speeds, n) <= geometry.rest_speed,
        off_table=off_table(p, geometry, grasped),
        grasped=grasped,
    )


def _relation_ok(layout: Layout, st: _State) -> np.ndarray:
    """Per block: its goal relation holds (rests on its goal support, upright, at rest)."""
    return (st.support == _goal_codes(layout)) & st.upright & st.at_rest


def relations_hold(
    layout: Layout,
    positions: ArrayLike,
    orientation: ArrayLike | None = None,
    speeds: ArrayLike | None = None,
    geometry: Geometry = DEFAULT_GEOMETRY,
    grasped: int | None = None,
) -> bool:
    """True if every block rests on its goal support, upright and at rest (rule 1)."""
    st = _state(layout, positions, orientation, speeds, geometry, grasped)
    return bool(np.all(_relation_ok(layout, st)))


def _stages_completed(layout: Layout, st: _State) -> int:
    ok = _relation_ok(layout, st)
    goal = layout.support

    def chain_ok(i: int | None) -> bool:
        while i is not None:
            if not ok[i]:
                return False
            i = goal[i]
        return True

    done = 0
    for src, _tgt in layout.stages:
        if not chain_ok(src):  # src on tgt, tgt on its support, ... down to the table
            break
        done += 1
    return done


def stages_completed(
    layout: Layout,
    positions: ArrayLike,
    orientation: ArrayLike | None = None,
    speeds: ArrayLike | None = None,
    geometry: Geometry = DEFAULT_GEOMETRY,
    grasped: int | None = None,
) -> int:
    """How many of the layout's stages, in the demonstrator's order, are done.

    Stage ``(s, t)`` counts if ``s`` rests on ``t`` and every block of the chain below
    (``t``, its support, ... the tower bottom on the table) holds its goal relation; the
    count stops at the first stage that does not.
    """
    return _stages_completed(layout, _state(layout, positions, orientation, speeds, geometry,
                                            grasped))


# ------------------------------------------------------------------------ classification
@dataclass(frozen=True)
class Diagnosis:
    """The outcome and the per-block evidence behind it (block indices, sorted)."""

    outcome: Outcome
    timed_out: bool
    stages_completed: int
    support: tuple[int, ...]  # resting_on codes
    off_table: tuple[int, ...]
    knocked_over: tuple[int, ...]
    lodged: tuple[int, ...]
    wrong_support: tuple[int, ...]  # blocks resting on a block other than their goal

    @property
    def reasons(self) -> list[str]:
        """Human-readable evidence, e.g. ``['off table: c']``."""
        out = []
        for name in ("off_table", "knocked_over", "lodged", "wrong_support"):
            blocks = getattr(self, name)
            if blocks:
                letters = ", ".join(chr(ord("a") + i) for i in blocks)
                out.append(f"{name.replace('_', ' ')}: {letters}")
        return out


def _indices(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.flatnonzero(mask))


def diagnose(
    layout: Layout,
    positions: ArrayLike,
    orientation: ArrayLike | None = None,
    speeds: ArrayLike | None = None,
    geometry: Geometry = DEFAULT_GEOMETRY,
    timed_out: bool = True,
    grasped: int | None = None,
) -> Diagnosis:
    """Classify a final state (rules 1-4 of the module docstring) and keep the evidence."""
    st = _state(layout, positions, orientation, speeds, geometry, grasped)
    n = layout.num_blocks
    free = np.ones(n, dtype=bool)
    if grasped is not None:
        free[grasped] = False
    goal = _goal_codes(layout)
    off = st.off_table & free
    knocked = ~st.upright & free
    lodged = (st.support == UNSUPPORTED) & st.at_rest & free & ~off
    wrong = (st.support >= 0) & (st.support != goal) & free
    if np.all(_relation_ok(layout, st)):
        outcome = Outcome.SUCCESS
    elif np.any(off | knocked | lodged):
        outcome = Outcome.MANIPULATION_FAILURE
    elif np.any(wrong):
        outcome = Outcome.WRONG_MOVE
    else:
        outcome = Outcome.RECOVERABLE
    return Diagnosis(
        outcome=outcome,
        timed_out=bool(timed_out),
        stages_completed=_stages_completed(layout, st),
        support=tuple(int(s) for s in st.support),
        off_table=_indices(off),
        knocked_over=_indices(knocked),
        lodged=_indices(lodged),
        wrong_support=_indices(wrong),
    )


def classify(
    layout: Layout,
    positions: ArrayLike,
    orientation: ArrayLike | None = None,
    speeds: ArrayLike | None = None,
    geometry: Geometry = DEFAULT_GEOMETRY,
    timed_out: bool = True,
    grasped: int | None = None,
) -> Outcome:
    """The :class:`Outcome` of a finished episode's final state (see the module docstring)."""
    return diagnose(layout, positions, orientation, speeds, geometry, timed_out, grasped).outcome


# ------------------------------------------------------------------------ helpers
def goal_positions(
    layout: Layout,
    tower_xy: Sequence[Sequence[float]] | ArrayLike,
    geometry: Geometry = DEFAULT_GEOMETRY,
) -> np.ndarray:
    """Ideal block centres ``(n, 3)`` of the finished layout, tower ``t`` standing at
    ``tower_xy[t]`` (shape ``(num_towers, 2)``)."""
    xy = np.asarray(tower_xy, dtype=float)
    if xy.shape != (layout.num_towers, 2):
        raise ValueError(f"tower_xy must have shape ({layout.num_towers}, 2), got {xy.shape}")
    out = np.zeros((layout.num_blocks, 3))
    for b, (t, h) in enumerate(zip(layout.tower_of, layout.height_of, strict=True)):
        out[b, :2] = xy[t]
        out[b, 2] = geometry.rest_z + h * geometry.block_size
    return out
