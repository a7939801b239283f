"""Executors (imrl_jax.runtime.executor): the local process pool pins one process per core and reports a failed
call or a dead worker naming the call; Ray runs the same calls; bad input (an unknown backend, an unreachable Ray
address) fails within seconds; a sweep and a small Figure 7 give identical arrays on local processes and on Ray,
and resume after the driver is killed (SIGKILL) without rerunning finished work, on both backends.

One Ray cluster serves the whole module (a start costs 5–15 s): a single test starts it, and the killed drivers,
subprocesses started beside the test's own work, connect to it rather than starting their own."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from configs import flat_config
from test_kill_resume import SWEEP, assert_same_development, assert_same_snapshots
from test_lane_pool import CFG, pool_settings

from imrl_jax import files
from imrl_jax.agents import protocol as PR
from imrl_jax.agents.development import load_results
from imrl_jax.runtime import executor as EX
from imrl_jax.runtime import lane_pool as P
from imrl_jax.sweep import run_sweep

ray = pytest.importorskip("ray")
TESTS = Path(__file__).resolve().parent
FLAT = flat_config(n_episodes=3, chunk_steps=300, env=CFG.protocol.env)


def test_bad_input_fails_within_seconds(tmp_path):
    with pytest.raises(ValueError, match="unknown executor 'slurm'; choose one of local, ray"):
        EX.make_executor("slurm")
    with pytest.raises(ValueError, match="needs --executor ray"):
        EX.make_executor("local", address="127.0.0.1:6379")
    with pytest.raises(ValueError, match="must be host:port"):
        EX.check_ray_address("nohost")
    # the scripts (side by side): an argparse error (exit status 2) before any work
    t = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, str(TESTS.parent / "experiments/paper/fig7_tasks.py"), "--quick",
                               "--out", str(tmp_path / "fig7"), "--runs", str(tmp_path / "runs"), *argv],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for argv in (["--executor", "slurm"], ["--executor", "ray", "--ray-address", "127.0.0.1:9"])]
    t_connect = time.perf_counter()
    with pytest.raises(ConnectionError, match="cannot reach a Ray cluster at 127.0.0.1:9"):
        EX.make_executor("ray", address="127.0.0.1:9")
    assert time.perf_counter() - t_connect < EX.CONNECT_TIMEOUT_S + 2
    for proc in procs:
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, err[-2000:]
        assert "slurm" in err or "cannot reach a Ray cluster" in err
    assert time.perf_counter() - t < 60 and not (tmp_path / "runs").exists()


@pytest.fixture(scope="module")
def straight_sweep(tmp_path_factory):
    """The sweep's configs one after another in the test process."""
    return run_sweep(SWEEP, tmp_path_factory.mktemp("straight"), progress=False)


def _assert_same_sweep(got, straight) -> None:
    assert [f.name for f in got] == [f.name for f in straight]
    for fa, fb in zip(got, straight, strict=True):
        assert_same_development(load_results(fa), load_results(fb))
        assert_same_snapshots(fa, fb, [2_000])
        assert not (fa / "parts").exists() and not list(fa.glob(".*.tmp"))


def _pool(tmp_path, ex, **kw):
    """The lane pool of a small Figure 7 (two settings and the flat agent, unless finished) on `ex`."""
    _, seeds, items, cap = pool_settings(tmp_path)
    flat = None if files.is_finished(tmp_path / "flat") else (FLAT, [0, 1], tmp_path / "flat")
    written = P.run_pool(CFG, items, cap, ex, batch=2, progress=False, flat=flat,
                         checkpoint=tmp_path / "pool_checkpoint.npz", **kw)
    return written, seeds


def _collected(tmp_path, seeds) -> dict:
    out = {k: P.collect(CFG, k, seeds[k], tmp_path / k) for k in seeds}
    out["flat"] = PR.load_task_results(tmp_path / "flat")
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        for name in ("steps_per_episode", "tasks", "solved"):
            np.testing.assert_array_equal(getattr(a[k], name), getattr(b[k], name), err_msg=f"{k} {name}")


@pytest.fixture(scope="module")
def inline_pool(tmp_path_factory):
    """The lane pool run in the test process (an in-process executor): each setting's and the flat agent's
    arrays."""
    ref = tmp_path_factory.mktemp("inline")
    _pool(ref, EX.InlineExecutor())
    return _collected(ref, pool_settings(ref)[1])


def _executor(backend: str, address: str):
    """The killed drivers' executor: local processes, or two workers on the test's Ray cluster (on this
    machine, so its workers see the driver's files)."""
    if backend == "local":
        return EX.make_executor("local")
    ex = EX.make_executor("ray", workers=2, address=address)
    ex.shared_files = True
    return ex


# The children: the driver of a sweep (of a lane pool) on `backend`, killed by SIGKILL at its nth write of a
# metrics file (of the pool's checkpoint, after the first lane finished), leaving half a file under its temporary
# name, as a kill in the middle of np.savez leaves it. argv: tests folder, backend, out, n, Ray address.
SWEEP_CHILD = r"""
import os, signal, sys
sys.path.insert(0, sys.argv[1])
from imrl_jax import files
real, seen = files._atomic_write, []
def dying(path, write):
    if path.name == "metrics.npz" and path.parent.parent.name == "development":
        seen.append(path)
        if len(seen) == int(sys.argv[4]):
            files._tmp_name(path).write_bytes(b"PK\x03\x04 half a file")
            os.kill(os.getpid(), signal.SIGKILL)
    return real(path, write)
files._atomic_write = dying
from test_kill_resume import SWEEP
import test_executor as T
from imrl_jax.sweep import run_sweep
run_sweep(SWEEP, sys.argv[3], progress=False, executor=T._executor(sys.argv[2], sys.argv[5]))
"""

POOL_CHILD = r"""
import os, signal, sys
sys.path.insert(0, sys.argv[1])
from imrl_jax import files
real, seen = files._atomic_write, []
def dying(path, write):
    if path.name == "pool_checkpoint.npz" and list(path.parent.glob("*/lane_*.npz")):
        seen.append(path)
        if len(seen) == int(sys.argv[4]):
            files._tmp_name(path).write_bytes(b"PK\x03\x04 half a file")
            os.kill(os.getpid(), signal.SIGKILL)
    return real(path, write)
files._atomic_write = dying
import test_executor as T
from pathlib import Path
T._pool(Path(sys.argv[3]), T._executor(sys.argv[2], sys.argv[5]), segment_s=0.0, end_segment_s=0.0,
        checkpoint_every_s=0.0)
"""


def _start_killed(child: str, backend: str, out: Path, nth: int, address: str = "") -> tuple:
    """Start a killed driver beside the test's own work; its output goes to files (a full pipe would stop it)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("RAY_ADDRESS", None)
    log = out.parent / f"{out.name}.log"
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        proc = subprocess.Popen([sys.executable, "-c", child, str(TESTS), backend, str(out), str(nth), address],
                                stdout=f, stderr=subprocess.STDOUT, text=True, env=env)
    return proc, log


def _wait_killed(started: tuple) -> None:
    proc, log = started
    proc.wait(timeout=600)
    assert proc.returncode == -signal.SIGKILL, log.read_text()[-3000:]


def _stop(started: tuple) -> None:
    if started[0].poll() is None:
        started[0].kill()
        started[0].wait()


def _resume_killed_sweep(started: tuple, out: Path, ex, straight) -> None:
    """The sweep's driver was killed writing the second config's metrics: the sweep run again on `ex` gives the
    straight sweep's arrays and does not rerun the finished config."""
    _wait_killed(started)
    folders = sorted((out / "development").iterdir())
    done = [f for f in folders if files.is_finished(f)]
    assert len(folders) == 2 and len(done) == 1  # killed writing the second config's metrics
    before = {p.name: p.stat().st_mtime_ns for p in done[0].iterdir()}
    got = run_sweep(SWEEP, out, progress=False, executor=ex)
    assert {p.name: p.stat().st_mtime_ns for p in done[0].iterdir()} == before  # the finished one was not rerun
    _assert_same_sweep(got, straight)


def _resume_killed_pool(started: tuple, out: Path, ex, want: dict) -> None:
    """The pool's driver was killed at a checkpoint after a lane finished: the pool run again on `ex` keeps the
    finished lanes' files, runs no finished lane again, and gives the in-process pool's arrays."""
    _wait_killed(started)
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/lane_*.npz")}
    assert (out / "pool_checkpoint.npz").exists() and before  # started lanes and finished ones kept
    written, seeds = _pool(out, ex, segment_s=0.5, end_segment_s=0.5)
    assert not {str(p) for p in before} & set(written)  # no finished lane ran again
    assert {p: p.stat().st_mtime_ns for p in before} == before
    _assert_same(_collected(out, seeds), want)
    assert not (out / "pool_checkpoint.npz").exists() and not list(out.glob(".*.tmp"))
    assert files.is_finished(out / "flat")


def test_local_processes_give_the_same_sweep_and_lane_pool_and_resume_a_killed_pool(tmp_path, straight_sweep,
                                                                                    inline_pool):
    """On local processes: the sweep equals the straight sweep; the Figure 7 lane pool (two settings of other
    capacities and the flat agent, short segments so that lanes move between workers) equals the in-process
    pool; a pool whose driver was killed resumes to it. (A killed sweep: tests/test_kill_resume.py, the same
    driver code.)"""
    killed = _start_killed(POOL_CHILD, "local", tmp_path / "killed", 1)
    try:
        with EX.make_executor("local") as ex:
            _assert_same_sweep(run_sweep(SWEEP, tmp_path / "sweep", progress=False, executor=ex), straight_sweep)
            _, seeds = _pool(tmp_path / "pool", ex, segment_s=1.0, end_segment_s=0.5)
            _assert_same(_collected(tmp_path / "pool", seeds), inline_pool)
            assert not (tmp_path / "pool" / "pool_checkpoint.npz").exists()
            _resume_killed_pool(killed, tmp_path / "killed", ex, inline_pool)
    finally:
        _stop(killed)


def test_ray_runs_calls_reports_failures_and_resumes_killed_drivers(tmp_path, straight_sweep, inline_pool,
                                                                   monkeypatch):
    """On one local Ray: calls, a failed call and a dead worker named by their labels; the sweep and the lane pool
    equal the straight sweep and the in-process pool; a sweep and a pool whose drivers (on the same cluster) were
    killed resume without rerunning finished work and give the same arrays."""
    if ray.is_initialized():
        ray.shutdown()
    # 6 CPUs: two workers for this process and two for each killed driver
    ray.init(num_cpus=6, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"JAX_PLATFORMS": "cpu"}})
    started, ex = [], None
    try:
        address = ray.get_runtime_context().gcs_address
        started.append(_start_killed(SWEEP_CHILD, "ray", tmp_path / "sweep_killed", 2, address))
        started.append(_start_killed(POOL_CHILD, "ray", tmp_path / "pool_killed", 1, address))
        with monkeypatch.context() as m:  # one worker per CPU of the cluster: here the two of this process
            m.setattr(ray, "cluster_resources", lambda: {"CPU": 2.0})
            ex = EX.make_executor("ray")
        assert ex.workers == 2 and ex.name == "ray" and ex.shared_files
        assert ex.map(int, [((str(k),), {}) for k in range(5)]) == [0, 1, 2, 3, 4]
        with pytest.raises(EX.ExecutorError, match=r"seeds 3-4 failed: .*invalid literal"):
            ex.map(int, [(("x",), {})], labels=["seeds 3-4"])
        t = time.perf_counter()
        with pytest.raises(EX.ExecutorError, match=r"lanes a/0: its Ray worker died and it was retried 1 times"):
            ex.submit(os._exit, 3, label="lanes a/0").result(timeout=120)
        assert time.perf_counter() - t < 60
        assert ex.map(int, [(("7",), {}), (("8",), {})]) == [7, 8]  # a new worker in the dead one's place
        _assert_same_sweep(run_sweep(SWEEP, tmp_path / "sweep", progress=False, executor=ex), straight_sweep)
        _, seeds = _pool(tmp_path / "pool", ex, segment_s=1.0, end_segment_s=0.5)
        _assert_same(_collected(tmp_path / "pool", seeds), inline_pool)
        assert not (tmp_path / "pool" / "pool_checkpoint.npz").exists()
        _resume_killed_sweep(started[0], tmp_path / "sweep_killed", ex, straight_sweep)
        _resume_killed_pool(started[1], tmp_path / "pool_killed", ex, inline_pool)
    finally:
        for s in started:
            _stop(s)
        if ex is not None:
            ex.close()
        ray.shutdown()
