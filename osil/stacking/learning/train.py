"""Train one block-stacking method (cached, resumable), in one process or data-parallel.

    python -m osil.stacking.learning.train --scale ci --method bc
    python -m torch.distributed.run --nproc-per-node 2 -m osil.stacking.learning.train \\
        --scale small --method dagger [--set torch_threads=1] [--evaluate]

Under ``torchrun`` every process runs this module; :func:`.training.train_method`
then trains with :class:`osil.distributed.DistributedTrainer` (gloo on the CPU, NCCL on CUDA).
A finished run is read back from the cache (nothing trains); a killed one resumes from its last
checkpoint when launched again with the same arguments and the same number of processes.
``--evaluate`` evaluates the final policy on rank 0 (cached as in notebook 03). See
``docs/distributed_training.md``.
"""

from __future__ import annotations

import argparse
import ast
import sys


def _override(text: str) -> tuple[str, object]:
    """``FIELD=VALUE`` -> ``(field, value)``; the value read as a Python literal, else a
    string."""
    field, sep, raw = text.partition("=")
    if not sep or not field.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is not FIELD=VALUE (e.g. torch_threads=1)")
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    return field.strip(), value


def parser() -> argparse.ArgumentParser:
    from osil.config import SCALES
    from osil.stacking.methods import METHODS

    p = argparse.ArgumentParser(
        prog="python -m osil.stacking.learning.train",
        description="Train one block-stacking method (cached, resumable); under torchrun, "
                    "data-parallel over its processes.")
    p.add_argument("--scale", required=True, choices=SCALES,
                   help="config preset (osil.config.load_config('stacking', SCALE))")
    p.add_argument("--method", required=True, choices=list(METHODS), help="what to train")
    p.add_argument("--set", dest="overrides", action="append", default=[], type=_override,
                   metavar="FIELD=VALUE",
                   help="override a StackingConfig field (repeatable), e.g. --set "
                        "torch_threads=1; values are Python literals")
    p.add_argument("--evaluate", action="store_true",
                   help="then evaluate the final policy on rank 0 (cached)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)

    from osil import distributed
    from osil.config import load_config
    from osil.stacking.learning import experiment, sharding, training
    from osil.stacking.learning.runs import Run

    try:
        cfg = load_config("stacking", args.scale, **dict(args.overrides))
        world = distributed.world_size()
        if world > 1:
            sharding.check_world_size(cfg, world)
        distributed.init_from_env()
    except (TypeError, ValueError) as exc:
        p.error(str(exc))
    progress = not args.no_progress
    try:
        # rank 0 collects missing data first; the others then read its files
        run = Run.of(cfg)  # after joining the process group: the key holds the world size
        data = distributed.main_first(
            lambda: experiment.load_data(run, progress and distributed.is_main()))
        result = training.train_method(run, args.method, data, progress=progress)
        if distributed.is_main():
            last = result.history.iloc[-1]
            path = run.checkpoint_path(args.method, run.rounds_of(args.method))
            print(f"{args.method}: {int(last['iteration'])} iterations on "
                  f"{distributed.world_size()} "
                  f"process(es), final epoch loss {last['loss']:.4f}, "
                  f"{result.train_seconds / 60:.1f} min of training; checkpoint {path}",
                  flush=True)
            if args.evaluate:
                from osil.stacking.learning import evaluation

                df = experiment.evaluate_method(run, args.method, result.net, data, progress)
                print(evaluation.success_table(df).to_string(), flush=True)
    finally:
        distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
