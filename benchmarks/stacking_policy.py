"""Speed of the block-stacking policy: training, acting, batched evaluation (one run, ratios).

    python benchmarks/stacking_policy.py [--rounds 3] [--eval-episodes 32] [--levers]

Prints, measured in this run, before / after: the network's reference implementation
(``osil.stacking.learning.network.reference_implementation``) against the default one (the
C++ scoring kernel, the demonstration network on the real steps only, grouped observations, the
first read once per episode) and the default with
its scoring in torch ops (``OSIL_SCORING=torch``); one spawned process per variant, each
measurement taken of every variant in turn, rounds, medians:

* training samples/s on real demonstrations of mixed lengths (scripted, ``--mixed-demos`` per
  layout, two training layouts of every stage count 1-7) through the real sampler, collation,
  temporal dropout, loss and Adamax step, ``small``'s network and batch, 1 and 2 threads; the
  paper's network (D=64) on the same batches, 1 and 2 threads;
* the FLOP of a ``small`` step (``torch.utils.flop_counter``): the reference's (the step's
  work, padded steps included) and each variant's own, each at the variant's step time, next
  to the rate of its own matrix products replayed alone (every mm/addmm/bmm of a step, forward
  and backward, recorded by a dispatch mode) and of a 1024^3 product;
* policy ms per environment step, 16 environments in one forward, the 10-copy ensemble;
* evaluation episodes/s end to end, 16 environments in lockstep, the 10-copy ensemble (untrained
  ``small`` network, episodes run to their limit), on a 3-block and on a 10-block layout.

With ``--levers``, then:

* training samples/s (T=50 downsampled steps, 10 blocks, 64 observations over 8
  demonstrations, paper-size network D=64) at 1 and 2 torch threads;
* training samples/s on real demonstrations of mixed lengths (scripted, ``--mixed-demos`` per
  layout, two training layouts of every stage count 1-7) through the real sampler, collation,
  temporal dropout and loss at the ``small`` preset's network and batch (1 thread), with and
  without length-grouped batches (``batch_grouping``) and a cap on the frames kept per stage
  (``max_frames_per_stage``), with the frames each batch pads to;
* ms per action with the demonstration embedding cached (10-copy ensemble);
* policy time per environment step when 16 environments share one forward vs one at a time,
  with the evaluation's 10-copy ensemble (what notebook 03 runs) and with one copy;
* the cost of acting in float64 (the l2 head's default, so that batching cannot move an
  action) against float32: policy time per step at 16 batched environments, and evaluation
  episodes/s on one worker;
* evaluation episodes/s end to end (untrained discrete-head policy: episodes run to the time
  limit) with 1 and 2 worker processes: the first call (2 workers: includes starting the pool)
  and a second one
  (the pool of ``osil.executor.worker_pool`` already running, as for every evaluation
  after the first in a notebook).

On a shared CPU the numbers move with the other jobs' load: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from osil.nn import set_torch_threads


def training_rate(threads: int, iters: int) -> float:
    from osil.nn.weightnorm import data_dependent_init
    from osil.stacking.learning.network import (
        DemoBatch,
        Observation,
        StackingNetConfig,
        StackingPolicyNet,
    )

    set_torch_threads(threads)
    torch.manual_seed(0)
    B, K, T, N = 8, 8, 1000, 10  # dropout 0.95 keeps 50 of 1000 steps
    demo = DemoBatch(torch.randn(B, T, N, 3) * 0.2, torch.randn(B, T, 2))
    obs = Observation(torch.randn(B * K, N, 3) * 0.2, torch.randn(B * K, 2))
    di = torch.arange(B).repeat_interleave(K)
    target = torch.rand(B * K, 4) * 2 - 1
    net = StackingPolicyNet(StackingNetConfig(D=64, action_head="continuous"))
    g = torch.Generator().manual_seed(0)
    data_dependent_init(net, demo, obs, di, generator=g)
    opt = torch.optim.Adamax(net.parameters(), lr=1e-3, foreach=True)  # as osil.train.Trainer

    def step():
        loss = net.loss(net(demo, obs, di, generator=g), target)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    tic = time.perf_counter()
    for _ in range(iters):
        step()
    return B * K * iters / (time.perf_counter() - tic)


def mixed_length_demos(per_layout: int, layouts_per_stage: int = 2) -> dict:
    """``{task: [StoredDemo]}``: noisy scripted demonstrations (as collected) of the first
    ``layouts_per_stage`` training layouts of every stage count 1-7."""

    from osil.config import load_config, seed_for
    from osil.stacking.data.dataset import episode_to_demo, task_name, task_set
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    noise = load_config("stacking_data", "small").noise_std
    out = {}
    for stages in range(1, 8):
        lays = [lay for lay in task_set()["train"] if lay.num_stages == stages]
        for lay in lays[:layouts_per_stage]:
            rng = np.random.default_rng(seed_for(0, "benchmark", str(lay)))
            env = load(str(lay), seed=rng)
            policy = ScriptedPolicy.for_env(env, noise_std=noise, rng=rng)
            demos = []
            while len(demos) < per_layout:
                ep = run_episode(env, policy, rng)
                if ep["success"]:  # the labels' values do not change the speed
                    demos.append(episode_to_demo(ep, {}, clean=ep["actions"]))
            out[task_name(lay)] = demos
    return out


def mixed_length_rate(demos: dict, grouping: str, max_per_stage: int, iters: int) -> dict:
    """Samples/s (1 thread) of ``small``'s full-demonstration training on ``demos``, and the
    mean frames a batch's demonstrations are padded to (after temporal dropout)."""
    import dataclasses

    from osil.config import load_config
    from osil.nn.weightnorm import data_dependent_init
    from osil.stacking.learning.network import StackingPolicyNet
    from osil.stacking.learning.policy import PairSampler, loss_fn, make_batch_fn
    from osil.stacking.learning.runs import Run

    set_torch_threads(1)
    torch.manual_seed(0)
    cfg = dataclasses.replace(load_config("stacking", "small"), batch_grouping=grouping,
                              max_frames_per_stage=max_per_stage)
    net = StackingPolicyNet(Run.of(cfg).net_config("bc"))
    sampler = PairSampler(demos, cfg.batch_tasks, cfg.pairs_per_demo, grouping=grouping)
    batch_fn = make_batch_fn(sampler)
    rng = np.random.default_rng(0)
    b = batch_fn(rng)
    data_dependent_init(net, b.demo, b.obs, b.demo_index,
                        generator=torch.Generator().manual_seed(0), stage_ends=b.stage_ends)
    opt = torch.optim.Adamax(net.parameters(), lr=1e-3, foreach=True)  # as osil.train.Trainer
    frames, real = [], []

    def step():
        batch = batch_fn(rng)
        g = torch.Generator().manual_seed(batch.seed)
        kept = net.prepare_demo(batch.demo, g, stage_ends=batch.stage_ends)
        frames.append(kept.mask.shape[1])
        real.append(float(kept.mask.sum(1).float().mean()))
        loss = loss_fn(net, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    frames.clear(), real.clear()
    tic = time.perf_counter()
    for _ in range(iters):
        step()
    seconds = time.perf_counter() - tic
    return {"samples_per_s": cfg.batch_tasks * cfg.pairs_per_demo * iters / seconds,
            "padded_frames": float(np.mean(frames)), "real_frames": float(np.mean(real))}


def scripted_demos(layout: str, n: int):
    from osil.stacking.data.dataset import episode_to_demo
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    out = []
    for s in range(n):
        env = load(layout, seed=s)
        ep = run_episode(env, ScriptedPolicy.for_env(env))
        out.append(episode_to_demo(ep, {}, clean=ep["actions"]))
    return out


def acting(demos, reps: int, copies: int = 10, act_dtype=None) -> dict:
    from osil.stacking.learning.network import StackingNetConfig, StackingPolicyNet
    from osil.stacking.learning.policy import LearnedPolicy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = StackingPolicyNet(StackingNetConfig(D=64, action_head="continuous")).eval()
    conds = [demos[i % len(demos)] for i in range(16)]
    pol = LearnedPolicy(net, conds, copies=copies, seed=0, act_dtype=act_dtype)
    obs = [{"block_rel": d.obs["block_rel"][0], "gripper_state": d.obs["gripper_state"][0]}
           for d in conds]
    pol.act(obs[:1], [0])
    tic = time.perf_counter()
    for _ in range(reps):
        pol.act(obs[:1], [0])
    one = (time.perf_counter() - tic) / reps
    tic = time.perf_counter()
    for _ in range(reps):
        pol.act(obs)
    batched = (time.perf_counter() - tic) / reps
    return {"ms_per_action": 1e3 * one, "ms_per_env_step_alone": 1e3 * one,
            "ms_per_env_step_batched16": 1e3 * batched / 16}


def evaluation_rate(demos, episodes: int, workers: int, head: str = "discrete") -> dict:
    from osil.stacking.learning import evaluation as EV
    from osil.stacking.learning.network import StackingNetConfig, StackingPolicyNet

    torch.manual_seed(0)
    net = StackingPolicyNet(StackingNetConfig(D=32, hidden=(128, 128), action_head=head))
    spec = EV.NetSpec.from_net(net, copies=10)
    eps = EV.make_episodes({"ab_c": demos}, episodes, seed=0)
    _, stats = EV.run_episodes(spec, eps, workers=workers, batch_envs=16)
    return {"episodes_per_s": episodes / stats["wall_s"], **stats}


# ----------------------------------------------------------------------------------------------
# before / after: the network's reference implementation against the default one
# ----------------------------------------------------------------------------------------------
# Each variant runs in a process of its own (spawned, so that neither inherits the other's
# allocator state or warmed caches), all on the same demonstrations and batches; the main
# process asks them for one measurement at a time in turn, so that the machine's load moves
# every variant alike, and prints medians over rounds.
# name -> network implementation: the reference; the default with the attention's scoring in
# whole-tensor torch ops (OSIL_SCORING=torch, what runs where the C++ kernel cannot be built);
# the default
VARIANTS = {"before": "reference", "torch scoring": "fused-torch", "after": "fused"}
# An untrained policy runs every episode to its time limit; the policy's share of an episode
# grows with the block count (the neighbourhood attention is quadratic in it).
EVAL_LAYOUT = "ab c"  # 3 blocks, 2 stages
MEASUREMENTS = ("train", "train_2_threads", "paper", "paper_2_threads", "act_ms", "eval",
                "eval_large")
EVAL_LAYOUT_LARGE = "abcde fghij"  # 10 blocks, 8 stages


def _matmul_shapes(step) -> list[tuple[str, tuple, tuple]]:
    """The (op, shape of a, shape of b) of every matrix product one call of ``step`` makes,
    forward and backward."""
    from torch.utils._python_dispatch import TorchDispatchMode

    aten = torch.ops.aten
    ops = {aten.mm.default: "mm", aten.addmm.default: "addmm", aten.bmm.default: "bmm"}
    seen = []

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func in ops:
                a, b = (args[1], args[2]) if func is aten.addmm.default else args[:2]
                seen.append((ops[func], tuple(a.shape), tuple(b.shape)))
            return func(*args, **(kwargs or {}))

    with Record():
        step()
    return seen


def matmul_rate(shapes, reps: int = 5) -> float:
    """GFLOP/s of the products ``shapes`` replayed back to back (fresh operands, 2 FLOP per
    multiply-add): the machine's matmul rate at the network's own shapes."""
    flops, args = 0, []
    for op, a, b in shapes:
        x, y = torch.randn(a), torch.randn(b)
        args.append((op, x, y, torch.randn(a[0], b[-1]) if op == "addmm" else None))
        flops += 2 * np.prod(a) * b[-1]
    best = float("inf")
    for _ in range(reps):
        tic = time.perf_counter()
        for op, x, y, bias in args:
            if op == "mm":
                torch.mm(x, y)
            elif op == "bmm":
                torch.bmm(x, y)
            else:
                torch.addmm(bias, x, y)
        best = min(best, time.perf_counter() - tic)
    return flops / best / 1e9


def square_matmul_rate(n: int = 1024, reps: int = 5) -> float:
    x, y = torch.randn(n, n), torch.randn(n, n)
    torch.mm(x, y)
    best = float("inf")
    for _ in range(reps):
        tic = time.perf_counter()
        torch.mm(x, y)
        best = min(best, time.perf_counter() - tic)
    return 2 * n**3 / best / 1e9


class _Workload:
    """One variant's training, acting and evaluation, built the same way in every process."""

    def __init__(self, demos: dict, eval_demos: dict, eval_episodes: int):
        import copy
        import dataclasses

        from osil.config import load_config
        from osil.stacking.learning.policy import (
            LearnedPolicy,
            PairSampler,
            build_net,
            make_batch_fn,
        )
        from osil.stacking.learning.runs import Run

        cfg = load_config("stacking", "small")
        self.samples = cfg.batch_tasks * cfg.pairs_per_demo
        small = Run.of(cfg).net_config("bc")
        paper = load_config("stacking", "paper")
        paper_net = dataclasses.replace(small, D=paper.D, hidden=tuple(paper.hidden))
        rng = np.random.default_rng(0)
        batch_fn = make_batch_fn(PairSampler(demos, cfg.batch_tasks, cfg.pairs_per_demo))
        self.batches = [batch_fn(rng) for _ in range(12)]
        self.nets = {name: build_net(nc, demos, seed=0, batch_tasks=cfg.batch_tasks,
                                     pairs_per_demo=cfg.pairs_per_demo)
                     for name, nc in (("small", small), ("paper", paper_net))}
        self.opts = {k: torch.optim.Adamax(n.parameters(), lr=1e-3, foreach=True)
                     for k, n in self.nets.items()}  # as osil.train.Trainer
        conds = [d for ds in demos.values() for d in ds][:16]
        self.policy = LearnedPolicy(copy.deepcopy(self.nets["small"]).eval(), conds, copies=10,
                                    seed=0)
        self.obs = [{"block_rel": d.obs["block_rel"][0], "gripper_state": d.obs["gripper_state"][0]}
                    for d in conds]
        self.eval_demos, self.eval_episodes = eval_demos, eval_episodes

    def step(self, name: str, batch) -> None:
        from osil.stacking.learning.policy import loss_fn

        net, opt = self.nets[name], self.opts[name]
        net.train()
        loss = loss_fn(net, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def train(self, name: str, threads: int = 1) -> float:
        """Samples/s of training steps over the fixed batches."""
        torch.set_num_threads(threads)
        self.step(name, self.batches[0])
        tic = time.perf_counter()
        for b in self.batches[1:]:
            self.step(name, b)
        dt = time.perf_counter() - tic
        torch.set_num_threads(1)
        return self.samples * (len(self.batches) - 1) / dt

    def act(self, calls: int = 20) -> float:
        """Policy ms per environment step, 16 environments in one forward, 10 copies."""
        self.policy.act(self.obs)
        tic = time.perf_counter()
        for _ in range(calls):
            self.policy.act(self.obs)
        return 1e3 * (time.perf_counter() - tic) / calls / len(self.obs)

    def evaluate(self, layout: str, episodes: int) -> float:
        """Evaluation episodes/s end to end on ``layout``, in this process (``small``'s
        untrained network, 10 copies, 16 environments in lockstep)."""
        from osil.stacking.learning import evaluation as EV

        spec = EV.NetSpec.from_net(self.nets["small"].eval(), copies=10)
        eps = EV.make_episodes({layout.replace(" ", "_"): self.eval_demos[layout]}, episodes,
                               seed=0)
        _, stats = EV.run_episodes(spec, eps, workers=1, batch_envs=16)
        return episodes / stats["wall_s"]

    def flops(self) -> dict:
        """FLOP of one ``small`` training step, its matrix products' own rate, 1024^3's rate."""
        from torch.utils.flop_counter import FlopCounterMode

        b = self.batches[0]
        with FlopCounterMode(display=False) as fc:
            self.step("small", b)
        shapes = _matmul_shapes(lambda: self.step("small", b))
        return {"gflop": fc.get_total_flops() / 1e9, "samples": self.samples,
                "mm_rate": matmul_rate(shapes),
                "square_rate": square_matmul_rate()}


def _variant_worker(conn, impl: str, payload: dict) -> None:
    import contextlib
    import os

    torch.set_flush_denormal(True)
    torch.set_num_threads(1)
    if impl == "fused-torch":
        os.environ["OSIL_SCORING"] = "torch"
    from osil.nn import scoring
    from osil.stacking.learning.network import reference_implementation

    scoring.implementation()  # chosen (and the kernel built or loaded) before any timing

    with reference_implementation() if impl == "reference" else contextlib.nullcontext():
        work = _Workload(**payload)
        conn.send(work.flops())
        measure = {"train": lambda: work.train("small"),
                   "train_2_threads": lambda: work.train("small", 2),
                   "paper": lambda: work.train("paper"),
                   "paper_2_threads": lambda: work.train("paper", 2),
                   "act_ms": work.act,
                   "eval": lambda: work.evaluate(EVAL_LAYOUT, work.eval_episodes),
                   "eval_large": lambda: work.evaluate(EVAL_LAYOUT_LARGE, 16)}
        while (key := conn.recv()) is not None:  # one measurement at a time
            conn.send(measure[key]())


def compare(demos: dict, rounds: int, eval_episodes: int) -> None:
    import multiprocessing as mp
    import statistics

    ctx = mp.get_context("spawn")
    payload = {"demos": demos,
               "eval_demos": {lay: scripted_demos(lay, 2)
                              for lay in (EVAL_LAYOUT, EVAL_LAYOUT_LARGE)},
               "eval_episodes": eval_episodes}
    workers, first = {}, {}
    for name, impl in VARIANTS.items():
        ours, theirs = ctx.Pipe()
        proc = ctx.Process(target=_variant_worker, args=(theirs, impl, payload))
        proc.start()
        workers[name] = (proc, ours)
        first[name] = ours.recv()  # one at a time: the FLOP counts run alone too
    # one measurement of every variant back to back, then the next measurement, the variants'
    # order turning from round to round: a swing of the machine (which can last minutes) then
    # moves the variants of one measurement alike
    results = {name: [] for name in VARIANTS}
    names = list(VARIANTS)
    for r in range(rounds):
        got = {name: {} for name in VARIANTS}
        for key in MEASUREMENTS:
            for name in names[r % len(names):] + names[:r % len(names)]:
                workers[name][1].send(key)
                got[name][key] = workers[name][1].recv()
        for name in VARIANTS:
            results[name].append(got[name])
    for proc, conn in workers.values():
        conn.send(None)
        proc.join()

    med = {name: {k: statistics.median(x[k] for x in rs) for k in rs[0]}
           for name, rs in results.items()}
    base = med["before"]
    print(f"before / after: the network's reference implementation against the default one; "
          f"medians of {rounds} interleaved rounds, 1 thread unless stated, one process per "
          "variant")
    rows = [("train", "training samples/s, small, mixed lengths", "x"),
            ("paper", "training samples/s, paper network (D=64), same batches", "x"),
            ("train_2_threads", "training samples/s, small, 2 threads", "x"),
            ("paper_2_threads", "training samples/s, paper network, 2 threads", "x"),
            ("act_ms", "policy ms per env step, 16 environments, 10 copies", "/"),
            ("eval", f"evaluation episodes/s, {EVAL_LAYOUT!r} ({eval_episodes} episodes)", "x"),
            ("eval_large", f"evaluation episodes/s, {EVAL_LAYOUT_LARGE!r} (16 episodes)", "x")]
    print(f"  {'':58s}" + "".join(f"{n:>24s}" for n in VARIANTS))
    for key, label, kind in rows:
        cells = []
        for name in VARIANTS:
            v = med[name][key]
            ratio = v / base[key] if kind == "x" else base[key] / v
            cells.append(f"{v:9.2f} ({ratio:4.2f}x)")
        print(f"  {label:58s}" + "".join(f"{c:>24s}" for c in cells))
    # Two rates per variant. The step's work as the reference counts it: the same batch's
    # network, padded steps and all. And the FLOP the variant itself runs: the default skips
    # the padded steps of the demonstration network, and the kernel's products run inside C++,
    # where the FLOP counter does not see them (so its own count is a lower bound).
    gflop = first["before"]["gflop"]
    print(f"  (FLOP of one step counted on the reference: {gflop:.2f} GFLOP; each variant's "
          "own count: " + ", ".join(f"{n} {first[n]['gflop']:.2f}" for n in VARIANTS) + ")")
    for name in VARIANTS:
        f, m = first[name], med[name]
        step_s = f["samples"] / m["train"]
        rate, own = gflop / step_s, f["gflop"] / step_s
        print(f"  {name}: a small training step does the reference's {gflop:.2f} GFLOP at "
              f"{rate:.1f} GFLOP/s, {100 * rate / f['mm_rate']:.0f}% of its matrix products' "
              f"own rate ({f['mm_rate']:.1f} GFLOP/s replayed alone; 1024^3: "
              f"{f['square_rate']:.1f}); its own {f['gflop']:.2f} GFLOP at {own:.1f} GFLOP/s, "
              f"{100 * own / f['mm_rate']:.0f}%")
    a = med["after"]
    print(f"  2 threads against 1 (after): {a['train_2_threads'] / a['train']:.2f}x at small, "
          f"{a['paper_2_threads'] / a['paper']:.2f}x for the paper network")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iters", type=int, default=5, help="timed training iterations")
    p.add_argument("--reps", type=int, default=20, help="timed acting calls")
    p.add_argument("--episodes", type=int, default=256,
                   help="evaluation episodes (enough to amortise worker start-up)")
    p.add_argument("--mixed-demos", type=int, default=3,
                   help="demonstrations per layout for the mixed-length training rates")
    p.add_argument("--mixed-iters", type=int, default=40,
                   help="timed iterations per mixed-length setting")
    p.add_argument("--only-mixed", action="store_true", help="only the mixed-length rates")
    p.add_argument("--rounds", type=int, default=3, help="interleaved before/after rounds")
    p.add_argument("--eval-episodes", type=int, default=32,
                   help="evaluation episodes per before/after round")
    p.add_argument("--levers", action="store_true",
                   help="after the before/after comparison: batch grouping and frame caps, "
                        "threads, batched acting, float64, worker processes")
    args = p.parse_args(argv)

    demos = mixed_length_demos(args.mixed_demos)
    if not args.only_mixed:
        compare(demos, args.rounds, args.eval_episodes)
        if not args.levers:
            return
    base = None
    print(f"mixed-length training ({len(demos)} layouts of 1-7 stages, {args.mixed_demos} "
          "demonstrations each; small's network and batch, 1 thread):")
    for grouping, cap in [("none", 0), ("stages", 0), ("none", 8), ("stages", 8),
                          ("stages", 5)]:
        r = mixed_length_rate(demos, grouping, cap, args.mixed_iters)
        base = base or r["samples_per_s"]
        print(f"  batch_grouping={grouping:6s} max_frames_per_stage={cap}  "
              f"{r['samples_per_s']:7.1f} samples/s  ({r['samples_per_s'] / base:.2f}x)   "
              f"frames per demonstration: {r['real_frames']:5.1f} kept, padded to "
              f"{r['padded_frames']:5.1f}")
    if args.only_mixed:
        return

    t1 = training_rate(1, args.iters)
    t2 = training_rate(2, args.iters)
    print(f"training samples/s  1 thread {t1:7.1f}   2 threads {t2:7.1f}   ratio 2/1 "
          f"{t2 / t1:.2f}")
    demos = scripted_demos("ab c", 2)
    for copies in (10, 1):  # float32, as the discrete head acts
        a = acting(demos, args.reps, copies, torch.float32)
        print(f"ms per action (embedding cached, {copies:2d} copies)      "
              f"{a['ms_per_action']:.2f}")
        print(f"policy ms per env step ({copies:2d} copies): alone "
              f"{a['ms_per_env_step_alone']:.2f}   16 batched "
              f"{a['ms_per_env_step_batched16']:.2f}   speed-up "
              f"{a['ms_per_env_step_alone'] / a['ms_per_env_step_batched16']:.1f}x")
    # acting precision of the l2 head: float64 (its default: batching cannot move an action)
    # against float32 (the discrete head's)
    a32, a64 = (acting(demos, args.reps, 10, dt) for dt in (torch.float32, torch.float64))
    print(f"policy ms per env step (10 copies, 16 batched): float32 "
          f"{a32['ms_per_env_step_batched16']:.2f}   float64 "
          f"{a64['ms_per_env_step_batched16']:.2f}   ratio 64/32 "
          f"{a64['ms_per_env_step_batched16'] / a32['ms_per_env_step_batched16']:.2f}   "
          f"(alone: {a32['ms_per_action']:.2f} / {a64['ms_per_action']:.2f})")
    from osil.stacking.learning import policy as P

    rates = {}
    default = dict(P.ACT_DTYPE)
    for dt in (torch.float32, torch.float64):  # one worker: the setting reaches the actor
        P.ACT_DTYPE["continuous"] = dt
        rates[dt] = evaluation_rate(demos, args.episodes, 1, head="continuous")
    P.ACT_DTYPE.update(default)
    r32, r64 = rates[torch.float32], rates[torch.float64]
    print(f"evaluation episodes/s, 1 worker: float32 {r32['episodes_per_s']:.2f}   float64 "
          f"{r64['episodes_per_s']:.2f}   ratio 64/32 "
          f"{r64['episodes_per_s'] / r32['episodes_per_s']:.2f}   (policy s {r32['policy_s']:.1f}"
          f" / {r64['policy_s']:.1f})")
    for call in ("first", "second"):  # second: the 2-worker pool is already running
        e1 = evaluation_rate(demos, args.episodes, 1)
        e2 = evaluation_rate(demos, args.episodes, 2)
        print(f"evaluation episodes/s ({call} call)  1 worker {e1['episodes_per_s']:.2f}   "
              f"2 workers {e2['episodes_per_s']:.2f}   ratio "
              f"{e2['episodes_per_s'] / e1['episodes_per_s']:.2f}   (1 worker: policy "
              f"{e1['policy_s']:.1f} s, env {e1['env_s']:.1f} s, {e1['steps']} env steps)")
    torch.set_num_threads(1)


if __name__ == "__main__":
    main()
