import itertools
import os
import shutil
import tempfile

# Tests run with JAX on CPU (the brief); set before jax is imported anywhere.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Many tests compile the same programs (the same agent, config and shapes built anew in each test, and the worker
# processes that the multi-process tests start). JAX's persistent compilation cache, in a folder of this run that
# the xdist workers and their subprocesses share, compiles each once: measured on the project's 2-core CPU, 25 %
# less CPU time for the whole suite (README.md). The folder is this run's alone, so a run's time is that
# of a fresh machine, and it is removed when the run ends. A cache folder set by the user is left as it is.
# The first process of a run (the xdist controller) names the folder; its workers inherit the environment.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="imrl-jax-tests-jax-cache-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")


def pytest_sessionfinish(session, exitstatus):
    # The process that made the folder (the xdist controller, or a run without workers) removes it at the end.
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


# The longest modules first (the longest tests: multi-process, Ray, whole runs), dealt in turn to the fronts of the
# contiguous parts in which pytest-xdist's worksteal scheduler first splits the collection among its processes
# (the part of process i: what is left divided by the processes left), so that no process starts a long test when
# the others are nearly done; a process that runs out of tests takes from the end of another's part.
LONG_FIRST = ("test_notebook.py", "test_executor.py", "test_octopus_agent.py", "test_sharding.py",
              "test_kill_resume.py", "test_development.py", "test_ifige.py")


def pytest_collection_modifyitems(config, items):
    workers = getattr(config, "workerinput", {}).get("workercount", 1)
    if workers < 2 or not items:
        return
    long = {name: [] for name in LONG_FIRST}
    rest = []
    for item in items:
        long.get(item.path.name, rest).append(item)
    parts: list[list] = [[] for _ in range(workers)]
    for k, name in enumerate(LONG_FIRST):
        parts[k % workers].extend(long[name])
    left, rest_iter = len(items), iter(rest)
    for i, part in enumerate(parts):
        size = left // (workers - i)
        left -= size
        part.extend(itertools.islice(rest_iter, max(0, size - len(part))))
    parts[-1].extend(rest_iter)
    items[:] = [x for part in parts for x in part]
