"""Executors (imrl_jax.runtime.executor): the local process pool pins one process per core and reports a failed
call or a dead worker naming the call; Ray runs the same calls; bad input (an unknown backend, an unreachable Ray
address) fails within seconds; a sweep and a small Figure 7 give identical arrays on local processes and on Ray,
and resume after the driver is killed (SIGKILL) without rerunning finished work, on both backends."""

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


@pytest.fixture(scope="module")
def ray_ex():
    """One local Ray of 2 CPUs for the module (a start costs 5–15 s)."""
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"JAX_PLATFORMS": "cpu"}})
    ex = EX.make_executor("ray")
    yield ex
    ex.close()
    ray.shutdown()


@pytest.fixture(scope="module")
def local_ex():
    with EX.make_executor("local") as ex:
        yield ex


def test_bad_input_fails_within_seconds(tmp_path):
    with pytest.raises(ValueError, match="unknown executor 'slurm'; choose one of local, ray"):
        EX.make_executor("slurm")
    with pytest.raises(ValueError, match="needs --executor ray"):
        EX.make_executor("local", address="127.0.0.1:6379")
    with pytest.raises(ValueError, match="must be host:port"):
        EX.check_ray_address("nohost")
    t = time.perf_counter()
    with pytest.raises(ConnectionError, match="cannot reach a Ray cluster at 127.0.0.1:9"):
        EX.make_executor("ray", address="127.0.0.1:9")
    assert time.perf_counter() - t < EX.CONNECT_TIMEOUT_S + 2
    # the scripts: an argparse error (exit status 2) before any work
    for argv in (["--executor", "slurm"], ["--executor", "ray", "--ray-address", "127.0.0.1:9"]):
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, str(TESTS.parent / "experiments/paper/fig7_tasks.py"), "--quick",
                               "--out", str(tmp_path / "fig7"), "--runs", str(tmp_path / "runs"), *argv],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr[-2000:]
        assert "slurm" in proc.stderr or "cannot reach a Ray cluster" in proc.stderr
        assert time.perf_counter() - t < 60 and not (tmp_path / "runs").exists()


def test_ray_runs_calls_and_reports_a_failure_or_a_dead_worker(ray_ex):
    assert ray_ex.workers == 2 and ray_ex.name == "ray"
    assert ray_ex.map(int, [((str(k),), {}) for k in range(5)]) == [0, 1, 2, 3, 4]
    with pytest.raises(EX.ExecutorError, match=r"seeds 3-4 failed: .*invalid literal"):
        ray_ex.map(int, [(("x",), {})], labels=["seeds 3-4"])
    t = time.perf_counter()
    with pytest.raises(EX.ExecutorError, match=r"lanes a/0: its Ray worker died and it was retried 1 times"):
        ray_ex.submit(os._exit, 3, label="lanes a/0").result(timeout=120)
    assert time.perf_counter() - t < 60
    assert ray_ex.map(int, [(("7",), {}), (("8",), {})]) == [7, 8]  # a new worker in the dead one's place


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


def test_a_sweep_gives_the_same_arrays_on_local_processes_and_on_ray(tmp_path, local_ex, ray_ex, straight_sweep):
    for name, ex in (("local", local_ex), ("ray", ray_ex)):
        _assert_same_sweep(run_sweep(SWEEP, tmp_path / name, progress=False, executor=ex), straight_sweep)


# The child: a sweep's driver on `backend`, killed by SIGKILL at its nth write of a metrics file.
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
from imrl_jax.runtime import executor as EX
from imrl_jax.sweep import run_sweep
kw = {"num_cpus": 2} if sys.argv[2] == "ray" else {}
run_sweep(SWEEP, sys.argv[3], progress=False, executor=EX.make_executor(sys.argv[2], **kw))
"""


@pytest.mark.parametrize("backend", ["ray"])  # local: the same driver code (and tests/test_kill_resume.py)
def test_a_sweep_whose_driver_is_killed_resumes_without_rerunning_finished_configs(tmp_path, backend, request,
                                                                                  straight_sweep):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.run([sys.executable, "-c", SWEEP_CHILD, str(TESTS), backend, str(tmp_path), "2"],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    folders = sorted((tmp_path / "development").iterdir())
    done = [f for f in folders if files.is_finished(f)]
    assert len(folders) == 2 and len(done) == 1  # killed writing the second config's metrics
    before = {p.name: p.stat().st_mtime_ns for p in done[0].iterdir()}
    ex = request.getfixturevalue("ray_ex" if backend == "ray" else "local_ex")
    got = run_sweep(SWEEP, tmp_path, progress=False, executor=ex)
    assert {p.name: p.stat().st_mtime_ns for p in done[0].iterdir()} == before  # the finished one was not rerun
    _assert_same_sweep(got, straight_sweep)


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


def test_the_lane_pool_gives_the_same_arrays_on_local_processes_and_on_ray(tmp_path, local_ex, ray_ex):
    """The Figure 7 lane pool (two settings of other capacities and the flat agent) on each backend, short
    segments so that lanes move between workers: each setting's arrays equal the in-process run's."""
    ref = tmp_path / "inline"
    _pool(ref, EX.InlineExecutor())
    want = _collected(ref, pool_settings(ref)[1])
    for name, ex in (("local", local_ex), ("ray", ray_ex)):
        _, seeds = _pool(tmp_path / name, ex, segment_s=1.0, end_segment_s=0.5)
        _assert_same(_collected(tmp_path / name, seeds), want)
        assert not (tmp_path / name / "pool_checkpoint.npz").exists()


# The child: the driver of a lane pool on `backend`, killed by SIGKILL at its nth checkpoint write after the first
# lane finished (half a file under its temporary name, as a kill in the middle of np.savez leaves it).
CHILD = r"""
import os, signal, sys
sys.path.insert(0, sys.argv[1])
from imrl_jax import files
from imrl_jax.runtime import executor as EX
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
kw = {"num_cpus": 2} if sys.argv[2] == "ray" else {}
ex = EX.make_executor(sys.argv[2], **kw)
T._pool(Path(sys.argv[3]), ex, segment_s=0.0, end_segment_s=0.0, checkpoint_every_s=0.0)
"""


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_lane_pool_whose_driver_is_killed_resumes_without_rerunning_finished_lanes(tmp_path, backend, request):
    out = tmp_path / "killed"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.run([sys.executable, "-c", CHILD, str(TESTS), backend, str(out), "1"], capture_output=True,
                          text=True, timeout=300, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/lane_*.npz")}
    assert (out / "pool_checkpoint.npz").exists() and before  # started lanes and finished ones kept
    ex = request.getfixturevalue("ray_ex" if backend == "ray" else "local_ex")
    written, seeds = _pool(out, ex, segment_s=0.5, end_segment_s=0.5)
    assert not {str(p) for p in before} & set(written)  # no finished lane ran again
    assert {p: p.stat().st_mtime_ns for p in before} == before
    ref = tmp_path / "straight"
    _pool(ref, EX.InlineExecutor())
    _assert_same(_collected(out, seeds), _collected(ref, seeds))
    assert not (out / "pool_checkpoint.npz").exists() and not list(out.glob(".*.tmp"))
    assert files.is_finished(out / "flat")
