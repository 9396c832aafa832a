"""Tests of osil.stacking.world.outcomes: support relation, stages and appendix-B.4 classes."""

from __future__ import annotations

import numpy as np
import pytest

from osil.stacking.world.layouts import Layout
from osil.stacking.world.outcomes import (
    DEFAULT_GEOMETRY,
    ON_TABLE,
    UNSUPPORTED,
    Geometry,
    Outcome,
    classify,
    diagnose,
    goal_positions,
    off_table,
    relations_hold,
    resting_on,
    stages_completed,
    tilt_angles,
    up_alignment,
)

G = DEFAULT_GEOMETRY
S = G.block_size
EPS = 1e-6
AB_CDE = Layout.parse("ab cde")  # a=0 on b=1; c=2 on d=3 on e=4
TOWERS = [(1.20, 0.60), (1.40, 0.90)]  # tower bases, well inside the table
SPOTS = [(1.10, 1.00), (1.25, 1.00), (1.50, 0.50), (1.50, 0.75), (1.30, 0.45)]  # free spots


def on_table(xy):
    return [xy[0], xy[1], G.rest_z]


def on_top(pos, lower, dx=0.0, dy=0.0, dz=0.0):
    x, y, z = pos[lower]
    return [x + dx, y + dy, z + S + dz]


def quat_x(angle):
    """Rotation by ``angle`` about the world x axis, [w, x, y, z]."""
    return [np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0]


def finished():
    return goal_positions(AB_CDE, TOWERS)


# ---------------------------------------------------------------- orientation inputs
def test_up_alignment_values():
    q = np.array([
        [1, 0, 0, 0],  # identity
        quat_x(np.pi / 2),  # lying on another face: still upright
        quat_x(np.pi / 4),  # balanced on an edge
        [np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)],  # yaw only
        [2, 0, 0, 0],  # not normalised
    ])
    up = up_alignment(q)
    np.testing.assert_allclose(up, [1, 1, np.cos(np.pi / 4), 1, 1], atol=1e-12)
    # corner up: the body diagonal (1, 1, 1)/sqrt(3) rotated onto world z
    axis = np.cross([1, 1, 1] / np.sqrt(3), [0, 0, 1])
    angle = np.arccos(1 / np.sqrt(3))
    axis = axis / np.linalg.norm(axis)
    corner = [np.cos(angle / 2), *(np.sin(angle / 2) * axis)]
    np.testing.assert_allclose(up_alignment([corner]), [1 / np.sqrt(3)], atol=1e-12)


def test_orientation_forms_agree():
    angle = 0.2
    q = np.array([quat_x(angle), [1, 0, 0, 0]])
    c, s = np.cos(angle), np.sin(angle)
    mats = np.array([[[1, 0, 0], [0, c, -s], [0, s, c]], np.eye(3)])
    expected = [angle, 0.0]
    np.testing.assert_allclose(tilt_angles(q), expected, atol=1e-9)
    np.testing.assert_allclose(tilt_angles(mats), expected, atol=1e-9)
    np.testing.assert_allclose(tilt_angles(mats.reshape(2, 9)), expected, atol=1e-9)
    np.testing.assert_allclose(tilt_angles([c, 1.0]), expected, atol=1e-9)


# ---------------------------------------------------------------- support relation
def test_resting_on_codes():
    pos = np.array([
        on_table(SPOTS[0]),  # 0: table
        on_table(SPOTS[1]),  # 1: table
        [1.25, 1.00, G.rest_z + S],  # 2: on block 1
        [1.40, 0.70, G.rest_z + 0.5 * S],  # 3: half a block up, touching nothing
        [1.30, 0.60, G.rest_z],  # 4: grasped (at table height, still not "on" it)
        [1.80, 0.60, G.rest_z],  # 5: beyond the table's x bounds
        [1.30, 0.80, G.table_z - 0.3],  # 6: on the floor
    ])
    codes = resting_on(pos, G, grasped=4)
    assert codes.tolist() == [ON_TABLE, ON_TABLE, 1, UNSUPPORTED, UNSUPPORTED, UNSUPPORTED,
                              UNSUPPORTED]
    assert off_table(pos, G, grasped=4).tolist() == [False] * 5 + [True, True]


def test_goal_positions_hold():
    pos = finished()
    assert resting_on(pos).tolist() == [1, ON_TABLE, 3, 4, ON_TABLE]
    np.testing.assert_allclose(pos[2], [1.40, 0.90, G.rest_z + 2 * S])
    assert relations_hold(AB_CDE, pos)


# ---------------------------------------------------------------- the four classes
@pytest.mark.parametrize("timed_out", [False, True])
def test_success(timed_out):
    pos = finished()
    yawed = [np.cos(0.3), 0, 0, np.sin(0.3)]
    quats = [[1, 0, 0, 0], quat_x(np.pi / 2), yawed, [1, 0, 0, 0], quat_x(-np.pi / 2)]
    assert classify(AB_CDE, pos, quats, np.zeros(5), G, timed_out) is Outcome.SUCCESS
    d = diagnose(AB_CDE, pos, quats, timed_out=timed_out)
    assert d.stages_completed == 3 and d.reasons == [] and d.timed_out is timed_out
    assert Outcome.SUCCESS.value == "success"


def test_success_needs_rest_upright_and_release():
    pos = finished()
    moving = np.zeros((5, 3))
    moving[0] = [0.0, 0.1, 0.0]  # still sliding on b
    assert not relations_hold(AB_CDE, pos, speeds=moving)
    assert classify(AB_CDE, pos, None, moving) is Outcome.RECOVERABLE
    # still holding a on b: not a success, but nothing is wrong either
    assert classify(AB_CDE, pos, grasped=0) is Outcome.RECOVERABLE


def test_knocked_over_block_is_manipulation_failure():
    pos = finished()
    pos[0] = on_table(SPOTS[0])  # a on the table, tilted over an edge / leaning
    quats = np.tile([1.0, 0, 0, 0], (5, 1))
    quats[0] = quat_x(0.5)
    d = diagnose(AB_CDE, pos, quats)
    assert d.outcome is Outcome.MANIPULATION_FAILURE
    assert d.knocked_over == (0,) and d.reasons == ["knocked over: a"]


@pytest.mark.parametrize(
    "where",
    [
        [1.30, 0.75, DEFAULT_GEOMETRY.table_z - 0.3],  # fell to the floor
        [1.60, 0.75, DEFAULT_GEOMETRY.rest_z],  # centre beyond the table edge
    ],
)
def test_block_off_table_is_manipulation_failure(where):
    pos = finished()
    pos[1] = where  # b gone, a falls with it
    pos[0] = [where[0], where[1], where[2] + S]
    d = diagnose(AB_CDE, pos)
    assert d.outcome is Outcome.MANIPULATION_FAILURE
    assert d.off_table == (0, 1)


def test_lodged_block_is_manipulation_failure_unless_moving():
    pos = finished()
    # a leans against the cde tower, half a block up, at rest
    pos[0] = [TOWERS[1][0] + 0.9 * S, TOWERS[1][1], G.rest_z + 0.5 * S]
    d = diagnose(AB_CDE, pos)
    assert d.outcome is Outcome.MANIPULATION_FAILURE and d.lodged == (0,)
    # the same position while falling (after a release) is not judged
    speeds = np.zeros(5)
    speeds[0] = 0.3
    assert classify(AB_CDE, pos, None, speeds) is Outcome.RECOVERABLE


def test_wrong_move():
    pos = finished()
    pos[0] = on_top(pos, 2)  # a on c instead of on b
    d = diagnose(AB_CDE, pos)
    assert d.outcome is Outcome.WRONG_MOVE
    assert d.wrong_support == (0,)
    assert d.support == (2, ON_TABLE, 3, 4, ON_TABLE)
    assert d.stages_completed == 0  # the first stage (a on b) is not done


def test_wrong_support_below_correct_pair():
    lay = Layout.parse("abc d")  # c must stand on the table
    pos = np.zeros((4, 3))
    pos[3] = on_table(SPOTS[0])
    pos[2] = on_top(pos, 3)  # c on d: wrong
    pos[1] = on_top(pos, 2)  # b on c: right pair, wrong chain
    pos[0] = on_top(pos, 1)
    d = diagnose(lay, pos)
    assert d.outcome is Outcome.WRONG_MOVE and d.wrong_support == (2,)
    assert d.stages_completed == 0


def test_recoverable_unfinished():
    pos = finished()
    pos[2] = on_table(SPOTS[2])  # c not stacked yet
    d = diagnose(AB_CDE, pos, timed_out=True)
    assert d.outcome is Outcome.RECOVERABLE and d.reasons == []
    assert d.stages_completed == 2  # (a,b) and (d,e) done, (c,d) missing


def test_correct_pair_out_of_order_is_recoverable():
    lay = Layout.parse("abc")
    pos = np.array([[0, 0, 0], on_table(SPOTS[0]), on_table(SPOTS[1])], dtype=float)
    pos[0] = on_top(pos, 1)  # a on b, but b is still on the table instead of on c
    assert classify(lay, pos) is Outcome.RECOVERABLE
    assert stages_completed(lay, pos) == 0


def test_grasped_block_is_exempt_from_failure_checks():
    pos = finished()
    pos[0] = [1.60, 0.60, G.rest_z + 0.2]  # carried beyond the table edge, tilted
    quats = np.tile([1.0, 0, 0, 0], (5, 1))
    quats[0] = quat_x(0.6)
    assert classify(AB_CDE, pos, quats, grasped=0) is Outcome.RECOVERABLE
    assert classify(AB_CDE, pos, quats) is Outcome.MANIPULATION_FAILURE


def test_not_timed_out_uses_same_rules():
    pos = finished()
    pos[2] = on_table(SPOTS[2])
    assert classify(AB_CDE, pos, timed_out=False) is Outcome.RECOVERABLE


# ---------------------------------------------------------------- precedence
def test_precedence_wrong_move_plus_knocked_over_is_manipulation_failure():
    pos = finished()
    pos[0] = on_top(pos, 2)  # wrong move: a on c
    pos[1] = on_table(SPOTS[3])  # b moved away and ...
    quats = np.tile([1.0, 0, 0, 0], (5, 1))
    quats[1] = quat_x(0.7)  # ... knocked over
    d = diagnose(AB_CDE, pos, quats)
    assert d.wrong_support == (0,) and d.knocked_over == (1,)
    assert d.outcome is Outcome.MANIPULATION_FAILURE


def test_precedence_wrong_move_plus_off_table_is_manipulation_failure():
    pos = finished()
    pos[0] = on_top(pos, 2)
    pos[1] = [1.30, 0.75, G.table_z - 0.3]
    assert classify(AB_CDE, pos) is Outcome.MANIPULATION_FAILURE


def test_success_regardless_of_timeout():
    # success is checked first: a finished layout is a success even if timed out
    assert classify(AB_CDE, finished(), timed_out=True) is Outcome.SUCCESS


# ---------------------------------------------------------------- stages_completed
def test_stages_completed_partial_single_tower():
    lay = Layout.parse("abcd")  # stages (c,d), (b,c), (a,b)
    pos = np.zeros((4, 3))
    for k, spot in enumerate(SPOTS[:4]):
        pos[k] = on_table(spot)
    assert stages_completed(lay, pos) == 0
    pos[2] = on_top(pos, 3)
    assert stages_completed(lay, pos) == 1
    pos[1] = on_top(pos, 2)
    assert stages_completed(lay, pos) == 2
    pos[0] = on_top(pos, 1)
    assert stages_completed(lay, pos) == 3
    # the bottom sliding away breaks every stage above it
    speeds = np.array([0, 0, 0, 0.1])
    assert stages_completed(lay, pos, speeds=speeds) == 0
    # the top block tilted breaks only the last stage
    assert stages_completed(lay, pos, [np.cos(0.4), 1, 1, 1]) == 2


def test_stages_completed_counts_prefix_only():
    pos = finished()
    pos[0] = on_table(SPOTS[0])  # first stage (a,b) undone, the rest done
    assert stages_completed(AB_CDE, pos) == 0


# ---------------------------------------------------------------- tolerance edges
def _ab_with_a(dx=0.0, dz=0.0):
    lay = Layout.parse("ab")
    pos = np.array([[0, 0, 0], on_table(SPOTS[0])], dtype=float)
    pos[0] = on_top(pos, 1, dx=dx, dz=dz)
    return lay, pos


def test_xy_tolerance_edge():
    lay, pos = _ab_with_a(dx=G.xy_tol - EPS)
    assert classify(lay, pos) is Outcome.SUCCESS
    lay, pos = _ab_with_a(dx=G.xy_tol + EPS)
    assert resting_on(pos)[0] == UNSUPPORTED
    assert classify(lay, pos) is Outcome.MANIPULATION_FAILURE  # perched off-centre


@pytest.mark.parametrize("sign", [1, -1])
def test_z_tolerance_edge(sign):
    lay, pos = _ab_with_a(dz=sign * (G.z_tol - EPS))
    assert classify(lay, pos) is Outcome.SUCCESS
    lay, pos = _ab_with_a(dz=sign * (G.z_tol + EPS))
    assert resting_on(pos)[0] == UNSUPPORTED
    assert classify(lay, pos) is Outcome.MANIPULATION_FAILURE
    assert classify(lay, pos, speeds=[0.1, 0.0]) is Outcome.RECOVERABLE  # still settling


def test_table_z_tolerance_edge():
    pos = np.array([on_table(SPOTS[0]), on_table(SPOTS[1])])
    pos[0, 2] = G.rest_z - G.z_tol + EPS
    assert resting_on(pos)[0] == ON_TABLE and not off_table(pos)[0]
    pos[0, 2] = G.rest_z - G.z_tol - EPS
    assert resting_on(pos)[0] == UNSUPPORTED and off_table(pos)[0]


def test_tilt_tolerance_edge():
    lay, pos = _ab_with_a()
    assert classify(lay, pos, [np.cos(G.tilt_tol - EPS), 1.0]) is Outcome.SUCCESS
    assert classify(lay, pos, [np.cos(G.tilt_tol + EPS), 1.0]) is Outcome.MANIPULATION_FAILURE
    q_in = [quat_x(G.tilt_tol - 1e-4), [1, 0, 0, 0]]
    q_out = [quat_x(G.tilt_tol + 1e-4), [1, 0, 0, 0]]
    assert classify(lay, pos, q_in) is Outcome.SUCCESS
    assert classify(lay, pos, q_out) is Outcome.MANIPULATION_FAILURE


def test_rest_speed_edge():
    lay, pos = _ab_with_a()
    assert classify(lay, pos, None, [G.rest_speed, 0.0]) is Outcome.SUCCESS
    assert classify(lay, pos, None, [G.rest_speed + EPS, 0.0]) is Outcome.RECOVERABLE


def test_table_bounds_edge():
    pos = np.array([on_table(SPOTS[0]), on_table(SPOTS[1])])
    pos[0, 0] = G.table_xy_max[0]
    pos[1, 1] = G.table_xy_min[1]
    assert not off_table(pos).any()
    pos[0, 0] += EPS
    pos[1, 1] -= EPS
    assert off_table(pos).tolist() == [True, True]


def test_xy_tolerance_grows_with_level():
    lay = Layout.parse("abc")
    pos = np.zeros((3, 3))
    pos[2] = on_table(SPOTS[0])
    pos[1] = on_top(pos, 2)  # level 1
    pos[0] = on_top(pos, 1, dx=G.xy_tol + 0.005)  # on a level-1 block, 5 mm beyond xy_tol
    assert classify(lay, pos) is Outcome.MANIPULATION_FAILURE
    loose = Geometry(xy_tol_per_level=0.006)
    assert classify(lay, pos, geometry=loose) is Outcome.SUCCESS
    # the bottom pair (lower block at level 0) gets no extra slack
    pos2 = pos.copy()
    pos2[1] = on_top(pos2, 2, dx=G.xy_tol + 0.005)
    pos2[0] = on_top(pos2, 1)
    assert resting_on(pos2, loose)[1] == UNSUPPORTED


# ---------------------------------------------------------------- geometry and inputs
def test_geometry_validation_and_scaling():
    g = Geometry.from_block_size(0.04, table_z=0.0)
    assert g.xy_tol == pytest.approx(0.02) and g.z_tol == pytest.approx(0.008)
    assert g.rest_z == pytest.approx(0.02)
    assert G.min_up == pytest.approx(np.cos(G.tilt_tol))
    with pytest.raises(ValueError):
        Geometry(block_size=0.0)
    with pytest.raises(ValueError):
        Geometry(z_tol=0.03)
    with pytest.raises(ValueError):
        Geometry(table_xy_min=(1.0, 1.0), table_xy_max=(0.5, 2.0))
    with pytest.raises(ValueError):
        Geometry(tilt_tol=-0.1)


def test_input_validation():
    pos = finished()
    with pytest.raises(ValueError):
        classify(AB_CDE, pos[:4])
    with pytest.raises(ValueError):
        classify(AB_CDE, pos, np.ones((5, 2)))
    with pytest.raises(ValueError):
        classify(AB_CDE, pos, None, np.zeros((5, 2)))
    with pytest.raises(ValueError):
        classify(AB_CDE, pos, grasped=5)
    bad = pos.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError):
        classify(AB_CDE, bad)
