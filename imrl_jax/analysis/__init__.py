"""analysis: statistics and figures of results; the notebook surface (`interactive`) is exported here."""

from imrl_jax.analysis.interactive import (
    FigureFolder,
    OctopusResults,
    execute_skill,
    load_results,
    plot_arm_sequence,
    plot_cluster_shapes,
    plot_explore,
    plot_graph,
    plot_skill_execution,
    plot_success,
    plot_tasks,
    random_rollout,
    snapshot_path,
    state_from_obs,
)

__all__ = [
    "FigureFolder",
    "OctopusResults",
    "execute_skill",
    "load_results",
    "plot_arm_sequence",
    "plot_cluster_shapes",
    "plot_explore",
    "plot_graph",
    "plot_skill_execution",
    "plot_success",
    "plot_tasks",
    "random_rollout",
    "snapshot_path",
    "state_from_obs",
]
