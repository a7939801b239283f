"""The continuing task protocol of the task phase (paper §4.1.3), shared by the skill agent and the flat baseline.

In each episode one of the 12 tasks (start valley i, target valley j ≠ i) must be solved by reaching the floor of
valley j with ‖(vx, vy)‖₂ ≤ 0.03; reward −1 per step. Decisions (docs/tasks.md):
  * the phase starts with a task drawn uniformly among all tasks, the car at rest at a uniformly random point of its
    start floor (`MultiValley.reset`) [D: the development snapshots carry no car state];
  * after a success the car stays where it is and the next task is drawn uniformly among the tasks that start in
    the valley the car is in (the success valley) [P];
  * after `max_episode_steps` = 10⁴ steps without success the episode is interrupted, the car stays, and the next
    task is drawn uniformly among the tasks that start in the car's current valley (`valley_index`, floor or not)
    [D]; with `timeout_reset` (a reading of the paper's "a new task was chosen at random") the next task is drawn
    among all tasks and the car is put at rest in its start floor, as at the start.

`PhaseConfig` holds what both agents' configs share (run length, domain, protocol); `EpisodeRecord` is a lane's
on-device record of its episodes and `TaskResults` the host-side result of a task phase.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from imrl_jax import files
from imrl_jax.config import check_range, to_dict
from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.learn.qlearning import QLearningConfig


@dataclasses.dataclass(frozen=True)
class PhaseConfig:
    """What a task phase runs: episodes, domain and protocol; defaults are the paper's multi-valley values."""

    n_episodes: int = 5_000  # §4.1.3 / Fig. 7: 5 000 episodes
    n_valleys: int = 2  # §4.1.1: 2 × 2 valleys, 12 tasks
    env: EnvParams = dataclasses.field(default_factory=EnvParams)  # §4.1.1 dynamics, §4.1.3 goal and 10⁴-step cap
    chunk_steps: int = 20_000  # steps per jitted call (progress and the stopping test run between calls)
    max_total_steps: int = 0  # safety cap on steps per lane; 0 = n_episodes × max_episode_steps
    task_subset: tuple[int, ...] = ()  # task indices in play; () = all 12 (§4.1.3); a subset is for tests
    # §4.1.3 "after 10⁴ steps ... a new task was chosen at random" [D]: True = any task, the car reset to rest in
    # its start floor (no lane stays trapped where its skills cannot take it; docs/tasks.md); False = the car stays
    # and the task is drawn among those starting in its valley
    timeout_reset: bool = dataclasses.field(default=True, metadata={"added": True})
    # §4.1.3 is silent on the value target at a timeout: False = it bootstraps (a timeout is not a terminal state)
    # [D]; True = the target is the reward alone at every episode end, as the author's framework MMLF learns
    # [variant, both agents; docs/tasks.md]
    timeout_terminal: bool = dataclasses.field(default=False, metadata={"added": True})

    def __post_init__(self):
        name = "PhaseConfig"
        if not isinstance(self.env, EnvParams):
            raise TypeError(f"{name}.env must be an EnvParams, got {type(self.env).__name__}")
        self.env.check(f"{name}.env")  # Python numbers in their ranges (EnvParams lets arrays pass)
        for f in ("n_episodes", "n_valleys", "max_episode_steps", "chunk_steps"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}.{f} must be a positive integer, got {v!r}")
        if self.n_valleys < 2:
            raise ValueError(f"{name}.n_valleys must be >= 2 (with one valley there are no tasks), got "
                             f"{self.n_valleys}")
        for f in ("timeout_reset", "timeout_terminal"):
            if not isinstance(getattr(self, f), bool):
                raise TypeError(f"{name}.{f} must be True or False, got {getattr(self, f)!r}")
        m = self.max_total_steps
        if isinstance(m, bool) or not isinstance(m, int) or m < 0:
            raise ValueError(f"{name}.max_total_steps must be an integer >= 0, got {m!r}")
        n_tasks = MultiValley(self.n_valleys).n_tasks
        bad = [t for t in self.task_subset if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < n_tasks]
        if bad or len(set(self.task_subset)) != len(self.task_subset):
            raise ValueError(f"{name}.task_subset must hold distinct task indices in [0, {n_tasks}), got "
                             f"{self.task_subset!r}")

    @property
    def max_episode_steps(self) -> int:
        return int(self.env.max_steps_in_episode)

    @property
    def step_cap(self) -> int:
        """Steps a lane may run at most."""
        return self.max_total_steps or self.n_episodes * self.max_episode_steps

    def allowed_tasks(self) -> jax.Array:
        """(T,) bool mask of the tasks in play."""
        n_tasks = MultiValley(self.n_valleys).n_tasks
        if not self.task_subset:
            return jnp.ones((n_tasks,), bool)
        return jnp.zeros((n_tasks,), bool).at[jnp.asarray(self.task_subset)].set(True)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


def check_qlearning(q: QLearningConfig, name: str) -> None:
    """The Q-learning parameters' ranges, as Python numbers (both agents' configs check theirs on construction;
    `QLearningConfig` checks them too, but lets arrays and placeholders of its pytree leaves pass)."""
    check_range(f"{name}.qlearning", "gamma", q.gamma, lo=0.0, hi=1.0)
    check_range(f"{name}.qlearning", "epsilon", q.epsilon, lo=0.0, hi=1.0)
    check_range(f"{name}.qlearning", "lr", q.lr, lo=0.0)


# ----------------------------------------------------------------------------------------------- protocol
@struct.dataclass
class EpisodeRecord:
    """Episode boundaries of one lane, on device: the first E episodes are kept, `count` counts all."""

    lengths: jax.Array  # (E,) int32 steps of each episode (0 = not finished yet)
    tasks: jax.Array  # (E,) int32 task index of each episode
    solved: jax.Array  # (E,) bool, ended by success (False = interrupted after max_episode_steps)
    count: jax.Array  # () int32 episodes finished so far


def record_init(n_episodes: int) -> EpisodeRecord:
    return EpisodeRecord(
        lengths=jnp.zeros((n_episodes,), jnp.int32), tasks=jnp.full((n_episodes,), -1, jnp.int32),
        solved=jnp.zeros((n_episodes,), bool), count=jnp.zeros((), jnp.int32),
    )


def record_episode(rec: EpisodeRecord, ended, length, task, solved) -> EpisodeRecord:
    """Write one finished episode at position `count` (a no-op when `ended` is False or the record is full)."""
    n = rec.lengths.shape[0]
    i = jnp.minimum(rec.count, n - 1)
    write = ended & (rec.count < n)
    return EpisodeRecord(
        lengths=rec.lengths.at[i].set(jnp.where(write, length, rec.lengths[i])),
        tasks=rec.tasks.at[i].set(jnp.where(write, task, rec.tasks[i])),
        solved=rec.solved.at[i].set(jnp.where(write, solved, rec.solved[i])),
        count=rec.count + ended.astype(jnp.int32),
    )


def draw_task(
    key: jax.Array, task_table: jax.Array, valley: jax.Array, allowed: jax.Array | None = None
) -> jax.Array:
    """A task drawn uniformly among the rows of task_table (T, 2) whose start valley is `valley`: () int32.

    allowed (T,) bool restricts the draw to a subset of the tasks (`task_subset` of the configs); when no allowed
    task starts in `valley`, the draw is uniform among all allowed tasks."""
    return draw_task_u(jax.random.uniform(key, (task_table.shape[0],)), task_table, valley, allowed)


def draw_task_u(u: jax.Array, task_table: jax.Array, valley: jax.Array, allowed: jax.Array | None = None) -> jax.Array:
    """`draw_task` from given uniform variates u (T,) (the hot loops draw a chunk's variates in one call)."""
    mask = task_table[:, 0] == valley
    if allowed is not None:
        mask = jnp.where(jnp.any(mask & allowed), mask & allowed, allowed)
    return jnp.argmax(jnp.where(mask, u, -1.0)).astype(jnp.int32)


def first_task(
    env: MultiValley, key: jax.Array, params: EnvParams, allowed: jax.Array | None = None
) -> tuple[jax.Array, EnvState]:
    """Start of the task phase: a uniformly random (allowed) task, the car at rest in its start floor."""
    k_task, k_pos = jax.random.split(key)
    return env.reset(k_pos, params, any_task_u(jax.random.uniform(k_task, (env.n_tasks,)), allowed))


def any_task_u(u: jax.Array, allowed: jax.Array | None = None) -> jax.Array:
    """A task drawn uniformly among the allowed (T,) ones (all when None) from uniform variates u (T,): () int32."""
    allowed = jnp.ones(u.shape, bool) if allowed is None else allowed
    return jnp.argmax(jnp.where(allowed, u, -1.0)).astype(jnp.int32)


def protocol_uniforms(env: MultiValley) -> int:
    """Uniform variates `continue_protocol` takes per step: the next task's draw (T) and a reset position (2)."""
    return env.n_tasks + 2


def continue_protocol(
    env: MultiValley, key: jax.Array | None, env_state: EnvState, terminated, truncated, rec: EpisodeRecord,
    allowed: jax.Array | None = None, u: jax.Array | None = None, reset_after_timeout: bool = False,
    params: EnvParams | None = None,
) -> tuple[EnvState, EpisodeRecord, jax.Array]:
    """After a step: record a finished episode and, if one ended, start the next (docs/tasks.md).
    Returns (env_state, record, episode_ended).

    After a success the car stays and the next task is drawn among those starting in its valley. After a timeout
    the same, unless `reset_after_timeout`: then the next task is drawn among all (allowed) tasks and the car is put
    at rest at a uniformly random point of that task's start floor, as `MultiValley.reset` does (the paper: "a new
    task was chosen at random"). u: the step's `protocol_uniforms(env)` variates in place
    of `key` (which may then be None)."""
    ended = terminated | truncated
    rec = record_episode(rec, ended, env_state.time, env_state.task, terminated)
    if u is None:
        u = jax.random.uniform(key, (protocol_uniforms(env),))
    u_task, u_pos = u[: env.n_tasks], u[env.n_tasks : env.n_tasks + 2]
    nxt = draw_task_u(u_task, jnp.asarray(env.tasks), env.valley_index(env_state.position), allowed)
    switched = env.set_task(env_state, nxt)
    if reset_after_timeout:
        _, reset = env.reset_u(u_pos, params or env.default_params, any_task_u(u_task, allowed))
        switched = jax.tree.map(lambda a, b: jnp.where(truncated & ~terminated, a, b), reset, switched)
    env_state = jax.tree.map(lambda a, b: jnp.where(ended, a, b), switched, env_state)
    return env_state, rec, ended


def records_to_arrays(rec: EpisodeRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Host arrays of a batch's records: (steps per episode (L, E) float, NaN where unfinished; tasks; solved)."""
    rec = jax.device_get(rec)
    lengths = np.asarray(rec.lengths).astype(np.float64)
    lengths[lengths == 0] = np.nan
    return lengths, np.asarray(rec.tasks), np.asarray(rec.solved)


# ----------------------------------------------------------------------------------------------- results
@dataclasses.dataclass
class TaskResults:
    """Per lane (seed) records of the first n_episodes episodes. steps_per_episode is float with NaN where an
    episode did not finish within the step cap."""

    config: Any
    seeds: list[int]
    steps_per_episode: np.ndarray  # (n_seeds, n_episodes) float64
    tasks: np.ndarray  # (n_seeds, n_episodes) int32
    solved: np.ndarray  # (n_seeds, n_episodes) bool
    total_steps: int  # steps each lane ran
    timings: dict[str, float]
    label: str = ""

    def save(self, folder: str | Path, skills: str | None = None) -> None:
        """Write config.json and metrics.npz (last) into `folder`, which must be this run's or hold no run
        (`files.ensure_identity`; its run.json is written first where it has none). skills: the skills digest of
        the snapshot the lanes started from (`agents.skills.skills_digest`; None for the flat agent), part of the
        folder's identity."""
        folder = Path(folder)
        ident = task_identity(self.config, self.seeds, skills)
        key = files.ensure_identity(folder, ident)
        files.write_json(folder / files.CONFIG_FILE, {
            "config": to_dict(self.config) if not isinstance(self.config, dict) else self.config,
            "seeds": self.seeds, "timings": self.timings, "label": self.label, "total_steps": self.total_steps,
            "run": files.run_info(), files.RUN_KEY: key,
        })
        files.write_npz(folder / files.METRICS_FILE, {
            "steps_per_episode": self.steps_per_episode, "tasks": self.tasks, "solved": self.solved,
            files.RUN_KEY: np.asarray(key),
        })


TASK_KIND = "tasks"


def task_identity(config, seeds, skills: str | None = None) -> files.RunIdentity:
    """The identity of a task-phase results folder: the config (TaskConfig or FlatConfig), the RNG seeds and, for
    the skill agent, the skills digest of the snapshot its lanes start from."""
    return files.RunIdentity(TASK_KIND, config, seeds, skills=skills)


def load_task_results(folder: str | Path, config=None, skills: str | None = None, seeds=None) -> TaskResults:
    """Read a folder `TaskResults.save` wrote. Its files must agree with each other and the run they name
    (`files.verify_results`) and with what is given: config, skills (digest) and seeds; the arrays must have the
    shape (seeds, episodes). Else FileFormatError names the file and what differs."""
    folder = Path(folder)
    meta = files.read_json(folder / files.CONFIG_FILE)
    arr = files.read_npz(folder / files.METRICS_FILE)
    if not isinstance(meta, dict) or not all(k in meta for k in ("config", "seeds", "total_steps")):
        raise files.FileFormatError(f"{folder / files.CONFIG_FILE}: not a task-phase results file; "
                                    f"{files.FIX_FOLDER}")
    found_seeds = [int(s) for s in meta["seeds"]]
    expected = None
    if config is not None or skills is not None or seeds is not None:
        doc = files.read_identity(folder) or {}
        expected = task_identity(config if config is not None else meta["config"],
                                 seeds if seeds is not None else found_seeds,
                                 skills if skills is not None else doc.get("skills"))
    files.verify_results(folder, meta, arr, expected, task_identity(meta["config"], found_seeds))
    stored = meta["config"] if config is None else config if isinstance(config, dict) else to_dict(config)
    n_episodes = stored.get("protocol", {}).get("n_episodes") if isinstance(stored, dict) else None
    path = folder / files.METRICS_FILE
    for name in ("steps_per_episode", "tasks", "solved"):
        if name not in arr:
            raise files.FileFormatError(f"{path}: no {name!r} entry; {files.FIX_FOLDER}")
        files.check_shape(path, name, arr[name], (len(found_seeds), n_episodes))
    return TaskResults(
        config=config if config is not None else meta["config"], seeds=found_seeds,
        steps_per_episode=arr["steps_per_episode"], tasks=arr["tasks"], solved=arr["solved"],
        total_steps=int(meta["total_steps"]), timings=meta["timings"], label=meta.get("label", ""),
    )
