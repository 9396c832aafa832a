"""Where batches of independent jobs run: a local process pool (the default) or Ray.

Every parallel phase of osil (collection shards, evaluation chunks, DAgger rollouts, stage-wise
curve points, demonstrator episodes) is a list of jobs, each a pure function of its arguments:
its seeds travel in the job, never in the worker. So the backend and the number of workers
change speed, never results (tested for both backends and for 1 and 2 workers).

* :func:`run_jobs` ``(fn, jobs, workers, shared=...)`` returns ``[fn(job)]`` (or
  ``[fn(job, shared)]``) in job order.
* Backends, chosen by :func:`configure` or by the environment variables
  ``OSIL_EXECUTOR`` (``local``, the default, or ``ray``) and ``OSIL_RAY_ADDRESS`` (a running
  cluster, e.g. ``auto`` or ``ray://head:10001``; unset: a local Ray started on first use with
  ``workers`` CPUs):

  - ``local``: this process's spawn pool of ``workers`` processes, started on first use and
    reused by later calls (a spawn start imports torch and MuJoCo, ~1.5-2 s a worker). A call
    with ``workers <= 1`` runs in this process. ``shared`` is sent with every job. A worker
    that dies (killed, out of memory) stops the call with :class:`WorkerDiedError` (the pool
    is a ``concurrent.futures.ProcessPoolExecutor``, which notices; ``multiprocessing.Pool``
    would wait for the lost job forever); a rerun resumes what was saved.
  - ``ray``: one Ray task per job (``num_cpus=1``), at most as many running as the cluster has
    CPUs; ``shared`` goes to the object store once per call (``ray.put``), so large inputs
    (policy weights, demonstrations) are not copied per job. A task whose worker process dies is
    retried (``RAY_TASK_RETRIES``); since a job is pure, a retry neither loses nor duplicates an
    episode. ``workers`` does not cap a cluster: Ray schedules on every free CPU.

* Scripts: the local pool's workers do not import the calling script (``__main__``) when ``fn``
  is osil's own, so a plain script without ``if __name__ == "__main__":`` works. A job function
  defined in the script itself needs the script imported in the workers, hence the guard; a
  script without one is refused at once (:class:`ScriptGuardError`) instead of hanging while
  every worker fails in its bootstrapping phase.

Progress bars (tqdm) count finished jobs on either backend.
"""

from __future__ import annotations

import ast
import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from multiprocessing import context as mp_context
from multiprocessing import popen_spawn_posix, spawn
from multiprocessing import util as mp_util
from typing import Any

from osil import provenance

BACKENDS = ("local", "ray")
ENV_BACKEND = "OSIL_EXECUTOR"
ENV_ADDRESS = "OSIL_RAY_ADDRESS"
# Retries of a Ray task whose worker died (a machine lost, a process killed); a job that raises
# is not retried: its error is the job's, and rerunning it would raise again.
RAY_TASK_RETRIES = 3
LOCAL_OBJECT_STORE = 1 << 30  # bytes of the object store of a local Ray (its default: 30% of RAM)

_settings: dict[str, Any] = {"backend": None, "address": None}


class ScriptGuardError(RuntimeError):
    """A script starts worker processes at import time (no ``__main__`` guard)."""


class WorkerDiedError(RuntimeError):
    """A worker process of the local pool died during a call (killed, out of memory)."""


def configure(backend: str | None = None, address: str | None = None) -> None:
    """Choose the backend for later :func:`run_jobs` calls of this process (``None``: back to
    the environment variables, then ``local``). ``address`` is a Ray cluster's address."""
    if backend is not None and backend not in BACKENDS:
        raise ValueError(f"unknown executor backend {backend!r}: choose one of {BACKENDS}")
    _settings.update(backend=backend, address=address)


def backend() -> str:
    """The backend :func:`run_jobs` uses now."""
    name = _settings["backend"] or os.environ.get(ENV_BACKEND) or "local"
    if name not in BACKENDS:
        raise ValueError(f"{ENV_BACKEND}={name!r} is not a backend: set it to one of {BACKENDS} "
                         "(or unset it for the local pool)")
    return name


def run_jobs(fn: Callable, jobs: Sequence, workers: int, progress: bool = True, *,
             shared: Any = None, desc: str | None = None, backend_name: str | None = None,
             on_done: Callable[[Any], None] | None = None) -> list:
    """``[fn(job) for job in jobs]`` (``fn(job, shared)`` when ``shared`` is given), in job
    order, on the current backend (:func:`backend`) with ``workers`` processes.
    ``on_done(result)`` is called here as each job's result arrives (in job order locally).

    An exception raised by a job is raised here (the local pool is then stopped, since its
    workers could still be busy with this call's jobs; the next call starts a fresh one).
    """
    jobs = list(jobs)
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    name = backend_name or backend()
    if name == "ray":
        return _run_ray(fn, jobs, workers, progress, shared, desc, on_done)
    if workers <= 1 or len(jobs) <= 1:
        results = map(_Call(fn, shared), jobs)
        return _gather(results, len(jobs), progress, desc, on_done)
    return _run_local(fn, jobs, workers, progress, shared, desc, on_done)


def _gather(results, total, progress, desc, on_done) -> list:
    from tqdm.auto import tqdm

    out = []
    for r in tqdm(results, total=total, disable=not progress, leave=False, desc=desc):
        out.append(r)
        if on_done is not None:
            on_done(r)
    return out


class _Call:
    """``fn(job)`` or ``fn(job, shared)``: picklable (the pool sends it with each job), with the
    sources the calling process keyed its results with (``provenance.keyed_sources``): a worker
    that imported other code refuses the job (``provenance.SourceChangedError``)."""

    def __init__(self, fn: Callable, shared: Any):
        self.fn, self.shared, self.has_shared = fn, shared, shared is not None
        self.sources = provenance.keyed_sources()

    def __call__(self, job):
        provenance.check_sources(self.sources)
        return self.fn(job, self.shared) if self.has_shared else self.fn(job)


# ------------------------------------------------------------------------------ local pool

_POOLS: dict[tuple[int, bool], Any] = {}  # (workers, workers import __main__) -> pool
_PREP_LOCK = threading.Lock()


def _from_main(fn: Callable) -> bool:
    return getattr(fn, "__module__", None) in ("__main__", "__mp_main__")


class _PopenWithoutMain(popen_spawn_posix.Popen):
    """A spawn start whose child does not import the parent's ``__main__`` (osil's job
    functions live in osil's modules; a script without a guard would otherwise run again in
    every worker)."""

    def _launch(self, process_obj):
        real = spawn.get_preparation_data

        def without_main(name):
            data = real(name)
            data.pop("init_main_from_path", None)
            data.pop("init_main_from_name", None)
            return data

        with _PREP_LOCK:
            spawn.get_preparation_data = without_main
            try:
                super()._launch(process_obj)
            finally:
                spawn.get_preparation_data = real


class _ProcessWithoutMain(mp_context.SpawnProcess):
    @staticmethod
    def _Popen(process_obj):
        return _PopenWithoutMain(process_obj)


class _ContextWithoutMain(mp_context.SpawnContext):
    Process = _ProcessWithoutMain


def spawn_context() -> mp_context.SpawnContext:
    """A spawn context whose processes do not import the parent's ``__main__`` (for osil's own
    process targets, e.g. the training processes of ``osil.stacking.learning.experiment.run``)."""
    return _ContextWithoutMain()


def _check_script_guard() -> None:
    """Refuse at once to start workers that import a script which would start them again."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if mp.parent_process() is not None and getattr(main, "__name__", "") == "__mp_main__":
        raise ScriptGuardError(_GUARD_MESSAGE.format(path=path))
    if not path or not os.path.exists(path):
        return
    try:
        tree = ast.parse(open(path, encoding="utf-8").read())
    except (OSError, SyntaxError, UnicodeDecodeError):
        return
    guarded = any(isinstance(n, ast.If) and "__name__" in ast.unparse(n.test)
                  for n in tree.body)
    if not guarded:
        raise ScriptGuardError(_GUARD_MESSAGE.format(path=path))


_GUARD_MESSAGE = (
    "{path} runs a job function defined in the script itself on worker processes, so every "
    "worker imports the script; without a guard each would run it again. Put the script's "
    "top-level code under `if __name__ == \"__main__\":`, or define the job function in a "
    "module the script imports.")


def _worker_init(parent: int) -> None:
    """Pool initializer. A worker ignores SIGINT: an interrupt (Ctrl-C, a notebook kernel's
    interrupt or shutdown reaches the whole process group) is the parent's to handle, which
    then stops the pool, instead of every worker printing a KeyboardInterrupt traceback. And a
    worker is killed when the process that started it dies (even by SIGKILL), so that it cannot
    go on with a job, e.g. finish a collection shard after the collection's lock is released and
    race the next run."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
        except (OSError, AttributeError):  # no prctl: workers just outlive a killed parent
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def worker_pool(workers: int, import_main: bool = False):
    """This process's spawn pool (a ``ProcessPoolExecutor``) of ``workers`` processes, started
    on first use and reused by every later call. Idle workers keep their memory (~0.5 GB each)
    until :func:`close_worker_pools` or the end of the process. Jobs must not rely on a fresh
    process: every osil job sets its torch threads and seeds from the job."""
    from concurrent.futures import ProcessPoolExecutor

    key = (workers, import_main)
    pool = _POOLS.get(key)
    if pool is None:
        ctx = mp.get_context("spawn") if import_main else _ContextWithoutMain()
        pool = _POOLS[key] = ProcessPoolExecutor(workers, mp_context=ctx,
                                                 initializer=_worker_init,
                                                 initargs=(os.getpid(),))
    return pool


def worker_pids(pool) -> set[int]:
    """The pids of ``pool``'s worker processes (started so far)."""
    return set((getattr(pool, "_processes", None) or {}).keys())


def _stop(pool) -> None:
    """Stop ``pool`` now: queued jobs cancelled, running ones killed (``shutdown`` alone would
    wait for them), the processes reaped."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.kill()
    for p in procs:
        p.join()
    pool.shutdown(wait=True)


def close_worker_pools() -> None:
    """Stop the pools :func:`worker_pool` started (registered to run at exit)."""
    while _POOLS:
        _, pool = _POOLS.popitem()
        _stop(pool)


# A multiprocessing finalizer rather than atexit: a multiprocessing child (notebook 03's training
# processes) runs no atexit handlers, and on its way out it joins its non-daemon children, this
# pool's workers, which would wait forever for the executor to stop them. Its exit, and the main
# process's (multiprocessing registers that with atexit), run this before any join.
mp_util.Finalize(None, close_worker_pools, exitpriority=100)


def _run_local(fn, jobs, workers, progress, shared, desc, on_done) -> list:
    from concurrent.futures.process import BrokenProcessPool

    import_main = _from_main(fn)
    if import_main:
        _check_script_guard()
    pool = worker_pool(workers, import_main)
    try:
        try:
            results = pool.map(_Call(fn, shared), jobs)
            return _gather(results, len(jobs), progress, desc, on_done)
        except BrokenProcessPool as exc:
            raise WorkerDiedError(
                "a worker process of the local pool died (killed, e.g. by the out-of-memory "
                "killer, or it failed to start) and its job with it, so this call stops. Rerun "
                "it: collection and "
                "evaluations resume from what they saved; if memory ran out, use fewer workers "
                "(the config's workers / eval_workers).") from exc
    except BaseException:
        key = (workers, import_main)
        if _POOLS.get(key) is pool:
            del _POOLS[key]
        _stop(pool)
        raise


# ------------------------------------------------------------------------------ Ray

def _ray():
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is in the lock
        raise ImportError(f"{ENV_BACKEND}=ray needs the ray package: pip install ray "
                          "(pinned in environment.lock)") from exc
    return ray


def ray_init(workers: int | None = None, address: str | None = None) -> None:
    """Connect to Ray: ``address`` (default :func:`configure`'s, then ``OSIL_RAY_ADDRESS``) or,
    without one, start a local Ray with ``workers`` CPUs. Does nothing when already connected."""
    ray = _ray()
    if ray.is_initialized():
        return
    address = address or _settings["address"] or os.environ.get(ENV_ADDRESS)
    # osil's modules travel with the workers' PYTHONPATH, so a checkout that is not installed
    # runs its own code on the workers
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {"env_vars": {"PYTHONPATH": os.pathsep.join(
        p for p in (root, os.environ.get("PYTHONPATH")) if p),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        # the attention scoring's implementation this process keys its runs with (set once it
        # chose, osil.nn.scoring.implementation): workers compute with it or refuse
        **{k: os.environ[k] for k in ("OSIL_SCORING", "OSIL_BUILD_DIR") if os.environ.get(k)}}}
    kwargs: dict[str, Any] = {"runtime_env": env, "log_to_driver": False,
                              "include_dashboard": False}
    if address:
        ray.init(address=address, **kwargs)
    else:
        # a local Ray: a small object store (policies and demonstrations are megabytes)
        try:
            ray.init(num_cpus=workers or os.cpu_count(), object_store_memory=LOCAL_OBJECT_STORE,
                     **kwargs)
        except Exception as exc:
            ray.shutdown()  # what started of it
            # Ray's raylet gives its agents a fixed 15 s to start (ray-project/ray#65983): on a
            # machine whose cores are busy they can miss it, and Ray's own error says little
            raise RuntimeError(
                f"a local Ray did not start ({type(exc).__name__}: {exc}). On a busy machine "
                "Ray's agents can miss its fixed 15-s start-up deadline (see the raylet.out "
                "log under /tmp/ray/session_latest/logs): retry when fewer processes compete "
                "for the cores, point OSIL_RAY_ADDRESS at a running Ray, or use the local pool "
                f"({ENV_BACKEND}=local).") from exc


def ray_shutdown() -> None:
    """Disconnect from Ray (stops a local Ray that :func:`ray_init` started)."""
    ray = _ray()
    if ray.is_initialized():
        ray.shutdown()


def _ray_job(fn, job, shared, has_shared, sources):
    provenance.check_sources(sources)  # as the local pool's workers do
    return fn(job, shared) if has_shared else fn(job)


_REMOTE: dict[str, Any] = {}


def _run_ray(fn, jobs, workers, progress, shared, desc, on_done) -> list:
    from tqdm.auto import tqdm

    ray = _ray()
    ray_init(workers)
    remote = _REMOTE.get("job")
    if remote is None:
        remote = _REMOTE["job"] = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES,
                                             retry_exceptions=False)(_ray_job)
    ref = ray.put(shared) if shared is not None else None  # once per call, not once per job
    sources = provenance.keyed_sources()
    refs = [remote.remote(fn, job, ref, shared is not None, sources) for job in jobs]
    index = {r: i for i, r in enumerate(refs)}
    out: list = [None] * len(refs)
    bar = tqdm(total=len(refs), disable=not progress, leave=False, desc=desc)
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in done:
                out[index[r]] = ray.get(r)
                bar.update(1)
                if on_done is not None:
                    on_done(out[index[r]])
    except BaseException:
        for r in pending:
            with contextlib.suppress(Exception):
                ray.cancel(r, force=True)
        raise
    finally:
        bar.close()
    return out
