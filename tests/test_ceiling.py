"""The learners' ceiling: the scripted demonstrator acting through each policy head's own action
representation must still stack (``osil.stacking.learning.ceiling``), and the discrete head's
grid is one definition (``network.ActionGrid``) that no label sits on a boundary of."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from osil.config import load_config
from osil.stacking.learning import ceiling
from osil.stacking.learning.network import ActionGrid, StackingNetConfig, head_representation
from osil.stacking.learning.runs import Run
from osil.stacking.methods import METHODS

STAGES = range(1, 9)
EPISODES_PER_STAGE = 100  # a 95% Wilson interval of [96.3, 100]% at 100 / 100
MIN_SUCCESS = 0.98


def _heads(scale: str) -> dict[str, StackingNetConfig]:
    """The distinct action representations of every method a preset can train, by name."""
    cfg = load_config("stacking", scale)
    out = {}
    for m in METHODS:
        nc = Run.of(cfg).net_config(m)
        key = nc.action_head if nc.action_head == "continuous" else f"discrete {nc.bins}"
        out.setdefault(f"{key}, grip {nc.grip_loss}", nc)
    return out


HEADS = _heads("small")


def test_the_grid_is_evenly_spaced_with_an_exact_zero_and_rounds_to_the_nearest_point():
    grid = ActionGrid((15, 7, 4, 2), (-1.0,) * 4, (1.0,) * 4)
    c = grid.centers()
    assert c.shape == (4, 15)
    np.testing.assert_allclose(c[0], np.linspace(-1, 1, 15), atol=1e-7)
    assert c[0, 7] == 0 and c[1, 3] == 0  # odd counts hold still exactly
    assert c[3, :2].tolist() == [-1.0, 1.0] and (c[3, 2:] == 0).all()  # padded
    a = torch.tensor([[0.07, 0.1, -1.5, 0.2], [-0.08, -0.4, 0.34, -0.01]])
    assert grid.to_bins(a).tolist() == [[7, 3, 0, 1], [6, 2, 2, 0]]  # beyond the ends: clipped
    rep = grid.represent(a.numpy())
    np.testing.assert_allclose(rep, [[0.0, 0.0, -1.0, 1.0], [-1 / 7, -1 / 3, 1 / 3, -1.0]],
                               atol=1e-6)
    np.testing.assert_allclose(grid.boundaries(1), [-5 / 6, -0.5, -1 / 6, 1 / 6, 0.5, 5 / 6])
    # a label halfway between two points is a tie, broken to the even index
    five = ActionGrid((5,) * 4, (-1.0,) * 4, (1.0,) * 4)  # points -1, -0.5, 0, 0.5, 1
    assert five.to_bins(torch.tensor([[0.25, -0.25, 0.75, -0.75]])).tolist() == [[2, 2, 4, 0]]
    with pytest.raises(ValueError, match="at least 2 bins"):
        ActionGrid((15, 1, 15, 2), (-1.0,) * 4, (1.0,) * 4)


def test_each_head_represents_a_label_by_what_it_can_output():
    a = np.array([[0.07, -1.4, 0.55, 0.3], [0.2, 0.0, -0.02, -0.6]], np.float32)
    discrete = head_representation(StackingNetConfig(bins=(15, 15, 15, 2)))(a)
    np.testing.assert_allclose(discrete, [[0.0, -1.0, 4 / 7, 1.0], [1 / 7, 0.0, 0.0, -1.0]],
                               atol=1e-6)
    l2 = head_representation(StackingNetConfig(action_head="continuous"))(a)
    np.testing.assert_array_equal(l2, np.clip(a, -1, 1))  # the label itself, within bounds
    logistic = head_representation(StackingNetConfig(action_head="continuous",
                                                     grip_loss="logistic"))(a)
    assert logistic[:, 3].tolist() == [1.0, -1.0] and logistic[0, 1] == -1.0


def test_the_network_bins_its_targets_on_the_grid_it_acts_with():
    from osil.stacking.learning.network import StackingPolicyNet

    net = StackingPolicyNet(HEADS[next(k for k in HEADS if k.startswith("discrete"))])
    a = torch.rand(64, 4) * 2 - 1
    idx = net.action_to_bins(a)  # (B, A): the cross-entropy's targets
    back = net.bin_centers.gather(1, idx.t()).t()  # the actions those bins act as
    np.testing.assert_allclose(back.numpy(), net.grid.represent(a.numpy()), atol=1e-7)


def _labels(layouts, episodes: int) -> np.ndarray:
    """The collection's noise-free labels (T, 4) of ``episodes`` noisy demonstrations each."""
    from osil.stacking.data.dataset import Labelling
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    out = []
    for lay in layouts:
        for e in range(episodes):
            rng = np.random.default_rng(e)
            env = load(lay, seed=e)
            labelled = Labelling(ScriptedPolicy.for_env(env, noise_std=0.1, rng=rng))
            run_episode(env, labelled, rng)
            out.append(np.stack(labelled.labels))
    return np.concatenate(out)


@pytest.mark.slow
@pytest.mark.parametrize("head", [k for k in HEADS if k.startswith("discrete")])
def test_no_label_the_demonstrator_repeats_sits_on_a_bin_boundary(head):
    labels = _labels(["ab cd", "abc", "a bcd"], 2)  # (T, 4), every phase of the demonstrator
    grid = ActionGrid.of(HEADS[head])
    for dim in range(3):  # the motion; the grip label is +-1
        values, counts = np.unique(labels[:, dim], return_counts=True)
        constants = values[counts >= 3]  # the rule's own values (creep, hold, full speed)
        assert len(constants) >= 3, constants
        gap = np.abs(constants[:, None] - grid.boundaries(dim)[None]).min()
        assert gap > 1e-3, f"dimension {dim}: a repeated label within {gap:.2g} of a boundary"
        # any label at all: none exactly on one
        assert np.abs(values[:, None] - grid.boundaries(dim)[None]).min() > 1e-6


@pytest.mark.slow
def test_the_old_eleven_bin_grid_stalls_the_demonstrator():
    # the measurement behind the default grid, cheaply: 11 points per axis (6 mm steps against
    # a 5 mm grasp disc) round the last approach to "stay"
    df = ceiling.ceiling_episodes(StackingNetConfig(bins=(11, 11, 11, 2)), (1, 2, 3), 8,
                                  workers=2)
    assert len(df) == 24 and df["success"].mean() < 0.9, df["success"].mean()


@pytest.mark.slow
@pytest.mark.parametrize("head", list(HEADS))
def test_the_demonstrator_through_every_head_still_stacks(head):
    df = ceiling.ceiling_episodes(HEADS[head], STAGES, EPISODES_PER_STAGE, workers=2)
    by = ceiling.success_by_stages(df)
    assert by["episodes"].tolist() == [EPISODES_PER_STAGE] * len(STAGES)
    low = by[by["success"] < MIN_SUCCESS]
    assert low.empty, f"{head}: the demonstrator through the head fails at\n{low}"


def test_ceiling_episodes_depend_on_seed_layout_and_index_alone():
    nc = StackingNetConfig(bins=(15, 15, 15, 2))
    one = ceiling.ceiling_episodes(nc, (1,), 3, workers=1)
    two = ceiling.ceiling_episodes(nc, (1,), 3, workers=2)
    assert one.equals(two) and len(one) == 3
    assert one["layout"].tolist() == ceiling.ceiling_layouts(1)[:3]
    with pytest.raises(ValueError, match="no layout"):
        ceiling.ceiling_episodes(nc, (12,), 3)
    with pytest.raises(ValueError, match="episodes_per_stage"):
        ceiling.ceiling_episodes(nc, (1,), 0)
