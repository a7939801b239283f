"""Process-level settings of the JAX CPU runtime: one single-threaded XLA process per core.

`single_threaded_xla()` makes XLA's CPU backend run each computation on one thread. XLA splits larger loops across
its intra-op threads ("outer_dimension_partitions" in the compiled HLO); for IFIGE's loop of small
(n_v × C) operations the hand-offs cost more than they save. Measured on this project's 2-core CPU (2026-12-15,
200-node graph, 10 000 transitions, the jitted `ifige_update` alone): one graph 15 200 transitions/s with the
default pool, 28 000–30 800 with one thread; two graphs in two Python threads 52 700 in all with the default pool,
30 700 with one thread (the two calls then queue for it). Through the `IFIGE` host object the gains are smaller
(docs/graph.md; these figures predate IFIGE's local searches, which made both settings faster). So use it for one
graph at a time (`bench_graph.py --single-thread`).

How the experiments use a multi-core CPU, one pinned single-threaded process per core, is the `local` executor
(`runtime.executor`).
"""

from __future__ import annotations

import os

from imrl_jax.runtime.executor import cpu_cores, pin_xla_threads

__all__ = ["cpu_cores", "processes_for", "single_threaded_xla"]


def single_threaded_xla() -> None:
    """Create JAX's CPU backend with one intra-op thread; call first thing in a fresh process, before anything
    touches JAX devices (afterwards the backend exists and this changes nothing). XLA sizes its thread pool by the
    CPUs the creating thread may run on, so the calling thread is pinned to one CPU while the backend is created
    and its affinity restored afterwards (Linux only: raises RuntimeError elsewhere)."""
    if not hasattr(os, "sched_setaffinity"):
        raise RuntimeError("single_threaded_xla() needs os.sched_setaffinity (Linux)")
    pin_xla_threads(1)


def processes_for(n_seeds: int) -> int:
    """Processes for `n_seeds` seeds: on JAX's CPU backend one per core this process may use, at most one per
    seed; on an accelerator 1 (all seeds in one batch there, sharded over its devices)."""
    import jax

    if jax.default_backend() != "cpu" or not hasattr(os, "sched_setaffinity"):
        return 1
    return max(1, min(n_seeds, len(cpu_cores())))
