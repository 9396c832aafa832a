"""What a scale of the block-stacking notebooks costs on this machine (one run, CPU-hours).

    python benchmarks/stacking_workload.py --scale paper   # or small, ci

Counts come from the code: ``osil.stacking.reports.workload.workload`` (everything notebook 03 runs
with no policy cached: training iterations and samples per training run, DAgger rollouts,
stage-wise points, evaluations) and the data config (notebook 01: demonstrations to collect,
demonstrator evaluation). Unit costs are measured here, each on one CPU core, on the scale's
largest training task (most blocks, then most stages):

* training samples/s of the scale's network for each conditioning and head it trains, on a batch
  of ``batch_tasks`` demonstrations as long as the longest of ``--demos`` noisy demonstrations
  of that task (a batch is padded to its longest member and most blocks; with many tasks per
  batch it nearly always holds a long one); with ``batch_grouping = "stages"``, once per stage
  count (that many stages' worth of the same steps per stage, the count's most blocks) and
  averaged over the counts' shares of the batches;
* seconds per environment step with each policy acting (its ensemble, ``batch_envs``
  environments in lockstep, untrained so that every episode runs to its time limit), and with
  the scripted demonstrator (the Demo row; collection: one environment, as a collection job),
  not counting the building of the environments (printed apart);
* control steps per stage, and attempts per success, of the noisy demonstrator on that task
  (collection also labels every state noise-free, which is not timed here).

Episode phases are priced at their time limits (``max_steps``): an upper bound, since episodes end
early on success or on a final failure (DAgger's rollouts at the cost of recorded, labelled steps
with round 1's mixture). Training at the largest task's shapes is also an upper bound for
batches without it. Collection is priced at the demonstrator's steps per stage on that task
times the stages of every demonstration, times the attempts per success seen there (failed
attempts are retried): an estimate from a few demonstrations of one task. GPU training is not
measured here.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd
import torch

from osil.stacking.learning import experiment
from osil.stacking.learning.runs import Run
from osil.stacking.reports import workload

_WARMUP, _TIMED = 1, 3  # training iterations (the first allocates)


def _largest_task(cfg):
    from osil.stacking.data.splits import task_layouts

    return max(task_layouts(cfg)["train"],
               key=lambda lay: (lay.num_blocks, lay.num_stages, str(lay)))


def _noisy_demos(layout, noise_std: float, n: int):
    """``n`` successful demonstrations of ``layout`` with the data's injected noise (as
    collected), the attempts they took and the seconds per control step of the attempts."""
    from osil.stacking.data.dataset import episode_to_demo
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    rng = np.random.default_rng(0)
    env = load(str(layout), seed=rng)
    policy = ScriptedPolicy.for_env(env, noise_std=noise_std, rng=rng)
    demos, attempts, steps = [], 0, 0
    tic = time.perf_counter()
    while len(demos) < n:
        attempts += 1
        ep = run_episode(env, policy, rng)
        steps += len(ep["actions"])
        if ep["success"]:
            demos.append(episode_to_demo(ep, {}, clean=ep["actions"]))
    return demos, attempts, (time.perf_counter() - tic) / steps


def training_rate(cfg, method: str, T: int, N: int, stages: int) -> float:
    """Samples/s (1 thread) of ``method``'s network on a batch of ``batch_tasks`` demonstrations
    of ``T`` steps and ``N`` blocks, ``pairs_per_demo`` observations each."""
    from osil.nn import set_torch_threads
    from osil.stacking.learning.network import DemoBatch, Observation, StackingPolicyNet
    from osil.stacking.learning.runs import Run

    set_torch_threads(1)
    torch.manual_seed(0)
    B, K = cfg.batch_tasks, cfg.pairs_per_demo
    demo = DemoBatch(torch.randn(B, T, N, 3) * 0.2, torch.randn(B, T, 2))
    obs = Observation(torch.randn(B * K, N, 3) * 0.2, torch.randn(B * K, 2))
    di = torch.arange(B).repeat_interleave(K)
    ends = torch.linspace(T / stages, T, stages).long().sub(1).expand(B, stages)  # (B, S)
    target = torch.rand(B * K, 4) * 2 - 1
    net = StackingPolicyNet(Run.of(cfg).net_config(method))
    opt = torch.optim.Adamax(net.parameters(), lr=1e-3, foreach=True)
    g = torch.Generator().manual_seed(0)

    def step():
        loss = net.loss(net(demo, obs, di, generator=g, stage_ends=ends), target)
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(_WARMUP):
        step()
    tic = time.perf_counter()
    for _ in range(_TIMED):
        step()
    return B * K * _TIMED / (time.perf_counter() - tic)


def _stage_groups(cfg) -> dict[int, tuple[int, float]]:
    """``{stages: (most blocks, share of batches)}`` of the training tasks under
    ``batch_grouping = "stages"`` (a stage count fills a batch in proportion to its tasks)."""
    from osil.stacking.data.splits import task_layouts

    train = task_layouts(cfg)["train"]
    out = {}
    for s in sorted({lay.num_stages for lay in train}):
        lays = [lay for lay in train if lay.num_stages == s]
        out[s] = (max(lay.num_blocks for lay in lays), len(lays) / len(train))
    return out


def seconds_per_step(cfg, spec, layout, demo, one_stage: bool = True, record: bool = False,
                     expert_beta: float = 0.0) -> tuple[float, float]:
    """Seconds per environment step of ``batch_envs`` episodes (one-stage ones by default) in
    lockstep on one core (policy, physics, resets; with ``record`` also the labeller on every
    visited state and the recorded trajectories, as DAgger's rollouts), and seconds per
    environment built (an evaluation builds ``batch_envs`` per block count and worker, then
    reuses them)."""
    from osil.stacking.data.dataset import task_name
    from osil.stacking.learning import evaluation as EV

    eps = EV.make_episodes({task_name(layout): [demo]}, cfg.batch_envs, seed=0, start_stages=0,
                           one_stage=one_stage)
    _, stats = EV.run_episodes(spec, eps, workers=1, batch_envs=cfg.batch_envs, record=record,
                               expert_beta=expert_beta)
    busy = stats["policy_s"] + stats["env_s"]
    return busy / stats["steps"], (stats["wall_s"] - busy) / min(len(eps), cfg.batch_envs)


def main(argv=None):
    from osil.config import load_config
    from osil.stacking.data.dataset import layouts_for, task_set
    from osil.stacking.learning import evaluation as EV
    from osil.stacking.learning.network import StackingPolicyNet

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", default="small", help="ci, small or paper")
    p.add_argument("--demos", type=int, default=4,
                   help="noisy demonstrations of the largest task to measure")
    args = p.parse_args(argv)
    cfg = load_config("stacking", args.scale)
    dcfg = load_config("stacking_data", cfg.data_scale)
    lay = _largest_task(cfg)
    demos, attempts, demo_step_s = _noisy_demos(lay, dcfg.noise_std, args.demos)
    lengths = [d.num_steps for d in demos]
    demo = max(demos, key=lambda d: d.num_steps)
    T, N, S = demo.num_steps, lay.num_blocks, lay.num_stages
    per_stage = float(np.mean(lengths)) / S
    print(f"scale {args.scale}: largest training task {lay} ({N} blocks, {S} stages); "
          f"{len(demos)} noisy demonstrations (noise {dcfg.noise_std}) in {attempts} attempts: "
          f"{min(lengths)}-{T} steps ({per_stage:.0f} per stage); batches padded to {T} steps")

    w = workload.workload(cfg)
    methods = experiment.resolve_methods(cfg, cfg.methods)
    stems = {Run.of(cfg).stem(m): m for m in methods}  # one method per training run
    rate, step_s, roll_s = {}, {}, {}
    groups = _stage_groups(cfg) if cfg.batch_grouping == "stages" else None
    for stem, m in stems.items():
        if groups is None:
            rate[stem] = training_rate(cfg, m, T, N, S)
        else:  # a batch of one stage count: pad to that count's longest, most blocks
            per = {s: training_rate(cfg, m, int(round(per_stage * s * max(lengths) /
                                                      np.mean(lengths))) + 1, n, s)
                   for s, (n, _) in groups.items()}
            share = {s: p for s, (_, p) in groups.items()}
            rate[stem] = 1.0 / sum(share[s] / per[s] for s in per)  # time-weighted mean
            print(f"  {stem:22s} training by stage count (samples/s): " + ", ".join(
                f"{s}: {per[s]:.0f}" for s in sorted(per)) + f" -> {rate[stem]:.1f} overall")
        nc = Run.of(cfg).net_config(m)
        net = StackingPolicyNet(nc).eval()
        copies = cfg.ensemble if nc.conditioning == "full" else 1
        spec = EV.NetSpec.from_net(net, copies)
        step_s[stem], build_s = seconds_per_step(cfg, spec, lay, demo)
        # DAgger's rollouts: recorded and labelled, with round 1's mixture (the costliest beta)
        roll_s[stem], _ = seconds_per_step(cfg, spec, lay, demo, record=True,
                                           expert_beta=cfg.dagger_beta)
        print(f"  {stem:22s} training {rate[stem]:8.1f} samples/s   acting "
              f"{1e3 * step_s[stem]:.2f} ms per env step ({copies} copies), rolling out for "
              f"DAgger {1e3 * roll_s[stem]:.2f}")
    # the demonstrator succeeds early: whole episodes, so that resets weigh as in collection
    step_s["demo"], _ = seconds_per_step(cfg, EV.ScriptedSpec(dcfg.noise_std), lay, demo,
                                         one_stage=False)
    print(f"  {'scripted demonstrator':22s} {1e3 * step_s['demo']:.2f} ms per env step in "
          f"lockstep evaluation, {1e3 * demo_step_s:.2f} ms collecting")
    print(f"  building one {N}-block environment: {build_s:.2f} s (not in the prices below: "
          f"{cfg.batch_envs} per block count, worker and evaluation)")

    def cpu_s(row) -> float:
        if row.unit == "samples":
            return row["count"] / rate[row["item"]]
        if row.unit == "iterations":
            return 0.0
        if row.phase == "dagger rollouts":
            return float(row.max_steps) * roll_s[row["item"]]
        stem = row["item"] if row["item"] in step_s else Run.of(cfg).stem(row["item"])  # a method
        return float(row.max_steps) * step_s[stem]

    w["cpu_hours"] = w.apply(cpu_s, axis=1) / 3600
    # notebook 01: collection and the demonstrator check (two noise settings)
    lays = layouts_for(dcfg)
    retry = attempts / len(demos)  # collection: attempts per stored demonstration
    ts = task_set(dcfg.split_seed)
    pool = ts["train"] + ts["test"]
    demonstrator_stages = sum(
        s * dcfg.demonstrator_episodes for s in range(1, dcfg.demonstrator_max_stages + 1)
        if any(x.num_stages == s for x in pool))
    data = [("collection", "train", len(lays["train"]) * dcfg.demos_per_task,
             sum(x.num_stages for x in lays["train"]) * dcfg.demos_per_task),
            ("collection", "heldout", (len(lays["train"]) + len(lays["test"]))
             * dcfg.test_demos_per_task,
             sum(x.num_stages for x in lays["train"] + lays["test"]) * dcfg.test_demos_per_task),
            ("demonstrator check", "2 noise settings",
             2 * dcfg.demonstrator_max_stages * dcfg.demonstrator_episodes,
             2 * demonstrator_stages)]
    d = pd.DataFrame(data, columns=["phase", "item", "count", "stages"])
    d["unit"] = "episodes"
    d["steps"] = (d["stages"] * per_stage * np.array([retry, retry, 1.0])).round().astype(int)
    d["cpu_hours"] = d["steps"] * demo_step_s / 3600
    pd.set_option("display.width", 200)
    pd.set_option("display.max_rows", 200)
    print("\nnotebook 01 (data), steps estimated from the demonstrations above (per stage, "
          "attempts per success):")
    print(d.drop(columns="stages").to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print("\nnotebook 03 (policies), episodes at their time limits (upper bounds):")
    print(w.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    by_phase = w.groupby("phase")["cpu_hours"].sum()
    print("\nCPU-hours by phase (notebook 03):")
    print(by_phase.to_string(float_format=lambda v: f"{v:.3g}"))
    total03, total01 = float(by_phase.sum()), float(d["cpu_hours"].sum())
    train_h = float(by_phase.get("training", 0.0))
    per_run = w[w["phase"] == "training"].groupby("item")["cpu_hours"].sum()
    print(f"\ntotal: notebook 01 ~{total01:.3g} CPU-h, notebook 03 <= {total03:.3g} CPU-h, of "
          f"which training {train_h:.3g} (the longest run, {per_run.idxmax()}, "
          f"{per_run.max():.3g} h on one CPU thread; {cfg.train_workers} training process(es) "
          f"side by side, episodes on {cfg.eval_workers} worker(s))")
    return w, d


if __name__ == "__main__":
    main()
