"""Process-level settings of the JAX CPU runtime.

`single_threaded_xla()` makes XLA's CPU backend run each computation on one thread. XLA splits larger loops across
its intra-op threads ("outer_dimension_partitions" in the compiled HLO); for IFIGE's loop of small
(n_v × C) operations the hand-offs cost more than they save. Measured on this project's 2-core CPU (2026-12-15,
200-node graph, 10 000 transitions, the jitted `ifige_update` alone): one graph 15 200 transitions/s with the
default pool, 28 000–30 800 with one thread; two graphs in two Python threads 52 700 in all with the default pool,
30 700 with one thread (the two calls then queue for it). Through the `IFIGE` host object the gains are smaller
(docs/graph.md; these figures predate IFIGE's local searches, which made both settings faster). So use it for one
graph at a time (`bench_graph.py --single-thread`); the development agent, which
runs a graph per seed in a thread pool, keeps the default.
"""

from __future__ import annotations

import os


def single_threaded_xla() -> None:
    """Create JAX's CPU backend with one intra-op thread; call before anything else touches JAX devices.

    XLA sizes its thread pool by the CPUs the creating thread may run on, so the calling thread is pinned to one
    CPU while the backend is created and its affinity restored afterwards (Linux only). Raises RuntimeError if a
    JAX backend already exists (it could no longer be changed).
    """
    import jax
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError("single_threaded_xla() must run before JAX creates its backend (before any jax array "
                           "or device query)")
    if not hasattr(os, "sched_setaffinity"):
        raise RuntimeError("single_threaded_xla() needs os.sched_setaffinity (Linux)")
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    try:
        jax.devices()
    finally:
        os.sched_setaffinity(0, before)
