"""Whether an evaluation could end its time-out episodes early without changing any outcome.

    python benchmarks/stacking_fixed_points.py --scale small --per-cell 1 --stages 2 3

A greedy learned policy acts as a pure function of the current observation (its demonstration
embedding is fixed for the episode), and MuJoCo's step is deterministic. So an episode whose
complete integration state (positions, velocities, actuator and mocap state, the solver's warm
start; everything ``mj_getState`` saves with ``mjSTATE_INTEGRATION`` except the time) is
bit-identical after two consecutive steps sits at an exact fixed point: every later step repeats
it, and ending the episode there as the time-out it would become changes nothing. This script
runs probe episodes (``evaluation.probe_episodes``, the final evaluation's seed, the scale's time
limit) with the run's full-demonstration DAGGER policy, or ``--checkpoint``, and prints, per
episode and summed: the steps, the step from which the state stays exactly fixed (none if it
never does), and, for comparison, from which it stays within a tolerance of its previous step
(``--tol``, the largest absolute change of any state entry; a tolerance is not outcome-safe:
it is printed only to show how far a stall is from exact), and the smallest such change over
the episode's last 20 steps. The steps an exact-fixed-point stop
would save are the sum over episodes of (steps - fixed-from).

The episodes run one lockstep batch, one process: times are not the point here.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from osil.config import load_config, seed_for
from osil.stacking.learning import evaluation, lockstep
from osil.stacking.learning.training import load_data, load_policy

# The state an integration step reads, without the time (which always advances).
STATE = int(mujoco.mjtState.mjSTATE_INTEGRATION) & ~int(mujoco.mjtState.mjSTATE_TIME)


class StateTrace(lockstep.EpisodeObserver):
    """Every episode's integration state before each policy call."""

    def __init__(self):
        self.states: dict[int, list[np.ndarray]] = {}
        self.slot_episode: dict[int, int] = {}

    def begin(self, slot, e, env):
        self.states[e] = []
        self.slot_episode[slot] = e

    def before_act(self, slots, envs):
        for s, env in zip(slots, envs):
            m, d = env.physics.model.ptr, env.physics.data.ptr
            state = np.empty(mujoco.mj_stateSize(m, STATE))
            mujoco.mj_getState(m, d, state, STATE)
            self.states[self.slot_episode[s]].append(state)


def fixed_from(states: list[np.ndarray], tol: float) -> int | None:
    """The first step from which every later state is within ``tol`` of its predecessor
    (``tol = 0``: bit-identical); None if the last two already differ by more."""
    k = len(states)
    while k > 1:
        a, b = states[k - 2], states[k - 1]
        same = a.tobytes() == b.tobytes() if tol == 0 else np.max(np.abs(a - b)) <= tol
        if not same:
            break
        k -= 1
    return k - 1 if k < len(states) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", default="small")
    ap.add_argument("--checkpoint", default=None,
                    help="a full-demonstration checkpoint (default: the run's DAGGER policy)")
    ap.add_argument("--round", type=int, default=None, help="the checkpoint's round")
    ap.add_argument("--per-cell", type=int, default=1, help="probe episodes per cell")
    ap.add_argument("--stages", type=int, nargs="*", default=None, help="stage counts to run")
    ap.add_argument("--tol", type=float, default=1e-6)
    args = ap.parse_args()

    cfg = load_config("stacking", args.scale)
    data = load_data(cfg, progress=False)
    net = load_policy(cfg, "dagger", path=args.checkpoint, round_=args.round)
    spec = evaluation.NetSpec.from_net(net, copies=cfg.ensemble,
                                       seed=seed_for(cfg.seed, "dagger", "ensemble"))
    episodes = evaluation.probe_episodes(data.heldout, data.split_of, args.per_cell,
                                         seed_for(cfg.seed, "evaluation"),
                                         steps_per_stage=cfg.eval_steps_per_stage)
    if args.stages:
        episodes = [e for e in episodes if e["stages"] in args.stages]
    trace = StateTrace()
    tic = time.perf_counter()
    rows, _ = lockstep.run_lockstep(spec.actor(episodes), episodes,
                                    batch_envs=max(1, len(episodes)), observer=trace)
    print(f"{len(rows)} episodes in {time.perf_counter() - tic:.0f} s")
    steps = exact_saved = tol_saved = 0
    for e, row in enumerate(rows):
        states = trace.states[e]
        exact, near = fixed_from(states, 0.0), fixed_from(states, args.tol)
        steps += row["steps"]
        timed_out = row["outcome"] != lockstep.SUCCESS and row["steps"] >= row.get(
            "steps_per_stage", 0) * (row["stages"] - row["start_stage"])
        if timed_out:
            exact_saved += 0 if exact is None else len(states) - exact
            tol_saved += 0 if near is None else len(states) - near
        tail = [float(np.max(np.abs(a - b))) for a, b in zip(states[-21:], states[-20:])]
        print(f"{row['task']:>20} {row['outcome']:>22} steps {row['steps']:4d}  exact fixed "
              f"from {exact}  within {args.tol:g} from {near}  smallest change of the last "
              f"20 steps {min(tail, default=float('nan')):.2g}")
    print(f"steps {steps}; an exact-fixed-point stop saves {exact_saved} "
          f"({exact_saved / max(1, steps):.1%}); within {args.tol:g}: {tol_saved} "
          f"({tol_saved / max(1, steps):.1%}, not outcome-safe)")


if __name__ == "__main__":
    main()
