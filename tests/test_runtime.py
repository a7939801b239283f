"""imrl_jax.runtime: the single-threaded XLA switch refuses a live backend and restores the thread's affinity."""

import os
import subprocess
import sys

import jax
import pytest

from imrl_jax.runtime import single_threaded_xla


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
