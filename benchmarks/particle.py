"""Particle reaching speed: batched vs single-instance stepping, and time to 99% test success.

Prints ratios measured side by side in one run (never asserted in tests):

1. environment steps/s of the batched numpy env (E instances) against one ``ParticleReaching``
   dm_env instance stepped E times, with the same actions, plus the rejection sampler's share;
2. training time (optimisation steps only, 1 thread by default) until final-state attention
   reaches 99% test success at N = 10, evaluated every ``--eval-every`` iterations on 200
   episodes.

    python benchmarks/particle.py [--envs 1000] [--max-iterations 4000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from osil.config import load_config
from osil.nn import set_torch_threads
from osil.particle import env as P
from osil.particle import experiment as E
from osil.particle import models as M
from osil.train import Trainer


def bench_env(num_envs: int, n: int, steps: int) -> None:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, num_envs, 2))

    single = P.ParticleReaching(n, target=0, seed=0, episode_steps=steps)
    tic = time.perf_counter()
    for e in range(num_envs):
        single.reset()
        for t in range(steps):
            single.step(actions[t, e])
    t_single = time.perf_counter() - tic

    batch = P.BatchedParticleReaching(num_envs, n, rng, episode_steps=steps)
    tic = time.perf_counter()
    batch.reset(np.zeros(num_envs, np.int64))
    t_reset = time.perf_counter() - tic
    for t in range(steps):
        batch.step(actions[t])
    t_batch = time.perf_counter() - tic

    total = num_envs * steps
    print(f"N={n}: single instance {total / t_single:,.0f} steps/s; batched (E={num_envs}) "
          f"{total / t_batch:,.0f} steps/s; ratio {t_single / t_batch:.0f}x "
          f"(reset with rejection sampling: {100 * t_reset / t_batch:.0f}% of the batched time)")


def bench_training(max_iterations: int, eval_every: int, threads: int) -> None:
    set_torch_threads(threads)
    cfg = load_config("particle", "small", landmarks=[10])
    tic = time.perf_counter()
    data = E.load_datasets(cfg, 10)
    t_data = time.perf_counter() - tic
    torch.manual_seed(0)
    model = M.build("final_state_attention", 10, cfg)
    trainer = Trainer(model, E.make_batch_fn(model, data["train"], cfg), E.l2_loss, seed=0,
                      iterations_per_epoch=eval_every, device="cpu")
    spent = 0.0
    while trainer.iteration < max_iterations:
        tic = time.perf_counter()
        for _ in range(eval_every):
            trainer.step()
        spent += time.perf_counter() - tic
        rate = E.evaluate(model, data, 10, "test", 200, seed=trainer.iteration)
        print(f"  iteration {trainer.iteration:5d}: {spent:6.1f} s training, test {rate}")
        if rate.rate >= 0.99:
            print(f"final-state attention reached 99% test success at N=10 after "
                  f"{spent:.1f} s of training ({trainer.iteration} iterations, {threads} threads; "
                  f"data collection {t_data:.1f} s). Paper: up to 1 h per policy on a Titan X.")
            return
    print(f"did not reach 99% within {max_iterations} iterations ({spent:.1f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--max-iterations", type=int, default=4000)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    for n in (2, 10):
        bench_env(args.envs, n, args.steps)
    bench_training(args.max_iterations, args.eval_every, args.threads)


if __name__ == "__main__":
    main()
