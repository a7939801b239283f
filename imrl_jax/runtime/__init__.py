"""The speed machinery, a layer above the agents (which never import it): variates drawn by number (`variates`),
one single-threaded XLA process per CPU core (`cores`), the chunked host loop with checkpoints (`lanes`), the
task-phase runners (`tasks`), the Figure 7 lane pool (`lane_pool`) and the developmental period split over
processes and cached (`development`)."""

from imrl_jax.runtime.cores import cpu_cores, map_on_cores, processes_for, single_threaded_xla
from imrl_jax.runtime.development import develop, run_or_load
from imrl_jax.runtime.lanes import Chunk, run_lanes
from imrl_jax.runtime.tasks import run_and_save, run_flat, run_tasks, run_tasks_batch

__all__ = [
    "Chunk", "cpu_cores", "develop", "map_on_cores", "processes_for", "run_and_save", "run_flat", "run_lanes",
    "run_or_load", "run_tasks", "run_tasks_batch", "single_threaded_xla",
]
