"""The stacking network's numbers, pinned: training losses and greedy actions of this
implementation, saved once as a fixture (``tests/fixtures/stacking_network_reference.json``),
so that a faster implementation of the same network can be shown to compute the same thing.

Inputs are synthetic demonstrations of mixed lengths and block counts (what a `small` batch
mixes), drawn from fixed seeds; the networks are the `bc` networks of the `small` and `paper`
presets (`small`'s with both heads). Tolerances: the first training loss to 2e-6 relative
(:data:`LOSS_RTOL`), the next five to 1e-4 (:data:`LATER_LOSS_RTOL`), l2-head actions to 1e-5
after the six steps, discrete-head greedy bins exactly.

The fixture holds the outputs of the reference implementation
(``network.reference_implementation()``, the plain torch composition; the test checks that
it still reproduces them) and the test compares the fused implementation against it:
float32 rounding (``tanh`` as ``2 sigmoid(2x) - 1``, reordered sums) moves the first loss by
~1e-7. Adamax's first steps are sign-like (a step moves every parameter by about the learning
rate, whatever the gradient's size), so a near-zero gradient element whose sign the rounding
flips moves its parameter by a whole step: measured, the later losses move by up to 3.4e-5
(the paper network) and l2 actions by 1.4e-6; one output bias moved by 0.05 moves the first
loss by 2e-5, ten times its tolerance (:func:`test_the_reference_sees_a_changed_network`).

Regenerate the fixture only when the network itself is meant to change (not for a speed-up):
``python tests/test_network_reference.py --write``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from osil.data.hdf5 import StoredDemo

FIXTURE = Path(__file__).parent / "fixtures" / "stacking_network_reference.json"
CASES = {  # name -> (scale of the stacking preset whose "bc" network it is, action head)
    "small_discrete": ("small", "discrete"),
    "small_continuous": ("small", "continuous"),
    "paper_discrete": ("paper", "discrete"),
}
STEPS = 6
# The first training loss agrees to this relative tolerance: float32 sums reordered by another
# kernel move it by ~1e-7 relative; a real change to the network moves it by far more.
LOSS_RTOL = 2e-6
# The later ones: after Adamax's sign-like first steps (see the module docstring)
LATER_LOSS_RTOL = 1e-4
L2_ACTION_ATOL = 1e-5


def _demos(seed: int = 0) -> dict[str, list[StoredDemo]]:
    """Two demonstrations per task for six tasks of 2-6 blocks and 40-160 steps."""
    rng = np.random.default_rng(seed)
    out = {}
    for t, (blocks, steps, stages) in enumerate([(2, 40, 1), (3, 70, 2), (4, 90, 2),
                                                 (4, 110, 3), (6, 140, 4), (6, 160, 5)]):
        demos = []
        for _ in range(2):
            T = steps + int(rng.integers(0, 20))
            ends = np.sort(rng.choice(np.arange(5, T - 1), stages - 1, replace=False))
            demos.append(StoredDemo(
                obs={"block_rel": (rng.normal(size=(T + 1, blocks, 3)) * 0.1).astype(np.float32),
                     "gripper_state": rng.uniform(-1, 1, size=(T + 1, 2)).astype(np.float32)},
                actions=rng.uniform(-1, 1, size=(T, 4)).astype(np.float32),
                extras={"actions_clean": rng.uniform(-1, 1, size=(T, 4)).astype(np.float32),
                        "stage_ends": np.append(ends, T).astype(np.int64)},
                attrs={}))
        out[f"task{t}"] = demos
    return out


def _net(case: tuple[str, str], demos) -> torch.nn.Module:
    import dataclasses

    from osil.config import load_config
    from osil.stacking.learning.policy import build_net
    from osil.stacking.learning.runs import Run

    scale, head = case
    config = Run.of(load_config("stacking", scale)).net_config("bc")
    return build_net(dataclasses.replace(config, action_head=head), demos, seed=0,
                     batch_tasks=4, pairs_per_demo=4)


def reference_outputs() -> dict:
    """What the fixture holds: per case, the training losses of :data:`STEPS` Adamax steps on
    mixed-length batches, then the greedy actions of the trained network (10-copy ensemble,
    one demonstration per slot) on 12 observations."""
    from osil.nn import set_torch_threads
    from osil.stacking.learning.policy import LearnedPolicy, PairSampler, loss_fn, make_batch_fn

    set_torch_threads(1)
    demos = _demos()
    out = {}
    for name, case in CASES.items():
        torch.manual_seed(0)
        net = _net(case, demos)
        sampler = PairSampler(demos, batch_tasks=4, pairs_per_demo=4)
        batch_fn = make_batch_fn(sampler)
        rng = np.random.default_rng(1)
        opt = torch.optim.Adamax(net.parameters(), lr=1e-3, foreach=True)
        losses = []
        for _ in range(STEPS):
            net.train()
            loss = loss_fn(net, batch_fn(rng))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        conds = [d for ds in demos.values() for d in ds]  # 12 slots, 2-6 blocks
        policy = LearnedPolicy(net.eval(), conds, copies=10, seed=3)
        obs = [{"block_rel": d.obs["block_rel"][5], "gripper_state": d.obs["gripper_state"][5]}
               for d in conds]
        actions = policy.act(obs)  # (12, 4) one batched pass
        out[name] = {"losses": losses, "actions": np.asarray(actions, np.float64).tolist()}
    return out


@pytest.fixture(scope="module")
def computed() -> dict:
    return reference_outputs()


def _assert_losses_agree(got, want):
    np.testing.assert_allclose(got[0], want[0], rtol=LOSS_RTOL, atol=0)
    np.testing.assert_allclose(got[1:], want[1:], rtol=LATER_LOSS_RTOL, atol=0)


def _assert_actions_agree(got, want, head: str):
    got, want = np.asarray(got), np.asarray(want)
    if head == "discrete":
        np.testing.assert_array_equal(got, want)  # bin centres: a changed bin is a changed act
    else:
        np.testing.assert_allclose(got, want, rtol=0, atol=L2_ACTION_ATOL)


@pytest.mark.parametrize("case", list(CASES))
def test_training_losses_equal_the_reference(computed, case):
    _assert_losses_agree(computed[case]["losses"], json.loads(FIXTURE.read_text())[case]["losses"])


@pytest.mark.parametrize("case", list(CASES))
def test_greedy_actions_equal_the_reference(computed, case):
    _assert_actions_agree(computed[case]["actions"],
                          json.loads(FIXTURE.read_text())[case]["actions"], CASES[case][1])


def test_the_reference_implementation_still_gives_the_fixture():
    """The kept reference path (what the benchmarks time as "before") reproduces the saved
    outputs: the fixture and the reference describe one implementation. Bit for bit on the CPU
    that wrote the fixture; on another, whose BLAS kernels sum in another order (seen: the first
    losses 1.6e-7 relative apart on an AVX-512 machine), within the tolerances the fused
    implementation is held to."""
    from osil.stacking.learning.network import reference_implementation

    with reference_implementation():
        ref = reference_outputs()
    want = json.loads(FIXTURE.read_text())
    for case in CASES:
        _assert_losses_agree(ref[case]["losses"], want[case]["losses"])
        _assert_actions_agree(ref[case]["actions"], want[case]["actions"], CASES[case][1])


def test_the_reference_sees_a_changed_network(computed):
    """The fixture would catch a network that computes something else: the same network with
    one output logit's bias moved by 0.05 gives a first loss beyond the tolerance (and the
    unchanged one gives the reference's)."""
    from osil.stacking.learning.policy import PairSampler, loss_fn, make_batch_fn

    demos = _demos()
    want = json.loads(FIXTURE.read_text())["small_discrete"]["losses"][0]
    losses = []
    for shift in (0.0, 0.05):
        torch.manual_seed(0)
        net = _net(CASES["small_discrete"], demos)
        bias = [p for name, p in net.named_parameters() if name.endswith("bias")][-1]
        with torch.no_grad():
            bias[0] += shift  # one bin of the first action dimension
        batch = make_batch_fn(PairSampler(demos, 4, 4))(np.random.default_rng(1))
        losses.append(float(loss_fn(net.train(), batch).detach()))
    assert abs(losses[0] - want) <= LOSS_RTOL * abs(want)
    assert abs(losses[1] - want) > LOSS_RTOL * abs(want)


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_network_reference.py --write  (rewrites the fixture "
                 "from the reference implementation; only when the network is meant to change)")
    from osil.stacking.learning.network import reference_implementation

    FIXTURE.parent.mkdir(exist_ok=True)
    with reference_implementation():
        FIXTURE.write_text(json.dumps(reference_outputs(), indent=1) + "\n")
    print(f"wrote {FIXTURE}")
