"""Speed of the stacking environment against raw MuJoCo, and demonstration throughput.

    python benchmarks/stacking_env.py [--repeats 5] [--episodes 8] [--skip-pool]
    python benchmarks/stacking_env.py --success 25 [--noise 0.1] [--skip-speed]

For 2, 5 and 10 blocks:

* control steps per second of ``env.step`` versus a raw MuJoCo loop on the *same* compiled
  model (``env.physics.model.ptr``, a second ``MjData``): set the mocap target and finger
  controls from the same action, then ``mujoco.mj_step(model, data, nstep=20)``.  Both
  replay the actions of scripted demonstrations (>= 400 steps) from the same initial
  states (so the contact load is realistic); the two loops alternate in chunks of 50 steps
  so that load from other processes on the machine affects both alike; the ratio is
  env / raw (median over repeats);
* reset time (``env.reset()``, MJCF compiled once per environment);
* ``noslip_iterations`` (0, 5, 10): env steps/s and the settling of a start-stage tower
  (``--noslip``).

Then demonstrations per second (scripted policy, collection noise) with a
``multiprocessing`` pool of 1 and 2 workers, each worker building its own environment.

``--success N``: the scripted demonstrator's success rate by stage count (1..8), N
episodes each, layouts drawn uniformly from ``layouts.task_universe()`` with that many
stages, a fresh random initial state each (seeded), with ``--noise`` action noise.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time

import mujoco
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from osil.stacking.world import task as task_lib  # noqa: E402
from osil.stacking.world.demonstrator import DEFAULT_NOISE_STD, ScriptedPolicy, run_episode  # noqa: E402

LAYOUTS = {2: "ab", 5: "abc de", 10: "abc de fgh ij"}


def record_demos(env, min_steps: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Scripted demonstrations (initial MjData state, actions) totalling >= min_steps."""
    pol = ScriptedPolicy.for_env(env)
    demos, total = [], 0
    m = env.physics.model.ptr
    while total < min_steps:
        ts = env.reset()
        state = _snapshot(m, env.physics.data.ptr)
        acts = []
        while not ts.last():
            a = pol(ts.observation)
            acts.append(a)
            ts = env.step(a)
        demos.append((state, np.array(acts, dtype=np.float64)))
        total += len(acts)
    return demos


def _snapshot(m, d) -> np.ndarray:
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    out = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, out, spec)
    return out


def _restore(m, d, state) -> None:
    mujoco.mj_setState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(m, d)


def raw_loop(task, m, d, actions, n_sub):
    """The raw MuJoCo baseline: the same action mapping, one mj_step call per step."""
    mocap = d.mocap_pos[task._mocap_id]
    lo, hi = task._ws_lo, task._ws_hi
    fctrl = task._finger_ctrl
    gb = task._gripper_body_id
    leash, delta, q_open = task_lib.LEASH, task.max_delta, task._q_open
    for a in actions:
        body = d.xpos[gb]
        new = mocap + a[:3] * delta
        np.clip(new, body - leash, body + leash, out=new)
        np.clip(new, lo, hi, out=new)
        mocap[:] = new
        d.ctrl[fctrl] = q_open if a[3] >= 0.0 else 0.0
        mujoco.mj_step(m, d, nstep=n_sub)


def bench_size(nblocks: int, repeats: int, chunk: int = 50, noslip=None,
               min_steps: int = 400) -> dict:
    layout = LAYOUTS[nblocks]
    opts = {} if noslip is None else {"noslip_iterations": noslip}
    env = task_lib.load(layout, seed=0, **opts)
    demos = record_demos(env, min_steps)
    task = env.task
    n_sub = int(round(task.control_timestep / task.physics_timestep))
    m = env.physics.model.ptr
    d_env = env.physics.data.ptr
    d_raw = mujoco.MjData(m)

    t0 = time.perf_counter()
    n_resets = 50
    for _ in range(n_resets):
        env.reset()
    reset_ms = (time.perf_counter() - t0) / n_resets * 1e3

    env_rates, raw_rates = [], []
    steps = sum(len(a) for _, a in demos)
    for _ in range(repeats):
        t_env = t_raw = 0.0
        for state, actions in demos:
            env.reset()
            _restore(m, d_env, state)
            _restore(m, d_raw, state)
            for start in range(0, len(actions), chunk):
                acts = actions[start : start + chunk]
                t = time.perf_counter()
                for a in acts:
                    env.step(a)
                t_env += time.perf_counter() - t
                t = time.perf_counter()
                raw_loop(task, m, d_raw, acts, n_sub)
                t_raw += time.perf_counter() - t
        env_rates.append(steps / t_env)
        raw_rates.append(steps / t_raw)
    ratios = np.array(env_rates) / np.array(raw_rates)
    return {
        "blocks": nblocks,
        "steps": steps,
        "env_sps": float(np.median(env_rates)),
        "raw_sps": float(np.median(raw_rates)),
        "ratio": float(np.median(ratios)),
        "reset_ms": reset_ms,
    }


def settle_steps(layout: str, k: int, noslip: int, seeds=range(5), limit=400) -> float:
    """Mean control steps until every block is at rest after a start-stage reset."""
    out = []
    for s in seeds:
        env = task_lib.load(layout, seed=s, start_stage=k, terminate_on_outcome=False,
                            noslip_iterations=noslip, steps_per_stage=limit)
        env.reset()
        hold = np.array([0.0, 0.0, 0.0, 1.0])
        steps = limit
        for t in range(limit):
            env.step(hold)
            if np.all(env.task.block_speeds() < 0.005):
                steps = t + 1
                break
        ok = env.task.stages_completed() == k
        out.append(steps if ok else np.inf)
    return float(np.mean(out))


# ----------------------------------------------------------------------------- pool
_ENVS: dict = {}


def _init_worker(layout: str):
    """Pool initializer: each worker builds (and compiles) its own environment once."""
    _ENVS[layout] = task_lib.load(layout, seed=os.getpid())


def _collect(job):
    layout, seed = job
    env = _ENVS.get(layout)
    if env is None:
        env = _ENVS[layout] = task_lib.load(layout, seed=seed)
    rng = np.random.default_rng(seed)
    pol = ScriptedPolicy.for_env(env, noise_std=DEFAULT_NOISE_STD, rng=rng)
    cpu = time.process_time()
    out = run_episode(env, pol, rng)
    return out["success"], out["num_steps"], time.process_time() - cpu


def demos_per_second(workers: int, episodes: int, layout: str = "abc de"):
    """(demos per wall-clock second, success rate, CPU seconds per demo, parallelism =
    worker CPU time / wall time).  Parallelism below the worker count means the workers
    did not get a core each (other processes on the machine), not that they serialise."""
    jobs = [(layout, 1000 + i) for i in range(episodes)]
    ctx = mp.get_context("fork")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(layout,)) as pool:
        pool.map(_collect, [(layout, i) for i in range(workers)], chunksize=1)  # warm up
        t = time.perf_counter()
        res = pool.map(_collect, jobs, chunksize=1)
        dt = time.perf_counter() - t
    cpu = sum(r[2] for r in res)
    return episodes / dt, float(np.mean([r[0] for r in res])), cpu / episodes, cpu / dt


def success_by_stages(episodes: int, noise: float, stages=range(1, 9), seed: int = 0):
    """{stages: Counter of outcome names}, and mean steps, for the scripted demonstrator."""
    from collections import Counter

    from osil.stacking.world.layouts import task_universe

    universe = task_universe()
    out = {}
    for s in stages:
        pool = [lay for lay in universe if lay.num_stages == s]
        rng = np.random.default_rng([seed, s])
        counts, steps = Counter(), []
        for _ in range(episodes):
            layout = pool[rng.integers(len(pool))]
            env = task_lib.load(layout, seed=rng)
            ep_rng = np.random.default_rng(rng.integers(2**31))
            pol = ScriptedPolicy.for_env(env, noise_std=noise, rng=ep_rng if noise else None)
            res = run_episode(env, pol, ep_rng if noise else None)
            counts[res["outcome"].name] += 1
            steps.append(res["num_steps"])
        out[s] = (counts, float(np.mean(steps)))
        n_ok = counts["SUCCESS"]
        print(f"  {s} stages: {n_ok}/{episodes} = {n_ok / episodes:.1%}  {dict(counts)}  "
              f"mean steps {np.mean(steps):.0f} ({np.mean(steps) / s:.0f}/stage)", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=8, help="demonstrations per pool size")
    ap.add_argument("--skip-pool", action="store_true")
    ap.add_argument("--noslip", action="store_true", help="also measure noslip_iterations")
    ap.add_argument("--success", type=int, default=0, metavar="N",
                    help="demonstrator success by stage count, N episodes per count")
    ap.add_argument("--noise", type=float, default=0.0, help="action noise for --success")
    ap.add_argument("--seed", type=int, default=0, help="seed for --success")
    ap.add_argument("--skip-speed", action="store_true")
    args = ap.parse_args(argv)

    if args.success:
        print(f"scripted demonstrator, noise_std={args.noise}:")
        success_by_stages(args.success, args.noise, seed=args.seed)
        if args.skip_speed:
            return 0

    print(f"cpus: {os.cpu_count()}  (ratio = env steps/s / raw MuJoCo steps/s, same model, "
          f"same actions, measured interleaved)")
    print(f"{'blocks':>6} {'steps':>6} {'env sps':>9} {'raw sps':>9} {'ratio':>6} {'reset ms':>9}")
    for nb in (2, 5, 10):
        r = bench_size(nb, args.repeats)
        print(f"{r['blocks']:>6} {r['steps']:>6} {r['env_sps']:>9.0f} {r['raw_sps']:>9.0f} "
              f"{r['ratio']:>6.3f} {r['reset_ms']:>9.2f}", flush=True)

    if args.noslip:
        print("\nnoslip_iterations: env steps/s (5 blocks) and settling of 'abcdefghi' at "
              "start_stage=7 (control steps until all blocks rest)")
        for ns in (0, 5, 10):
            r = bench_size(5, max(1, args.repeats // 2), noslip=ns)
            st = settle_steps("abcdefghi", 7, ns)
            print(f"  noslip={ns:>2}: env {r['env_sps']:.0f} sps (ratio to noslip-free raw "
                  f"n/a), settle {st:.1f} steps", flush=True)

    if not args.skip_pool:
        rates = {}
        print()
        for w in (1, 2):
            rates[w], succ, cpu, par = demos_per_second(w, args.episodes)
            print(f"demos/s with {w} worker(s): {rates[w]:.3f}  (success {succ:.2f}, "
                  f"'abc de', noise {DEFAULT_NOISE_STD}; {cpu:.3f} CPU s/demo, "
                  f"parallelism {par:.2f})")
        print(f"speed-up 2 vs 1 workers: {rates[2] / rates[1]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
