"""DAgger for block stacking (section 3.3, appendix B.5).

One round: roll the current policy out on the training tasks (round r executes the scripted
labeller's action instead of the policy's at each step with probability ``dagger_beta ** r``:
DAgger's mixture policy, Ross et al. 2011), each episode conditioned on a
training demonstration of its task; label every visited state with the scripted demonstrator's
noise-free action (``ScriptedPolicy.act`` with ``LABEL_PARAMS``, the rule the datasets' labels
follow; computed from the observation alone);
store each rollout as a :class:`~osil.data.hdf5.StoredDemo` of that task (``actions`` = what
the policy did, ``extras["actions_clean"]`` = the labels, the regression target); aggregate them
with the earlier rounds' and retrain. Rollouts only ever serve as observation-action pairs: the
policy keeps conditioning on expert demonstrations (:class:`.policy.PairSampler` ``extra``).

Each distinct visited state is kept once (:func:`distinct_steps`): a policy that stalls repeats
one state for the rest of the episode (measured: 87 of 240 round-1 rollouts timed out, most of
their ~100 remaining steps in one state a centimetre beside the grasp point, labelled "lift").
Aggregated as they are, those copies made ~5% of all training pairs one point right next to the
expert's "close the gripper" states, and the stage-wise success of the Snapshot policy fell from
78% to 25% in one round (n = 60 each). Once per distinct state is the set DAgger means.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from osil.data.hdf5 import StoredDemo
from osil.stacking.learning.evaluation import NetSpec, make_episodes, run_episodes_in_parts

# A new state: some block moved by 1 mm relative to the gripper, the fingers by 1 mm, or the
# grip command flipped (the network's inputs; mm is below what the policy resolves anyway).
_MIN_STATE_CHANGE = 1e-3


def distinct_steps(observations: Mapping[str, np.ndarray], num_steps: int,
                   tol: float = _MIN_STATE_CHANGE) -> np.ndarray:
    """Indices of the steps ``0..num_steps-1`` whose state (``block_rel``, ``gripper_state``)
    differs by more than ``tol`` (max abs) from the last kept step; step 0 is always kept."""
    rel = np.asarray(observations["block_rel"][:num_steps], np.float64)  # (T, N, 3)
    grip = np.asarray(observations["gripper_state"][:num_steps], np.float64)  # (T, 2)
    keep, last = [0], 0
    for t in range(1, num_steps):
        if (np.abs(rel[t] - rel[last]).max() > tol or np.abs(grip[t] - grip[last]).max() > tol):
            keep.append(t)
            last = t
    return np.asarray(keep, np.int64)


def rollout_to_demo(row: dict) -> StoredDemo:
    """A recorded episode row (``run_lockstep(record=True)``) as a labelled StoredDemo of its
    distinct states (:func:`distinct_steps`; ``obs`` keeps its final frame after them)."""
    tr = row["trajectory"]
    T = len(tr["actions"])
    keep = distinct_steps(tr["observations"], T)
    labels = np.asarray(tr["labels"])[keep]
    ends = row.get("stage_ends") or []
    return StoredDemo(
        obs={k: np.asarray(v, np.float32)[np.append(keep, T)]
             for k, v in tr["observations"].items()},
        actions=np.asarray(tr["actions"], np.float32)[keep],
        extras={
            "actions_clean": labels.astype(np.float32),
            "stage_ends": np.asarray(ends, np.int32),
        },
        attrs={"layout": row["layout"], "outcome": row["outcome"],
               "success": bool(row["success"]), "source": "dagger", "seed": int(row["seed"]),
               "steps_visited": T},
    )


def rows_to_demos(rows: Sequence[dict]) -> dict[str, list[StoredDemo]]:
    out: dict[str, list[StoredDemo]] = {}
    for r in rows:
        if r["steps"] > 0:
            out.setdefault(r["task"], []).append(rollout_to_demo(r))
    return out


def collect_rollouts(
    net,
    demos: Mapping[str, Sequence[StoredDemo]],
    episodes_per_task: int,
    seed: int,
    *,
    copies: int = 10,
    workers: int = 1,
    batch_envs: int = 16,
    start_stages: str | int = 0,
    labeller=None,
    expert_beta: float = 0.0,
    parts_dir=None,
    steps_per_stage: int | None = None,
) -> tuple[dict[str, list[StoredDemo]], list[dict]]:
    """Roll ``net`` out (greedy, ``copies`` ensemble) on the tasks of ``demos``, conditioned on
    those demonstrations; return the labelled rollouts per task and the episode rows (without
    trajectories). ``start_stages="all"``: also from every stage start, one stage each.
    ``labeller``: ``DemoParams`` of the labelling demonstrator (default ``LABEL_PARAMS``).
    ``expert_beta``: probability that a rollout step executes the labeller's action instead of
    the policy's (the mixture policy of DAgger; 0: the policy alone). ``parts_dir``: save the
    rollouts in parts there and resume from them (``evaluation.run_episodes_in_parts``).
    ``steps_per_stage``: the rollouts' time limit per stage (``evaluation.make_episodes``)."""
    eps = make_episodes(demos, episodes_per_task, seed, start_stages=start_stages,
                        one_stage=start_stages == "all", steps_per_stage=steps_per_stage)
    spec = NetSpec.from_net(net, copies, seed)
    rows, _ = run_episodes_in_parts(spec, eps, parts_dir, workers=workers,
                                    batch_envs=batch_envs, record=True, labeller=labeller,
                                    expert_beta=expert_beta)
    new = rows_to_demos(rows)
    return new, [{k: v for k, v in r.items() if k != "trajectory"} for r in rows]


def aggregate(*parts: Mapping[str, Sequence[StoredDemo]]) -> dict[str, list[StoredDemo]]:
    """Union of per-task trajectory lists (in order)."""
    out: dict[str, list[StoredDemo]] = {}
    for p in parts:
        for task, ds in p.items():
            out.setdefault(task, []).extend(ds)
    return out


def num_pairs(demos: Mapping[str, Sequence[StoredDemo]]) -> int:
    """Labelled observation-action pairs held."""
    return int(sum(d.num_steps for ds in demos.values() for d in ds))


__all__ = ["aggregate", "collect_rollouts", "distinct_steps", "num_pairs", "rollout_to_demo",
           "rows_to_demos"]
