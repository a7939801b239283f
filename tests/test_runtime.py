"""imrl_jax.runtime: the single-threaded XLA switch restores the thread's affinity; the local executor pins one
process per core, queues calls beyond its workers, and reports a failed call or a dead worker naming the call
(tests/test_executor.py: the same on Ray, bit-identical sweeps and lane pools on both)."""

import os
import subprocess
import sys
import time

import pytest

from imrl_jax.runtime import executor as EX
from imrl_jax.runtime import single_threaded_xla

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="Linux only")


def test_fresh_process_gets_a_backend_and_its_affinity_back():
    code = ("import os; before = os.sched_getaffinity(0); from imrl_jax.runtime import single_threaded_xla; "
            "single_threaded_xla(); import jax, jax.numpy as jnp; "
            "print(os.sched_getaffinity(0) == before, float(jnp.arange(4.0).sum()))")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "6.0"]
    before = os.sched_getaffinity(0)
    single_threaded_xla()  # the test process has a backend: nothing changes, its affinity stays
    assert os.sched_getaffinity(0) == before


def _affinity(_):
    return sorted(os.sched_getaffinity(0))


def test_local_workers_are_pinned_and_a_failure_or_a_dead_worker_names_its_call():
    with EX.make_executor("local", workers=2) as ex:
        assert ex.workers == min(2, len(EX.cpu_cores()))
        got = ex.map(_affinity, [((i,), {}) for i in range(4)])  # more calls than workers: they queue, in order
        assert all(len(a) == 1 for a in got)  # each worker on one core of its own: one XLA thread
        assert {a[0] for a in got} <= set(EX.cpu_cores())
        assert ex.map(int, [((str(k),), {}) for k in range(5)]) == [0, 1, 2, 3, 4]
        with pytest.raises(EX.ExecutorError, match=r"seeds 3-4 failed: ValueError: invalid literal"):
            ex.map(int, [(("x",), {})], labels=["seeds 3-4"])
        t = time.perf_counter()
        with pytest.raises(EX.ExecutorError, match=r"lanes a/0, a/1: its worker process died .* retried 1 times"):
            ex.submit(os._exit, 3, label="lanes a/0, a/1").result()
        assert time.perf_counter() - t < 60
        assert ex.map(int, [(("7",), {})]) == [7]  # a fresh pool after the dead worker
    with pytest.raises(ValueError, match="at least one core"):
        EX.make_executor("local", cores=[])
    with pytest.raises(ValueError, match="workers must be a positive int"):
        EX.make_executor("local", workers=0)


def test_the_ray_executor_without_ray_names_the_extra_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, installed or not
    with pytest.raises(ImportError, match=r"needs Ray: pip install -e \"\.\[cluster\]\""):
        EX.make_executor("ray")
    with pytest.raises(ValueError, match="unknown executor 'slurm'; choose one of local, ray"):
        EX.make_executor("slurm")
