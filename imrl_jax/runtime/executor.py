"""Executors: where the independent calls of a run go (a sweep's seed groups, a development run's seed split, the
task-phase lane segments of Figure 7), behind one interface with two backends.

    with make_executor("local") as ex:             # or make_executor("ray", address="head:6379")
        futures = [ex.submit(fn, *args, label=f"seeds {g}") for g in groups]
        results = ex.gather(futures)                # in order; a failed call raises ExecutorError naming its label

- `local` (the default, no dependency beyond the standard library): a `concurrent.futures.ProcessPoolExecutor` of
  spawned processes, one per core (one in all on an accelerator, which holds every device), each pinned to a core
  of its own before JAX creates its backend, so XLA sizes its thread pools to one CPU. Per-step operations of these
  agents are small: XLA's intra-op threads cost more in hand-offs than a second core gives, and two single-threaded
  processes run 2.3x one process with the default threads (docs/runtime.md). A worker that dies (killed, out of
  memory) breaks the pool: it is rebuilt and the calls it held are submitted again, `retries` times, then reported.
- `ray`: one Ray actor per worker slot, each holding `cpus` CPUs (XLA creates its pool with that many threads: the
  backend is created while the actor's thread is pinned to that many of its CPUs) or one accelerator (`gpus=1`, the
  default where the cluster has GPUs).
  `address` (or RAY_ADDRESS) connects to a running cluster, checked with a socket within `CONNECT_TIMEOUT_S`;
  without one a local Ray is started (or the one this process started already is used). Ray restarts an actor
  that died and runs its call again (`retries` times), then the call fails with ExecutorError naming it.

Calls are pure functions of their arguments (module-level functions; arguments and results travel pickled by the
backend, as arrays and plain data). Results come back to the driver, which alone writes result files.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import os
import socket
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any
from urllib.parse import urlsplit

log = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")
CONNECT_TIMEOUT_S = 5.0  # an unreachable Ray address is reported after this long, not after Ray's own minutes
RETRIES = 1  # a call whose worker died runs again this many times before it is reported


class ExecutorError(RuntimeError):
    """A call failed in its worker, or its worker died more often than the executor retries; names the call."""


# --------------------------------------------------------------------------------------------- worker setup
def pin_xla_threads(n_threads: int = 1, first: int = 0) -> None:
    """Create this process's JAX CPU backend with `n_threads` intra-op threads: XLA sizes its pool by the CPUs the
    creating thread may run on, so the thread is pinned to `n_threads` of its CPUs (from the `first`-th, cyclically)
    while the backend is created and its affinity restored afterwards. XLA's pool threads keep the CPUs they were
    created on, so workers side by side on one machine pass different `first`. Has an effect only where the backend
    does not exist yet (a fresh worker process); without `os.sched_setaffinity` XLA's defaults apply."""
    import jax

    if not hasattr(os, "sched_setaffinity"):
        jax.devices()
        return
    before = sorted(os.sched_getaffinity(0))
    n = max(1, min(n_threads, len(before)))
    os.sched_setaffinity(0, {before[(first + k) % len(before)] for k in range(n)})
    try:
        jax.devices()
    finally:
        os.sched_setaffinity(0, before)


def _die_with_parent() -> None:
    # A worker whose driver was killed (SIGKILL) must not run on and write beside the driver's next run (Linux).
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _local_worker_init(cores, log_level: int, platform: str | None) -> None:
    """Initializer of a `local` worker: its own core (the next of the shared queue), the parent's log level, then
    the single-threaded backend."""
    _die_with_parent()
    logging.basicConfig(level=log_level, format="%(message)s")
    if platform:
        os.environ["JAX_PLATFORMS"] = platform
    if hasattr(os, "sched_setaffinity"):
        try:
            core = cores.get_nowait()
        except Exception:  # noqa: BLE001 -- a rebuilt pool's worker: any free CPU of the parent's
            core = None
        if core is not None:
            os.sched_setaffinity(0, {core})
    pin_xla_threads(1)


def _accelerator() -> bool:
    """Whether JAX's default backend here is an accelerator (creates the driver's backend)."""
    import jax

    return jax.default_backend() != "cpu"


def cpu_cores() -> list[int]:
    """The CPUs this process may run on (sorted ids)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


# --------------------------------------------------------------------------------------------- interface
class Executor:
    """Runs module-level functions in workers; `submit` returns a `concurrent.futures.Future`.

    `workers`: how many calls run at once; `shared_files`: whether the workers see the driver's files (a worker
    may then keep a checkpoint there that survives the driver)."""

    name = "base"
    workers = 1
    shared_files = True

    def submit(self, fn: Callable, *args, label: str | None = None, **kwargs) -> cf.Future:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def gather(self, futures: Sequence[cf.Future]) -> list:
        """The futures' results in order; the first failure (in completion order) raises at once, the other calls
        cancelled where they have not started."""
        for f in cf.as_completed(futures):
            if f.exception() is not None:
                for g in futures:
                    g.cancel()
                raise f.exception()
        return [f.result() for f in futures]

    def map(self, fn: Callable, calls: Iterable[tuple[tuple, dict]], labels: Sequence[str] | None = None) -> list:
        """fn(*args, **kwargs) for each (args, kwargs), in order (give the longest first: they queue in order)."""
        calls = list(calls)
        labels = list(labels) if labels is not None else [f"call {i}" for i in range(len(calls))]
        return self.gather([self.submit(fn, *a, label=lab, **k) for (a, k), lab in zip(calls, labels, strict=True)])


def _failed(label: str, e: BaseException) -> ExecutorError:
    err = ExecutorError(f"{label} failed: {type(e).__name__}: {e}")
    err.__cause__ = e
    return err


class InlineExecutor(Executor):
    """Runs each call in this process when it is submitted (for tests and debugging: a monkeypatch or a breakpoint
    reaches the call); `workers` only tells the callers how many calls to keep in flight."""

    name = "inline"

    def __init__(self, workers: int = 1):
        self.workers = workers
        self.calls: list[tuple[Callable, tuple, dict]] = []  # what was submitted, in order

    def submit(self, fn, *args, label: str | None = None, **kwargs) -> cf.Future:
        self.calls.append((fn, args, kwargs))
        out: cf.Future = cf.Future()
        try:
            out.set_result(fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 -- an interruption too, as a killed worker's call
            out.set_exception(_failed(label or getattr(fn, "__name__", "call"), e))
        return out


class LocalExecutor(Executor):
    """One spawned process per core, pinned to it, with single-threaded XLA (module docstring)."""

    name = "local"
    shared_files = True

    def __init__(self, workers: int | None = None, cores: Sequence[int] | None = None, retries: int = RETRIES):
        cores = list(cpu_cores() if cores is None else cores)
        if not cores:
            raise ValueError("the local executor needs at least one core")
        if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
            raise ValueError(f"workers must be a positive int, got {workers!r}")
        if workers is None and _accelerator():
            workers = 1  # one process holds every device, the seeds or lanes sharded over them
        self.workers = min(workers or len(cores), len(cores))
        self.cores = cores[: self.workers]
        self.retries = retries
        self._lock = threading.Lock()
        self._pool: cf.ProcessPoolExecutor | None = None
        self._closed = False

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # JAX is not fork-safe
        cores = ctx.Queue()
        for c in self.cores:
            cores.put(c)
        platform = os.environ.get("JAX_PLATFORMS")  # the driver's choice for its workers
        return cf.ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_local_worker_init,
                                      initargs=(cores, logging.getLogger().getEffectiveLevel(), platform))

    def _current(self, broken: cf.ProcessPoolExecutor | None = None) -> cf.ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise RuntimeError("the executor is closed")
            if self._pool is None or self._pool is broken:
                if broken is not None:
                    broken.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
            return self._pool

    def submit(self, fn, *args, label: str | None = None, **kwargs) -> cf.Future:
        label = label or getattr(fn, "__name__", "call")
        out: cf.Future = cf.Future()
        out.set_running_or_notify_cancel()
        tries = {"left": self.retries}

        def start(broken=None) -> None:
            try:
                pool = self._current(broken)
                try:
                    inner = pool.submit(fn, *args, **kwargs)
                except cf.process.BrokenProcessPool:  # broken by an earlier call's worker: a fresh pool
                    pool = self._current(pool)
                    inner = pool.submit(fn, *args, **kwargs)
            except Exception as e:  # noqa: BLE001 -- a closed executor or a pool that broke meanwhile
                if not out.done():
                    out.set_exception(_failed(label, e))
                return
            inner.add_done_callback(lambda f, pool=pool: done(f, pool))

        def done(f: cf.Future, pool) -> None:
            if f.cancelled():
                if not out.done():
                    out.set_exception(ExecutorError(f"{label} was cancelled"))
                return
            e = f.exception()
            if e is None:
                out.set_result(f.result())
            elif isinstance(e, cf.process.BrokenProcessPool) and tries["left"] > 0 and not self._closed:
                tries["left"] -= 1
                log.warning("[executor] a worker died while running %s; running it again", label)
                threading.Thread(target=start, args=(pool,), daemon=True).start()
            elif isinstance(e, cf.process.BrokenProcessPool):
                out.set_exception(ExecutorError(
                    f"{label}: its worker process died (killed or out of memory) and it was retried "
                    f"{self.retries} times"))
            else:
                out.set_exception(_failed(label, e))

        start()
        return out

    def close(self) -> None:
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def check_ray_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raise ConnectionError within `timeout_s` where nothing listens at a Ray address ("host:port" or
    "ray://host:port"; "auto" and "local" are left to Ray)."""
    if address in ("auto", "local"):
        return
    parts = urlsplit(address if "://" in address else f"ray://{address}")
    host, port = parts.hostname, parts.port
    if not host or port is None:
        raise ValueError(f"Ray address {address!r} must be host:port, ray://host:port, auto or local")
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as e:
        raise ConnectionError(f"cannot reach a Ray cluster at {address} within {timeout_s:.0f} s ({e}); start "
                              f"one with `ray start --head` or check --ray-address / RAY_ADDRESS") from None


class _RayWorker:
    """A Ray actor: creates its backend with one XLA thread per CPU it holds, then runs calls."""

    def __init__(self, threads: int, log_level: int, index: int = 0):
        logging.basicConfig(level=log_level, format="%(message)s")
        pin_xla_threads(threads, first=index * threads)  # the actors of one machine on different CPUs

    def call(self, fn, args, kwargs):
        return fn(*args, **kwargs)


class RayExecutor(Executor):
    """Ray actors, one per worker slot (module docstring)."""

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None, cpus: int = 1,
                 gpus: int | None = None, retries: int = RETRIES, num_cpus: int | None = None):
        try:
            import ray
        except ImportError:
            raise ImportError("the ray executor needs Ray: pip install -e \".[cluster]\"") from None
        address = address or os.environ.get("RAY_ADDRESS") or None
        if address is not None:
            check_ray_address(address)
        self._started = False
        if not ray.is_initialized():
            platform = os.environ.get("JAX_PLATFORMS")  # the driver's choice (the tests' "cpu") for its workers
            env = {"env_vars": {"JAX_PLATFORMS": platform}} if platform else None
            if address is None:
                ray.init(num_cpus=num_cpus, include_dashboard=False, runtime_env=env, log_to_driver=True)
            else:
                ray.init(address=address, runtime_env=env, log_to_driver=True)
            self._started = True
        self.shared_files = address is None  # a local Ray's workers see this machine's files
        res = ray.cluster_resources()
        if gpus is None:  # one accelerator per worker where the cluster has them, else `cpus` CPUs
            gpus = 1 if res.get("GPU", 0) >= 1 else 0
        if gpus:
            slots = int(res.get("GPU", 0) // gpus)
            if slots < 1:
                raise RuntimeError(f"the Ray cluster has no GPU (resources {res})")
        else:
            slots = int(res.get("CPU", 1) // cpus)
        if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
            raise ValueError(f"workers must be a positive int, got {workers!r}")
        self.workers = max(1, min(workers or slots, slots))
        actor = ray.remote(num_cpus=cpus, num_gpus=gpus, max_restarts=retries, max_task_retries=retries)(_RayWorker)
        level = logging.getLogger().getEffectiveLevel()
        self._new_actor = lambda i=0: actor.remote(cpus, level, i)
        self._actors = [self._new_actor(i) for i in range(self.workers)]
        self._free = deque(self._actors)
        self._queue: deque = deque()
        self._lock = threading.Lock()
        self.retries = retries
        self._ray = ray

    def submit(self, fn, *args, label: str | None = None, **kwargs) -> cf.Future:
        out: cf.Future = cf.Future()
        out.set_running_or_notify_cancel()
        item = (fn, args, kwargs, label or getattr(fn, "__name__", "call"), out)
        with self._lock:
            self._queue.append(item)
        self._dispatch()
        return out

    def _dispatch(self) -> None:
        while True:
            with self._lock:
                if not self._free or not self._queue:
                    return
                actor, (fn, args, kwargs, label, out) = self._free.popleft(), self._queue.popleft()
            if out.cancelled():
                with self._lock:
                    self._free.appendleft(actor)
                continue
            ref = actor.call.remote(fn, args, kwargs)
            ref.future().add_done_callback(lambda f, a=actor, lab=label, o=out: self._done(f, a, lab, o))

    def _done(self, f: cf.Future, actor, label: str, out: cf.Future) -> None:
        ex = self._ray.exceptions
        e = f.exception()
        if e is None:
            out.set_result(f.result())
        elif isinstance(e, ex.RayTaskError):
            out.set_exception(_failed(label, getattr(e, "cause", None) or e))
        elif isinstance(e, ex.RayActorError | ex.WorkerCrashedError):
            out.set_exception(ExecutorError(f"{label}: its Ray worker died and it was retried {self.retries} "
                                            f"times ({type(e).__name__})"))
            actor = self._new_actor(len(self._actors))  # in place of the dead one, which takes no more calls
            self._actors.append(actor)
        else:
            out.set_exception(_failed(label, e))
        if actor is not None:
            with self._lock:
                self._free.append(actor)
        self._dispatch()

    def close(self) -> None:
        for a in self._actors:
            try:
                self._ray.kill(a)
            except Exception:  # noqa: BLE001 -- already gone
                pass
        self._actors = []
        if self._started:
            self._ray.shutdown()


def make_executor(name: str | Executor | None = "local", workers: int | None = None, address: str | None = None,
                  **kw: Any) -> Executor:
    """The executor called `name` ("local" or "ray"; an Executor is returned as it is). workers: calls at once
    (default: one per core, or per CPU / GPU of the Ray cluster). address: a Ray cluster (default RAY_ADDRESS,
    else a local Ray)."""
    if isinstance(name, Executor):
        return name
    name = name or "local"
    if name == "local":
        if address is not None:
            raise ValueError("--ray-address needs --executor ray")
        return LocalExecutor(workers, **kw)
    if name == "ray":
        return RayExecutor(workers, address, **kw)
    raise ValueError(f"unknown executor {name!r}; choose one of {', '.join(EXECUTORS)}")


def add_arguments(ap) -> None:
    """The scripts' `--executor`, `--ray-address` and `--processes` options."""
    ap.add_argument("--executor", default="local", choices=EXECUTORS,
                    help="where the seeds and lanes run: local (one process per core, the default) or ray "
                         "(a Ray cluster, --ray-address, or a local Ray)")
    ap.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                    help="the Ray cluster to use with --executor ray (default RAY_ADDRESS, else a local Ray)")
    ap.add_argument("--processes", type=int, default=None,
                    help="workers side by side (default: one per CPU core, or per CPU of the Ray cluster)")


def from_arguments(ap, args) -> Executor:
    """The executor the parsed options name; bad input stops the script with argparse's error."""
    if args.processes is not None and args.processes < 1:
        ap.error(f"--processes must be >= 1, got {args.processes}")
    try:
        return make_executor(args.executor, workers=args.processes, address=args.ray_address)
    except (ValueError, ConnectionError, ImportError, RuntimeError) as e:
        ap.error(str(e))
