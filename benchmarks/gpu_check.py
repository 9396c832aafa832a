"""End-to-end check of the GPU training path, in one run (under 10 minutes on one H100).

    python benchmarks/gpu_check.py                     # on a CUDA machine
    python benchmarks/gpu_check.py --device cpu --quick  # the same steps, tiny, on a CPU

UNTESTED ON A GPU: only ``--device cpu --quick`` has been run; its first CUDA run is the
check.

Steps, each printed as PASS / FAIL (exit status 1 if any fails):

1. the ``paper`` preset's network (``load_config("stacking", "paper")``: D=64, 256x256, full
   demonstration with temporal dropout 0.95, the discrete head) trains ``--iters`` iterations
   on the device from synthetic demonstrations shaped like the collected ones (two training
   layouts of every stage count 1-7, ~55 steps a stage; no dataset needed), with a weight
   average and checkpoints;
2. a second run stopped halfway, checkpointed and resumed by a fresh trainer gives the same
   losses, weights and weight average as the uninterrupted run, bit for bit. On CUDA this runs
   with ``torch.use_deterministic_algorithms(True)`` (and ``CUBLAS_WORKSPACE_CONFIG``): if an op
   has no deterministic kernel, the message names it and the check is repeated without
   (then it reports the largest difference, and passes only if it is below float rounding);
3. :class:`osil.distributed.DistributedTrainer` in one process (the data-parallel code path:
   the shard, its loss and weight, the rescaled gradient) trains bit-identically to
   :class:`osil.train.Trainer` on the device;
4. samples/s of bare training steps on the device beside the CPU's (all its threads) on the
   same network and batch;
5. the device-trained policy, its state dict moved to the CPU, acts as on the device (the
   discrete head's logits within float rounding), then evaluates on CPU evaluation workers
   (``osil.stacking.learning.evaluation``, ``--eval-episodes`` episodes of the ``ci`` data's
   held-out demonstrations, 2 workers; the ``ci`` data is collected into the cache if missing).

Without CUDA it exits with status 2 unless ``--device cpu --quick`` is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

# cuBLAS reads this when it starts: deterministic matrix products need it set before any CUDA
os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from training_ddp import synthetic_demos  # noqa: E402

from osil.stacking.learning import experiment

RESULTS: list[tuple[str, bool, str]] = []


def report(name: str, ok: bool, detail: str = "") -> None:
    RESULTS.append((name, ok, detail))
    print(f"[{'PASS' if ok else 'FAIL'}] {name}{': ' + detail if detail else ''}", flush=True)


def make_trainer(cfg, demos, device, path=None, distributed=False, iters_per_epoch=10):
    from osil.distributed import DistributedTrainer
    from osil.stacking.learning import sharding
    from osil.stacking.learning.policy import PairSampler, build_net, loss_fn, make_batch_fn
    from osil.stacking.learning.runs import Run
    from osil.train import Trainer

    torch.manual_seed(0)
    net = build_net(Run.of(cfg).net_config("bc"), demos, 0, cfg.batch_tasks, cfg.pairs_per_demo)
    batch_fn = make_batch_fn(PairSampler(demos, cfg.batch_tasks, cfg.pairs_per_demo,
                                         grouping=cfg.batch_grouping))
    common = dict(seed=1, meta={"architecture": "StackingPolicyNet", "check": "gpu"},
                  checkpoint_path=path, iterations_per_epoch=iters_per_epoch,
                  checkpoint_every=1, ema_decay=0.99, device=device)
    if distributed:
        return DistributedTrainer(net, batch_fn, sharding.shard_loss_fn,
                                  split_fn=sharding.split_batch,
                                  **common)
    return Trainer(net, batch_fn, loss_fn, **common)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _max_diff(a: dict, b: dict) -> float:
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


def _same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def train_and_resume(cfg, demos, device, iters, tmp: Path, exact: bool) -> dict:
    """Steps 1-2: the uninterrupted run and the resumed one; returns the first's trainer and
    its timing."""
    per_epoch = max(1, iters // 10)
    half = (iters // 2) // per_epoch * per_epoch or per_epoch
    straight = make_trainer(cfg, demos, device, tmp / "a.pt", iters_per_epoch=per_epoch)
    straight.step()  # warm-up (kernels, allocator), timed separately below
    straight = make_trainer(cfg, demos, device, tmp / "a.pt", iters_per_epoch=per_epoch)
    _sync(device)
    tic = time.perf_counter()
    straight.fit(iters, progress=False)
    _sync(device)
    seconds = time.perf_counter() - tic
    first = make_trainer(cfg, demos, device, tmp / "b.pt", iters_per_epoch=per_epoch)
    first.fit(half, progress=False)
    del first  # "killed" after its checkpoint at iteration `half`
    resumed = make_trainer(cfg, demos, device, tmp / "b.pt", iters_per_epoch=per_epoch)
    resumed_at = resumed.iteration
    resumed.fit(iters, progress=False)
    la, lb = straight.history["loss"].tolist(), resumed.history["loss"].tolist()
    ma, mb = straight.model.state_dict(), resumed.model.state_dict()
    ea, eb = straight.ema_model.state_dict(), resumed.ema_model.state_dict()
    identical = la == lb and _same(ma, mb) and _same(ea, eb)
    detail = (f"resumed at {resumed_at} of {iters}; losses {la[0]:.4f} -> {la[-1]:.4f}; "
              f"largest weight difference {_max_diff(ma, mb):.3g}, loss difference "
              f"{max(abs(x - y) for x, y in zip(la, lb)):.3g}")
    if exact:
        report("checkpoint resume is exact (deterministic kernels)", identical, detail)
    else:
        close = _max_diff(ma, mb) < 1e-5 and np.allclose(la, lb, rtol=1e-5)
        report("checkpoint resume within float rounding (non-deterministic kernels)", close,
               detail)
    k = max(1, len(la) // 5)
    early, late = float(np.mean(la[:k])), float(np.mean(la[-k:]))
    if iters >= 100:
        report("training lowers the loss", late < 0.9 * early,
               f"first fifth {early:.4f}, last fifth {late:.4f}")
    else:
        print(f"(not judged at {iters} iterations) loss: first fifth {early:.4f}, last fifth "
              f"{late:.4f}", flush=True)
    return {"trainer": straight, "seconds": seconds, "iters": iters}


def distributed_path(cfg, demos, device, iters) -> None:
    a = make_trainer(cfg, demos, device, iters_per_epoch=1)
    b = make_trainer(cfg, demos, device, distributed=True, iters_per_epoch=1)
    a.fit(iters, progress=False)
    b.fit(iters, progress=False)
    la, lb = a.history["loss"].tolist(), b.history["loss"].tolist()
    ok = la == lb and _same(a.model.state_dict(), b.model.state_dict())
    report("DistributedTrainer (1 process) trains as Trainer", ok,
           f"{iters} iterations, largest weight difference "
           f"{_max_diff(a.model.state_dict(), b.model.state_dict()):.3g}")


def step_rate(cfg, demos, device: str, iters: int) -> float:
    """Training samples/s of bare steps (no checkpoints) after one warm-up step."""
    t = make_trainer(cfg, demos, device)
    t.step()
    _sync(device)
    tic = time.perf_counter()
    for _ in range(iters):
        t.step()
    _sync(device)
    return cfg.batch_tasks * cfg.pairs_per_demo * iters / (time.perf_counter() - tic)


def evaluate_on_cpu(net, device: str, episodes: int) -> None:
    from osil.config import load_config, seed_for
    from osil.stacking.learning import evaluation as EV
    from osil.stacking.learning.policy import LearnedPolicy, collate_obs

    ci = load_config("stacking", "ci")
    data = experiment.load_data(ci, progress=False)
    spec = EV.NetSpec.from_net(net, copies=2, seed=0)  # the state dict, moved to the CPU
    assert all(v.device.type == "cpu" for v in spec.state.values())
    cpu_net = spec.build()
    task = min(data.heldout, key=lambda t: data.heldout[t][0].num_steps)
    demo = data.heldout[task][0]
    obs = [{k: demo.obs[k][i] for k in ("block_rel", "gripper_state")} for i in (0, 5, 10)]
    acts = {}
    logits = {}
    for name, n in (("device", net.eval()), ("cpu", cpu_net)):
        pol = LearnedPolicy(n, [demo] * len(obs), copies=1, seed=0)
        acts[name] = pol.act(obs)
        o = collate_obs([x["block_rel"] for x in obs], [x["gripper_state"] for x in obs],
                        pol.num_blocks, pol.device)
        with torch.no_grad():
            out = n(pol.embedding, o, torch.arange(len(obs), device=pol.device))
        logits[name] = out.double().cpu()
    diff = float((logits["device"] - logits["cpu"]).abs().max())
    report("the moved state dict acts as on the device", diff < 1e-3,
           f"largest logit difference {diff:.3g}, actions equal: "
           f"{bool(np.array_equal(acts['device'], acts['cpu']))}")
    tic = time.perf_counter()
    df = EV.evaluate(spec, {task: data.heldout[task]}, episodes, seed_for(0, "gpu_check"),
                     data.split_of, workers=2, batch_envs=episodes)
    ok = len(df) == episodes and {"outcome", "success", "steps"} <= set(df.columns)
    report("evaluation of the device-trained policy on 2 CPU workers", ok,
           f"{len(df)} episodes of {task} in {time.perf_counter() - tic:.1f} s, outcomes "
           f"{df['outcome'].value_counts().to_dict() if len(df) else {}}")


def main(argv=None) -> int:
    from osil.config import load_config

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    p.add_argument("--quick", action="store_true",
                   help="tiny sizes (a few iterations, a small batch, short demonstrations): "
                        "checks that the script works, on a CPU too")
    p.add_argument("--iters", type=int, default=300, help="training iterations on the device")
    p.add_argument("--cpu-iters", type=int, default=3, help="timed CPU iterations")
    p.add_argument("--eval-episodes", type=int, default=4)
    p.add_argument("--no-deterministic", action="store_true",
                   help="CUDA: do not ask for deterministic kernels")
    args = p.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("gpu_check: no CUDA device here (torch.cuda.is_available() is False; torch "
              f"{torch.__version__}). Run it on a CUDA machine, or pass --device cpu --quick "
              "to check the script itself on the CPU.", file=sys.stderr)
        return 2
    if args.device == "cpu" and not args.quick:
        print("gpu_check: --device cpu runs only with --quick (the full sizes are for a GPU)",
              file=sys.stderr)
        return 2
    if min(args.iters, args.cpu_iters, args.eval_episodes) < 1:
        p.error("--iters, --cpu-iters and --eval-episodes must be >= 1")
    cfg = load_config("stacking", "paper")
    max_stages, per_task = 7, 4
    if args.quick:
        args.iters, args.cpu_iters, args.eval_episodes = 6, 1, 2
        cfg = dataclasses.replace(cfg, batch_tasks=4)
        max_stages, per_task = 2, 2
    device = "cuda" if args.device == "cuda" else "cpu"
    if device == "cuda":
        print(f"device: {torch.cuda.get_device_name()}, torch {torch.__version__}", flush=True)
    demos = synthetic_demos(per_task, max_stages)
    print(f"paper network (D={cfg.D}, hidden={cfg.hidden}, {cfg.action_head} head, dropout "
          f"{cfg.dropout_p}), {cfg.batch_tasks} x {cfg.pairs_per_demo} pairs a step, "
          f"{len(demos)} synthetic tasks of 1-{max_stages} stages", flush=True)
    exact = True
    if device == "cuda" and not args.no_deterministic:
        torch.use_deterministic_algorithms(True)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            run = train_and_resume(cfg, demos, device, args.iters, Path(tmp), exact)
        except RuntimeError as exc:
            if "deterministic" not in str(exc):
                raise
            print(f"no deterministic kernel for an op: {exc}\nrepeating without "
                  "torch.use_deterministic_algorithms", flush=True)
            torch.use_deterministic_algorithms(False)
            exact = False
            for f in Path(tmp).glob("*.pt"):
                f.unlink()
            run = train_and_resume(cfg, demos, device, args.iters, Path(tmp), exact)
    if exact:
        distributed_path(cfg, demos, device, min(args.iters, 20))
    else:
        print("skipped: DistributedTrainer against Trainer bit for bit (needs deterministic "
              "kernels)", flush=True)
    torch.use_deterministic_algorithms(False)  # the rest times and evaluates
    from osil.nn import set_torch_threads

    threads = torch.get_num_threads()
    dev = step_rate(cfg, demos, device, min(args.iters, 50))
    set_torch_threads(os.cpu_count() or 1)
    cpu = step_rate(cfg, demos, "cpu", args.cpu_iters)
    set_torch_threads(threads)
    run_rate = cfg.batch_tasks * cfg.pairs_per_demo * run["iters"] / run["seconds"]
    print(f"training samples/s (bare steps)  {device} {dev:9.1f}   cpu ({os.cpu_count()} "
          f"threads) {cpu:8.1f}   ratio {dev / cpu:.1f}x   ({device}, whole run of "
          f"{run['iters']} iterations with checkpoints: {run_rate:.1f})", flush=True)
    evaluate_on_cpu(run["trainer"].eval_model, device, args.eval_episodes)
    failed = [name for name, ok, _ in RESULTS if not ok]
    print(f"gpu_check: {len(RESULTS) - len(failed)} of {len(RESULTS)} checks passed"
          + (f"; FAILED: {', '.join(failed)}" if failed else ""), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
