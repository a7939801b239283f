"""Process-level settings of the JAX CPU runtime: one single-threaded XLA process per core.

`single_threaded_xla()` makes XLA's CPU backend run each computation on one thread. XLA splits larger loops across
its intra-op threads ("outer_dimension_partitions" in the compiled HLO); for IFIGE's loop of small
(n_v × C) operations the hand-offs cost more than they save. Measured on this project's 2-core CPU (2026-12-15,
200-node graph, 10 000 transitions, the jitted `ifige_update` alone): one graph 15 200 transitions/s with the
default pool, 28 000–30 800 with one thread; two graphs in two Python threads 52 700 in all with the default pool,
30 700 with one thread (the two calls then queue for it). Through the `IFIGE` host object the gains are smaller
(docs/graph.md; these figures predate IFIGE's local searches, which made both settings faster). So use it for one
graph at a time (`bench_graph.py --single-thread`).

`map_on_cores(fn, calls)` runs calls side by side in fresh processes, each pinned to a core of its own and so with
one XLA thread: how the experiments use a multi-core CPU (`development.develop(processes=)`, the figure scripts'
`--processes`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence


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


def cpu_cores() -> list[int]:
    """The CPUs this process may run on (sorted ids)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def _pinned_worker(core: int, fn, args: tuple, kwargs: dict, conn, log_level: int = logging.WARNING) -> None:
    # Pinned before JAX creates its backend, so XLA sizes its pools to one CPU (as single_threaded_xla) and the
    # process stays on its own core.
    import traceback

    # The parent's progress lines (`logging` at INFO) show for the workers too, where the parent shows them.
    logging.basicConfig(level=log_level, format="%(message)s")
    try:
        os.sched_setaffinity(0, {core})
        import jax

        jax.config.update("jax_platforms", "cpu")  # jax is imported already (unpickling fn), its backend is not
        conn.send((True, fn(*args, **kwargs)))
    except BaseException as e:  # noqa: BLE001 -- reported to the parent, which raises
        conn.send((False, f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    finally:
        conn.close()


def map_on_cores(fn, calls: Sequence[tuple[tuple, dict]], cores: Sequence[int] | None = None) -> list:
    """Run fn(*args, **kwargs) for each (args, kwargs) in `calls`, each in a fresh process pinned to a core of its
    own with single-threaded XLA on the CPU; return the results in order. With more calls than cores, the calls
    queue: one process per core at a time, the next call (in the given order) starting on the first core that
    frees up, so calls of unequal length balance over the cores (give the longest first).

    This is how the experiments use a multi-core CPU: the seeds are split into groups, one process per core.
    Measured on this project's 2-core CPU (2026-12-15, development chunks, 10 seeds): one process with XLA's
    default threads 27 500 agent steps/s, one single-threaded process 48 400, two single-threaded processes of 5
    seeds 110 000 in all (docs/development.md). XLA's intra-op threads split small loops, which costs more than
    it saves; separate processes share nothing.

    `fn` and the results must be picklable (a module-level function; processes are spawned, not forked, as JAX
    is not fork-safe). A worker's exception is raised here as RuntimeError with its traceback, and the other
    workers are terminated, as they are if the parent is interrupted. Needs os.sched_setaffinity (Linux).
    """
    import multiprocessing as mp
    import multiprocessing.connection

    if not hasattr(os, "sched_setaffinity"):
        raise RuntimeError("map_on_cores needs os.sched_setaffinity (Linux); use one process instead")
    cores = list(cpu_cores() if cores is None else cores)
    if not cores:
        raise ValueError("map_on_cores needs at least one core")
    ctx = mp.get_context("spawn")
    out: list = [None] * len(calls)
    running: dict = {}  # connection -> (call index, core, process)
    started = []

    def start(i: int, core: int) -> None:
        args, kwargs = calls[i]
        parent, child = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_pinned_worker, daemon=True,
                        args=(core, fn, tuple(args), dict(kwargs), child, logging.getLogger().getEffectiveLevel()))
        p.start()
        child.close()
        running[parent] = (i, core, p)
        started.append(p)

    try:
        queue = list(range(len(calls)))
        for core in cores[: len(queue)]:
            start(queue.pop(0), core)
        while running:  # in completion order, so that a failure is seen as soon as it happens
            for conn in mp.connection.wait(list(running)):
                i, core, p = running.pop(conn)
                try:
                    ok, payload = conn.recv()
                except EOFError:
                    p.join()
                    raise RuntimeError(f"worker {i} (core {core}) died without a result "
                                       f"(exit code {p.exitcode})") from None
                if not ok:
                    raise RuntimeError(f"worker {i} (core {core}) failed:\n{payload}")
                out[i] = payload
                p.join()
                if queue:
                    start(queue.pop(0), core)
        return out
    finally:
        for p in started:
            if p.is_alive():
                p.terminate()
            p.join()


def processes_for(n_seeds: int) -> int:
    """Processes for `n_seeds` seeds (`development.develop(processes=)`): on JAX's CPU backend one per core this
    process may use, at most one per seed; on an accelerator 1 (all seeds in one vmapped batch there)."""
    import jax

    if jax.default_backend() != "cpu" or not hasattr(os, "sched_setaffinity"):
        return 1
    return max(1, min(n_seeds, len(cpu_cores())))
