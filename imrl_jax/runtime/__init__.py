"""The speed machinery, a layer above the agents (which never import it): variates drawn by number (`variates`),
executors that run independent calls in local processes (one single-threaded XLA process per core) or on a Ray
cluster (`executor`), process-level XLA settings (`cores`), the chunked host loop with checkpoints and the lane
axis sharded over devices (`lanes`), the task-phase runners (`tasks`), the Figure 7 lane pool (`lane_pool`) and the
developmental period split over workers and cached (`development`)."""

from imrl_jax.runtime.cores import cpu_cores, processes_for, single_threaded_xla
from imrl_jax.runtime.development import develop, develop_all, run_or_load
from imrl_jax.runtime.executor import Executor, ExecutorError, make_executor
from imrl_jax.runtime.lanes import Chunk, run_lanes
from imrl_jax.runtime.tasks import run_and_save, run_flat, run_tasks, run_tasks_batch

__all__ = [
    "Chunk", "Executor", "ExecutorError", "cpu_cores", "develop", "develop_all", "make_executor", "processes_for",
    "run_and_save", "run_flat", "run_lanes", "run_or_load", "run_tasks", "run_tasks_batch", "single_threaded_xla",
]
