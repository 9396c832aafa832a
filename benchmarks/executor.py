"""Episodes/s of the executor's backends, side by side in one run.

    python benchmarks/executor.py [--episodes 64] [--repeats 2]

Runs the same evaluation (the scripted demonstrator, ``--episodes`` episodes of two-stage
layouts, 8 environments in lockstep per worker) on the local pool and on a local Ray, with 1 and
2 workers each, and prints episodes/s and the ratio to the local pool with 1 worker. Each
backend's first call includes starting its workers (the local pool: ~1.5-2 s a process; Ray:
starting Ray itself); the best of ``--repeats`` later calls is what a notebook sees after its
first evaluation. Every run's outcomes are checked to be identical.

On a shared CPU the numbers move with the other jobs' load: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()

    import numpy as np

    from osil import executor as E
    from osil.stacking.data.dataset import episode_to_demo
    from osil.stacking.learning import evaluation as EV
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    demos = {}
    for layout in ("ab cd", "abc d"):
        env = load(layout, seed=0)
        rng = np.random.default_rng(0)
        ep = run_episode(env, ScriptedPolicy.for_env(env, noise_std=0.0, rng=rng), rng)
        demos[layout.replace(" ", "_")] = [episode_to_demo(ep, {"seed": 0})]
    eps = EV.make_episodes(demos, args.episodes // len(demos), seed=0)
    spec = EV.ScriptedSpec(0.1)

    rows, ref = [], None
    for backend in ("local", "ray"):
        E.configure(backend)
        for workers in (1, 2):
            if backend == "ray":
                E.ray_shutdown()  # each worker count on its own Ray of that many CPUs
                tic = time.perf_counter()
                E.ray_init(workers)
                start = time.perf_counter() - tic
            else:
                start = 0.0
            times = []
            for _ in range(1 + args.repeats):
                tic = time.perf_counter()
                out, _ = EV.run_episodes(spec, eps, workers=workers, batch_envs=8)
                times.append(time.perf_counter() - tic)
                outcomes = [(r["outcome"], r["steps"]) for r in out]
                assert ref is None or outcomes == ref, "results differ between backends"
                ref = outcomes
            rows.append((backend, workers, start + times[0], min(times[1:])))
        E.close_worker_pools()
    E.configure(None)
    E.ray_shutdown()

    n = len(eps)
    base = n / rows[0][3]
    print(f"{n} episodes of the scripted demonstrator (2 stages), 8 environments per worker")
    print(f"{'backend':8} {'workers':>7} {'first call s':>13} {'episodes/s':>11} {'x local/1':>10}")
    for backend, workers, first, best in rows:
        print(f"{backend:8} {workers:7d} {first:13.1f} {n / best:11.2f} {n / best / base:10.2f}")
    print("first call: includes starting the workers (and Ray); episodes/s: best later call")


if __name__ == "__main__":
    main()
