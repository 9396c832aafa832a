"""The executor (osil.executor): the reused local pool, Ray, and scripts without a guard.

Every parallel phase must give the same results on either backend and for any number of
workers; the Ray tests start a local Ray with 2 CPUs once for the module."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from osil import executor as E
from osil.config import load_config
from osil.data.hdf5 import DemoFile
from osil.stacking.data import dataset as D
from osil.stacking.learning import evaluation as EV

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent


def _pid_and_square(job: dict) -> tuple[int, int]:
    if job.get("fail"):
        raise ValueError(f"job {job['x']} asked to fail")
    return os.getpid(), job["x"] ** 2


def _sigint_ignored(job) -> bool:
    import signal

    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN


def _dies(job: dict) -> int:
    import signal

    if job.get("die"):
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer does
    return job["x"]


def _scaled(job: dict, shared: dict) -> int:
    return job["x"] * shared["factor"]


# ------------------------------------------------------------------------------ local pool

def test_run_jobs_reuses_its_workers_and_keeps_job_order():
    E.close_worker_pools()
    jobs = [{"x": x} for x in range(6)]
    first = E.run_jobs(_pid_and_square, jobs, workers=2, progress=False)
    second = E.run_jobs(_pid_and_square, jobs, workers=2, progress=False)
    assert [s for _, s in first] == [s for _, s in second] == [x * x for x in range(6)]
    pool = E.worker_pids(E._POOLS[(2, False)])
    pids1, pids2 = {p for p, _ in first}, {p for p, _ in second}
    assert os.getpid() not in pids1 and pids1 <= pool and pids2 <= pool  # the same processes
    E.close_worker_pools()
    assert not E._POOLS


def test_a_failing_job_stops_the_pool_and_the_next_call_starts_a_fresh_one():
    E.close_worker_pools()
    E.run_jobs(_pid_and_square, [{"x": 1}, {"x": 2}], workers=2, progress=False)
    old = E._POOLS[(2, False)]
    with pytest.raises(ValueError, match="job 3 asked to fail"):
        E.run_jobs(_pid_and_square, [{"x": 2}, {"x": 3, "fail": True}], workers=2,
                   progress=False)
    assert (2, False) not in E._POOLS  # dropped: it could still be running this call's jobs
    out = E.run_jobs(_pid_and_square, [{"x": 4}, {"x": 5}], workers=2, progress=False)
    assert [s for _, s in out] == [16, 25] and E._POOLS[(2, False)] is not old
    E.close_worker_pools()


def test_a_worker_killed_mid_call_stops_the_call_instead_of_hanging():
    import signal

    def hung(*_):
        raise AssertionError("run_jobs still waiting 60 s after its worker was killed")

    E.close_worker_pools()
    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    try:
        with pytest.raises(E.WorkerDiedError, match="worker process of the local pool died"):
            E.run_jobs(_dies, [{"x": 1}, {"x": 2, "die": True}, {"x": 3}], 2, progress=False)
        assert (2, False) not in E._POOLS  # dropped, its workers stopped
        assert E.run_jobs(_dies, [{"x": 4}, {"x": 5}], 2, progress=False) == [4, 5]
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        E.close_worker_pools()


def test_shared_inputs_reach_every_job_and_on_done_sees_each_result():
    seen = []
    out = E.run_jobs(_scaled, [{"x": x} for x in range(5)], 2, progress=False,
                     shared={"factor": 3}, on_done=seen.append)
    assert out == seen == [0, 3, 6, 9, 12]
    assert E.run_jobs(_scaled, [{"x": 2}], 1, progress=False, shared={"factor": 5}) == [10]


def test_pool_workers_leave_interrupts_to_the_parent():
    """A kernel interrupt or shutdown signals the whole process group: the workers ignore it
    (the parent stops the pool), so no worker prints a KeyboardInterrupt traceback."""
    E.close_worker_pools()
    assert E.run_jobs(_sigint_ignored, [0, 1], 2, progress=False) == [True, True]
    E.close_worker_pools()


def test_bad_backend_and_workers_are_refused(monkeypatch):
    monkeypatch.setenv(E.ENV_BACKEND, "dask")
    with pytest.raises(ValueError, match="OSIL_EXECUTOR='dask' is not a backend"):
        E.run_jobs(_pid_and_square, [{"x": 1}], 1)
    monkeypatch.delenv(E.ENV_BACKEND)
    with pytest.raises(ValueError, match="unknown executor backend"):
        E.configure("spark")
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        E.run_jobs(_pid_and_square, [{"x": 1}], 0)


# ------------------------------------------------------------------------------ scripts

def _run_script(tmp_path: Path, body: str, timeout: float = 120) -> subprocess.CompletedProcess:
    script = tmp_path / "script.py"
    script.write_text(textwrap.dedent(body))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(HERE)])}
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=tmp_path)


def test_a_script_without_a_guard_runs_osil_jobs_on_the_pool(tmp_path):
    """The spawn start would import the script in every worker, which would start the pool
    again there: without the fix this hangs, printing 'bootstrapping phase' errors."""
    done = _run_script(tmp_path, """
        import math
        from osil.executor import run_jobs
        print("result", run_jobs(math.factorial, [3, 4, 5], 2, progress=False))
        print("result", run_jobs(math.factorial, [6, 7], 2, progress=False))
    """, timeout=90)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("result") == 2  # the script ran once, not again in the workers
    assert "[6, 24, 120]" in done.stdout and "[720, 5040]" in done.stdout
    assert "bootstrapping" not in done.stderr


def test_processes_of_the_spawn_context_do_not_run_a_script_again(tmp_path):
    """What notebook 03's training processes start with (``experiment.run``)."""
    done = _run_script(tmp_path, """
        import os
        from osil.executor import spawn_context
        print("script ran")
        p = spawn_context().Process(target=os.getpid)
        p.start()
        p.join()
        print("exit code", p.exitcode)
    """, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("script ran") == 1 and "exit code 0" in done.stdout


def _pool_then_return() -> None:
    """A child process's work: a call on the local pool, whose workers stay up afterwards."""
    E.run_jobs(_pid_and_square, [{"x": 1}, {"x": 2}], 2, progress=False)


def test_a_child_process_that_used_the_pool_exits(tmp_path):
    """What notebook 03's training processes do. A multiprocessing child runs no atexit
    handlers and joins its non-daemon children (the pool's workers) on its way out: unless the
    pool is stopped first, it waits for them forever."""
    done = _run_script(tmp_path, """
        from osil.executor import spawn_context
        import test_executor

        p = spawn_context().Process(target=test_executor._pool_then_return)
        p.start()
        p.join(120)  # seconds: it exits in ~20 s on 2 cores; a hang never does
        print("alive", p.is_alive(), "exit code", p.exitcode)
        if p.is_alive():
            p.kill()  # its workers die with it
    """, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "alive False exit code 0" in done.stdout, done.stdout + done.stderr[-2000:]


def test_a_script_job_function_without_a_guard_is_refused_at_once(tmp_path):
    done = _run_script(tmp_path, """
        from osil.executor import run_jobs

        def double(x):
            return 2 * x

        print(run_jobs(double, [1, 2, 3], 2, progress=False))
    """, timeout=60)
    assert done.returncode != 0
    assert "ScriptGuardError" in done.stderr and 'if __name__ == "__main__":' in done.stderr


def test_a_guarded_script_with_its_own_job_function_runs(tmp_path):
    done = _run_script(tmp_path, """
        from osil.executor import run_jobs

        def double(x):
            return 2 * x

        if __name__ == "__main__":
            print("result", run_jobs(double, [1, 2, 3], 2, progress=False))
    """, timeout=90)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "result [2, 4, 6]" in done.stdout


# ------------------------------------------------------------------------------ Ray

@pytest.fixture(scope="module")
def ray_local():
    pytest.importorskip("ray")
    old = os.environ.get("PYTHONPATH")
    # the workers import this test module (the job functions below) and osil from this checkout
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(HERE), old) if p)
    E.ray_shutdown()
    E.ray_init(workers=2)
    yield
    E.ray_shutdown()
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old


def _trained_spec():
    """A briefly trained policy whose episodes end in different ways (as in test_provenance)."""
    from osil.stacking.learning.network import StackingNetConfig
    from osil.stacking.learning.policy import PairSampler, build_net, loss_fn, make_batch_fn
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load
    from osil.train import Trainer

    def demos_of(layout, n):
        out = []
        for seed in range(n):
            env = load(layout, seed=seed)
            rng = np.random.default_rng(seed)
            ep = run_episode(env, ScriptedPolicy.for_env(env, noise_std=0.0, rng=rng), rng)
            out.append(D.episode_to_demo(ep, {"seed": seed},
                                         clean=ep["actions"]))
        return out

    demos = {"ab_c": demos_of("ab c", 2), "a_bc": demos_of("a bc", 2), "abc": demos_of("abc", 2)}
    net = build_net(StackingNetConfig(D=32, heads=2, nbr_heads=2, hidden=(128, 128),
                                      dropout_p=0.8), demos, seed=0, batch_tasks=2,
                    pairs_per_demo=4)
    trainer = Trainer(net, make_batch_fn(PairSampler(demos, 2, 4)), loss_fn, seed=0,
                      device="cpu")
    trainer.fit(60, progress=False)
    return EV.NetSpec.from_net(trainer.model, copies=4, seed=11), demos


class DyingSpec:
    """A policy spec whose first actor kills its worker process (a lost machine, an OOM kill),
    once: ``marker`` records that it happened."""

    def __init__(self, spec, marker: str):
        self.spec, self.marker = spec, marker

    def actor(self, episodes):
        if not os.path.exists(self.marker):
            Path(self.marker).write_text(str(os.getpid()))
            os._exit(1)
        return self.spec.actor(episodes)


def _compare(runs: dict, key_ref) -> None:
    ref = runs[key_ref]
    for key, rows in runs.items():
        assert [r["outcome"] for r in rows] == [r["outcome"] for r in ref], key
        assert [r["steps"] for r in rows] == [r["steps"] for r in ref], key
        if "trajectory" in ref[0]:
            for r, q in zip(rows, ref):
                np.testing.assert_array_equal(r["trajectory"]["actions"],
                                              q["trajectory"]["actions"], err_msg=str(key))


@pytest.mark.slow
def test_evaluation_and_dagger_rollouts_are_the_same_on_ray_and_the_local_pool(
        ray_local, tmp_path):
    """An evaluation whose episodes end in different ways, and DAgger rollouts (recorded
    trajectories, expert mixing), with 1 and 2 workers on each backend (1 worker runs in the
    calling process on either); then the same with a Ray worker killed mid-job (the task is
    retried; nothing is lost or duplicated)."""
    learned, demos = _trained_spec()
    eps = EV.make_episodes(demos, 3, seed=3)
    # an evaluation (the noisy demonstrator: timeouts and manipulation failures), then DAgger
    # rollouts of the learned policy (expert mixing: successes too)
    for spec, record in ((EV.ScriptedSpec(1.0), False), (learned, True)):
        beta = 0.5 if record else 0.0
        runs = {}
        for backend in ("local", "ray"):
            E.configure(backend)
            for workers in (1, 2):
                rows, _ = EV.run_episodes(spec, eps, workers=workers, batch_envs=4,
                                          record=record, expert_beta=beta)
                runs[(backend, workers)] = rows
        E.configure("ray")
        marker = tmp_path / f"killed_{record}"
        try:
            rows, _ = EV.run_episodes(DyingSpec(spec, str(marker)), eps, workers=2,
                                      batch_envs=4, record=record, expert_beta=beta)
        finally:
            E.configure(None)
        assert marker.exists()  # a worker did die
        runs[("ray, a worker killed", 2)] = rows
        outcomes = [r["outcome"] for r in runs[("local", 1)]]
        assert len(set(outcomes)) > 1, outcomes  # episodes that end in different ways
        assert len(runs[("ray", 2)]) == len(eps)
        _compare(runs, ("local", 1))


@pytest.mark.slow
def test_collection_is_the_same_on_ray_and_the_local_pool(ray_local, tmp_path, monkeypatch):
    """Demonstration collection (ci shards of the real stacking world) on the local pool with
    1 and 2 workers and on Ray with 1 and 2 (collection goes through Ray whatever ``workers``
    says): the same file, demonstration by demonstration."""
    import dataclasses

    cfg = dataclasses.replace(load_config("stacking_data", "ci"), demos_per_task=2,
                              test_demos_per_task=1, demos_per_shard=1)
    files = {}
    for backend, workers in (("local", 1), ("local", 2), ("ray", 1), ("ray", 2)):
        monkeypatch.setenv("OSIL_CACHE_DIR", str(tmp_path / f"{backend}{workers}"))
        E.configure(backend)
        try:
            files[(backend, workers)] = DemoFile(D.get_dataset(
                dataclasses.replace(cfg, workers=workers), "train", progress=False)).load_all()
        finally:
            E.configure(None)
    ref = files[("local", 1)]
    assert sum(len(v) for v in ref.values()) >= 4
    for key, got in files.items():
        assert sorted(got) == sorted(ref), key
        for task in ref:
            for a, b in zip(ref[task], got[task]):
                np.testing.assert_array_equal(a.actions, b.actions, err_msg=str(key))
                for k in a.obs:
                    np.testing.assert_array_equal(a.obs[k], b.obs[k])


def test_ray_puts_shared_inputs_once_per_call(ray_local, monkeypatch):
    import ray

    puts = []
    real = ray.put
    monkeypatch.setattr(ray, "put", lambda value, **kw: puts.append(1) or real(value, **kw))
    out = E.run_jobs(_scaled, [{"x": x} for x in range(6)], 2, progress=False,
                     shared={"factor": np.ones(10)[0] * 2}, backend_name="ray")
    assert out == [0, 2, 4, 6, 8, 10] and len(puts) == 1


def test_a_local_ray_that_does_not_start_says_what_to_do(monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.setattr(ray, "is_initialized", lambda: False)

    def timed_out(**kw):
        raise Exception("The current node timed out during startup.")

    monkeypatch.setattr(ray, "init", timed_out)
    monkeypatch.setattr(ray, "shutdown", lambda: None)
    monkeypatch.delenv(E.ENV_ADDRESS, raising=False)
    with pytest.raises(RuntimeError, match="a local Ray did not start .*OSIL_EXECUTOR=local"):
        E.ray_init(workers=2)


def test_ray_workers_get_the_scoring_implementation_the_caller_keys_with(monkeypatch):
    """A Ray worker on another node must compute with the attention scoring the run key names
    (or refuse): the caller's choice travels in the workers' environment."""
    ray = pytest.importorskip("ray")
    seen = {}
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: seen.update(kw))
    monkeypatch.delenv(E.ENV_ADDRESS, raising=False)
    monkeypatch.setenv("OSIL_SCORING", "torch")
    E.ray_init(workers=1)
    assert seen["runtime_env"]["env_vars"]["OSIL_SCORING"] == "torch"


def test_a_failing_job_raises_its_error_under_ray(ray_local):
    with pytest.raises(Exception, match="job 3 asked to fail"):
        E.run_jobs(_pid_and_square, [{"x": 2}, {"x": 3, "fail": True}], 2, progress=False,
                   backend_name="ray")


# A run keys its results, then one of the keyed modules is edited before its workers start:
# the workers would run the edited code and store what it computes under the old code's key.
_EDIT_AFTER_KEYING = """
import os, sys, time
sys.path.insert(0, {root!r})
import osil
from osil import executor, provenance
assert osil.__file__.startswith({root!r}), osil.__file__
provenance.code_version("stacking_data")  # the run computes its keys
time.sleep(0.05)
with open(os.path.join({root!r}, "osil", "stacking", "world", "layouts.py"), "a") as f:
    f.write("\\nEDITED_AFTER_KEYING = 1\\n")
from osil.stacking.data.dataset import task_name
if {backend!r} == "ray":
    executor.ray_init(workers=1)
try:
    out = executor.run_jobs(task_name, ["ab", "abc"], workers={workers}, progress=False,
                            backend_name={backend!r})
except provenance.SourceChangedError as e:
    print("refused:", "osil.stacking.world.layouts" in str(e), "restart" in str(e.args[0]))
else:
    print("ran:", out)
"""


def _edit_after_keying(tmp_path, backend: str, workers: int) -> str:
    import shutil

    shutil.copytree(ROOT / "osil", tmp_path / "osil",
                    ignore=shutil.ignore_patterns("__pycache__"))
    script = _EDIT_AFTER_KEYING.format(root=str(tmp_path), backend=backend, workers=workers)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


def test_a_worker_that_imported_a_module_edited_after_keying_refuses_its_job(tmp_path):
    """The local pool's workers start after the edit: each checks the sources its parent keyed
    with before running a job (osil.provenance.check_sources)."""
    assert _edit_after_keying(tmp_path, "local", 2) == "refused: True True"


@pytest.mark.slow
def test_a_ray_worker_that_imported_a_module_edited_after_keying_refuses_its_job(tmp_path):
    pytest.importorskip("ray")
    assert _edit_after_keying(tmp_path, "ray", 1) == "refused: True True"
