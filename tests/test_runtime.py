"""imrl_jax.runtime: the single-threaded XLA switch refuses a live backend and restores the thread's affinity;
map_on_cores pins one process per core, queues calls beyond the cores and reports a worker's failure."""

import os
import subprocess
import sys

import jax
import pytest

from imrl_jax.runtime import cpu_cores, map_on_cores, single_threaded_xla


def test_refuses_once_the_backend_exists():
    jax.devices()  # the test process has a backend
    with pytest.raises(RuntimeError, match="before JAX creates its backend"):
        single_threaded_xla()


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="Linux only")
def test_fresh_process_gets_a_backend_and_its_affinity_back():
    code = ("import os; before = os.sched_getaffinity(0); from imrl_jax.runtime import single_threaded_xla; "
            "single_threaded_xla(); import jax, jax.numpy as jnp; "
            "print(os.sched_getaffinity(0) == before, float(jnp.arange(4.0).sum()))")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "6.0"]


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="Linux only")
def test_map_on_cores_pins_each_process_to_its_own_core():
    cores = cpu_cores()[:2]
    got = map_on_cores(os.sched_getaffinity, [((0,), {})] * len(cores))
    assert got == [{c} for c in cores]


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="Linux only")
def test_map_on_cores_raises_a_workers_error():
    with pytest.raises(RuntimeError, match=r"worker 0 \(core \d+\) failed:\nValueError: invalid literal"):
        map_on_cores(int, [(("x",), {})])
    # A failure in a queued call is reported too, with its index.
    with pytest.raises(RuntimeError, match=r"worker 2 \(core \d+\) failed"):
        map_on_cores(int, [(("1",), {}), (("2",), {}), (("y",), {})], cores=cpu_cores()[:1])
    with pytest.raises(ValueError, match="at least one core"):
        map_on_cores(int, [(("1",), {})], cores=[])


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="Linux only")
def test_more_calls_than_cores_queue_and_come_back_in_order():
    core = cpu_cores()[:1]
    assert map_on_cores(int, [((str(k),), {}) for k in range(4)], cores=core) == [0, 1, 2, 3]
    assert map_on_cores(os.sched_getaffinity, [((0,), {})] * 3, cores=core) == [set(core)] * 3
