"""The task phase on the multi-valley (paper §4.1.3, Fig. 7; decisions in spec ALGORITHMS.md §1 and §5).

The agent's "adulthood": in each episode one of the 12 tasks (start valley i, target valley j ≠ i) must be solved by
reaching the floor of valley j with ‖(vx, vy)‖₂ ≤ 0.03; reward −1 per step.

Continuing protocol (ALGORITHMS.md §1, shared with the flat baseline in `imrl_jax.agents.flat`):
  * the phase starts with a task drawn uniformly among all tasks, the car at rest at a uniformly random point of its
    start floor (`MultiValley.reset`) [D: the snapshots carry no car state];
  * after a success the car stays where it is and the next task is drawn uniformly among the tasks that start in
    the valley the car is in (the success valley);
  * after `max_episode_steps` = 10⁴ steps without success the episode is interrupted, the car stays, and the next
    task is drawn uniformly among the tasks that start in the car's current valley (`valley_index`, floor or not);
    with `timeout_reset` (a reading of the paper's "a new task was chosen at random", docs/tasks.md session 9) the
    next task is drawn among all tasks and the car is put at rest in its start floor, as at the start.

The skill agent (`run_tasks`), one step for one lane (a lane = one development seed's snapshot × one RNG seed):
  1. where the last choice ended: choose ε-greedily among the choices available at s on the task's own top-level
     CMAC (one (5, 5, 3, 3) × 10 coding per task, init 0): the skills whose source cluster is c(s); the exploration
     option (slot 0) is removed;
  2. the choice acts: a skill ε-greedily on its option CMAC, a primitive fallback (below) its action;
  3. the domain steps, and the protocol (below) starts the next episode if this one ended; c(s') is the one
     nearest-node search of the step (cached for the next step);
  4. the running skill learns from its pseudo-reward only (one-step Q-learning, lr 1, as in development step 4);
  5. the top level accumulates the discounted external reward and makes an SMDP Q-learning update of
     Q_task(s_start, choice) when the choice ends or the episode ends (no bootstrap after a success; a timeout
     bootstraps, it is not a terminal state);
  6. an episode end forces a new choice.
No motivation, no discovery: the graph, clusters and skill table are frozen.

Primitive fallback [D]: a state whose cluster has no skill (a cluster too small to be established, or a valley whose
skills were not discovered yet) offers the 4 primitive actions as one-step choices of the task policy instead; they
exist only where no skill exists, so everywhere else the agent chooses among its skills alone, as in the paper
(`TaskConfig.primitives=True` offers them everywhere, a variant).
Why: the SMDP target bootstraps on max over the choices available at s'; with none available it would use 0 (the
value of a terminal state), which is optimistic next to the true negative values and would lure the task policy
into skill-less regions. A uniform random action would be available, but one-step choices with learned values let
the task policy learn to leave such a region. Their values live in the same per-task top-level coding.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.extend.random import threefry2x32_p

from imrl_jax.analysis import results as results_io
from imrl_jax.config import identity_dict, to_dict
from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac, options, qlearning, traces
from imrl_jax.learn.options import OptionConfig, SkillTable
from imrl_jax.learn.qlearning import QLearningConfig, SMDPReturn

TABLE_FIELDS = ("nodes", "node_cluster", "node_valid", "option_src", "option_dst", "option_valid")
# Candidates per node of the step's local nearest-node search (`TaskAgent.search_batch`; not a paper parameter: the
# answer is the full search's). 64 of ~550 nodes: on Figure 7's states every lane of a 10-lane batch was within
# its anchor's safe radius on 91 % of the steps (32: 42 %, 128: 99.7 %; docs/tasks.md, session 16).
SEARCH_CANDIDATES = 64
# Batches of at most this many node slots search every node: there the full search costs about what the local
# one's gather, radius test and branch cost (10 lanes of 244 slots: 20.9 against 20.1 µs per step; of 384-585
# slots the local search saves 17-22 %; session 16).
SEARCH_MIN_NODES = 256


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """The task phase over discovered skills; defaults are the paper's multi-valley values."""

    n_episodes: int = 5_000  # §4.1.3 / Fig. 7: 5 000 episodes
    n_valleys: int = 2  # §4.1.1: 2 × 2 valleys, 12 tasks
    env: EnvParams = dataclasses.field(default_factory=EnvParams)  # §4.1.1 dynamics, §4.1.3 goal and 10⁴-step cap
    top_resolutions: tuple[int, ...] = (5, 5, 3, 3)  # §4.1.2: higher-level policy 5²·3² tiles
    top_init_value: float = 0.0  # §4.1.2: higher-level values initialised to 0
    learn_options: bool = True  # §4.1.3: skills keep improving from their pseudo-reward in the task phase
    # §4.1.3: the task policy chooses among the skills only; True also offers the 4 primitive actions everywhere,
    # as one-step choices beside the skills (the options framework's usual setting, Sutton et al. 1999) [variant]
    primitives: bool = dataclasses.field(default=False, metadata={"added": True})
    # [D] True also offers the 4 primitives in a cluster from which no chain of skills reaches every valley (the
    # agent would be trapped there for good: docs/tasks.md, session 8). False = only where no skill is available.
    primitives_where_cut_off: bool = dataclasses.field(default=False, metadata={"added": True})
    # §4.1.3 "after 10⁴ steps ... a new task was chosen at random": False = the car stays and the task is drawn
    # among those starting in its valley (ALGORITHMS.md §1 [D]); True = any task, the car reset to rest in its start
    # floor (docs/tasks.md, session 9: no lane stays trapped where its skills cannot take it)
    timeout_reset: bool = dataclasses.field(default=False, metadata={"added": True})
    options: OptionConfig = dataclasses.field(default_factory=OptionConfig)  # §4.1.2 option policies
    qlearning: QLearningConfig = dataclasses.field(default_factory=QLearningConfig)  # §4.1.2: γ 0.99, ε 0.01, lr 1
    chunk_steps: int = 20_000  # steps per jitted call (progress and the stopping test run between calls)
    max_total_steps: int = 0  # safety cap on steps per lane; 0 = n_episodes × max_episode_steps
    task_subset: tuple[int, ...] = ()  # task indices in play; () = all 12 (§4.1.3); a subset is for tests

    def __post_init__(self):
        _check_common(self, "TaskConfig")

    @property
    def max_episode_steps(self) -> int:
        return int(self.env.max_steps_in_episode)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


def _check_common(c, name: str) -> None:
    if not isinstance(c.env, EnvParams):
        raise TypeError(f"{name}.env must be an EnvParams, got {type(c.env).__name__}")
    for f in ("n_episodes", "n_valleys", "max_episode_steps", "chunk_steps"):
        v = getattr(c, f)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}.{f} must be a positive integer, got {v!r}")
    if c.n_valleys < 2:
        raise ValueError(f"{name}.n_valleys must be >= 2 (with one valley there are no tasks), got {c.n_valleys}")
    if not isinstance(c.timeout_reset, bool):
        raise TypeError(f"{name}.timeout_reset must be True or False, got {c.timeout_reset!r}")
    if isinstance(c.max_total_steps, bool) or not isinstance(c.max_total_steps, int) or c.max_total_steps < 0:
        raise ValueError(f"{name}.max_total_steps must be an integer >= 0, got {c.max_total_steps!r}")
    n_tasks = MultiValley(c.n_valleys).n_tasks
    bad = [t for t in c.task_subset if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < n_tasks]
    if bad or len(set(c.task_subset)) != len(c.task_subset):
        raise ValueError(f"{name}.task_subset must hold distinct task indices in [0, {n_tasks}), got "
                         f"{c.task_subset!r}")
    q = c.qlearning
    if not (0.0 <= q.epsilon <= 1.0 and 0.0 <= q.gamma <= 1.0 and q.lr >= 0.0):
        raise ValueError(f"{name}.qlearning needs 0 <= epsilon, gamma <= 1 and lr >= 0, got {q}")
    if hasattr(c, "options"):
        options.trace_length(c.options, q.gamma)  # raises on a bad options.gamma or trace setting


def step_cap(c) -> int:
    return c.max_total_steps or c.n_episodes * c.max_episode_steps


def allowed_tasks(c) -> jax.Array:
    """(T,) bool mask of the tasks in play."""
    n_tasks = MultiValley(c.n_valleys).n_tasks
    if not c.task_subset:
        return jnp.ones((n_tasks,), bool)
    return jnp.zeros((n_tasks,), bool).at[jnp.asarray(c.task_subset)].set(True)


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
    """After a step: record a finished episode and, if one ended, start the next (ALGORITHMS.md §1).
    Returns (env_state, record, episode_ended).

    After a success the car stays and the next task is drawn among those starting in its valley. After a timeout
    the same, unless `reset_after_timeout`: then the next task is drawn among all (allowed) tasks and the car is put
    at rest at a uniformly random point of that task's start floor, as `MultiValley.reset` does (the paper: "a new
    task was chosen at random"; docs/tasks.md, session 9). u: the step's `protocol_uniforms(env)` variates in place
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

    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        results_io.write_json(folder / results_io.CONFIG_FILE, {
            "config": to_dict(self.config), "seeds": self.seeds, "timings": self.timings, "label": self.label,
            "total_steps": self.total_steps, "run": results_io.run_info(),
        })
        results_io.write_npz(folder / results_io.METRICS_FILE, {
            "steps_per_episode": self.steps_per_episode, "tasks": self.tasks, "solved": self.solved,
        })


def load_task_results(folder: str | Path, config=None) -> TaskResults:
    folder = Path(folder)
    meta = results_io.read_json(folder / results_io.CONFIG_FILE)
    arr = results_io.read_npz(folder / results_io.METRICS_FILE)
    return TaskResults(
        config=config if config is not None else meta["config"], seeds=list(meta["seeds"]),
        steps_per_episode=arr["steps_per_episode"], tasks=arr["tasks"], solved=arr["solved"],
        total_steps=int(meta["total_steps"]), timings=meta["timings"], label=meta.get("label", ""),
    )


VARIATE_BLOCK = 1_000  # steps whose uniform variates a lane draws in one call (`scan_in_blocks`)


def variate_block(chunk_steps: int) -> int:
    """Steps per draw of a lane's uniform variates in a chunk of `chunk_steps`: gcd(chunk_steps, VARIATE_BLOCK),
    so a chunk of any multiple of 1 000 steps draws the same stream (the results do not depend on chunk_steps)."""
    return math.gcd(int(chunk_steps), VARIATE_BLOCK)


def uniform_at(key: jax.Array, counts: jax.Array) -> jax.Array:
    """Variates number `counts` (any shape, uint32) of the stream `jax.random.uniform(key, shape)` draws in float32:
    `uniform(key, shape).ravel()[counts]`, bit for bit, with JAX's partitionable threefry (its default since 0.5):
    there variate i is a function of the key and i alone, so a step can compute the few it needs and a block can
    lay them out as its loop reads them. key: a raw (2,) uint32 key (`jax.random.PRNGKey`)."""
    counts = jnp.asarray(counts, jnp.uint32)
    # As jax.random: bits i = xor of threefry2x32(key, (hi(i), lo(i))), here hi = 0 (a block has < 2³² variates);
    # a float in [1, 2) from the top 23 bits, minus 1.
    b1, b2 = threefry2x32_p.bind(key[0], key[1], jnp.zeros_like(counts), counts)
    ones = (b1 ^ b2) >> jnp.uint32(32 - 23) | jnp.uint32(0x3F800000)
    return jax.lax.bitcast_convert_type(ones, jnp.float32) - jnp.float32(1.0)


@struct.dataclass
class Variates:
    """One step's uniform variates of a batch of lanes in a chunk (`scan_in_blocks`): columns [0, n_head) drawn with
    the block, the others computed only where a step asks for them (the protocol's, on the few steps where an
    episode ends); either way the numbers `chunk_variates` gives."""

    head: jax.Array  # (lanes, n_head) float32
    key: jax.Array  # (lanes, 2) each lane's key of the block
    count: jax.Array  # () uint32: the place of this step's first variate in the block's stream (step × n)
    n: int = struct.field(pytree_node=False)  # variates per step

    def cols(self, start: int, stop: int) -> jax.Array:
        """(lanes, stop − start): columns [start, stop) of the step's variates."""
        k = self.head.shape[-1]
        if stop <= k:
            return self.head[:, start:stop]
        more = self.count + jnp.arange(max(start, k), stop, dtype=jnp.uint32)
        lazy = jax.vmap(uniform_at, in_axes=(0, None))(self.key, more)
        return lazy if start >= k else jnp.concatenate([self.head[:, start:], lazy], axis=-1)


def scan_in_blocks(body: Callable, st, chunk_steps: int, n_uniforms: int, n_head: int | None = None):
    """`chunk_steps` steps of a batch of lanes: body(st, u) -> (st, None) with u (lanes, n_uniforms), st.key
    (lanes, 2) the lanes' keys. Each block of `variate_block(chunk_steps)` steps first splits every lane's key and
    draws the block's variates from one half in one call (on CPU each `jax.random` call is a rolled loop: one call
    per step cost a fifth of a step, session 9). Blocks, not the whole chunk: a chunk's variates in one array (30 MB
    for 10 lanes × 20 000 steps) were allocated afresh and transposed on every call and fell out of the cache
    (docs/tasks.md, session 12). `chunk_variates` gives one lane's variates for stepping by hand.

    n_head: u is a `Variates` whose first n_head columns the block draws, the others only where a step asks for
    them. The block draws them step-minor (variate j of every step, then j + 1), which XLA's CPU code vectorises
    where it did not the step-major draw, and moves them to step-major for the loop (session 19: all 21 variates of
    a 20-lane step 2.6 → 1.4 µs, the first 7 alone 0.5)."""
    block = variate_block(chunk_steps)
    n = int(n_uniforms)
    k = n if n_head is None else int(n_head)
    # Variates by number need the partitionable threefry; without it the block draws all of them, as before.
    partitionable = bool(jax.config.jax_threefry_partitionable)
    if partitionable:  # variate j of step t is number t·n + j of the block's stream
        counts = (jax.lax.iota(jnp.uint32, block)[None, :] * jnp.uint32(n) + jax.lax.iota(jnp.uint32, k)[:, None])

    def one_block(st, _):
        keys = jax.vmap(jax.random.split)(st.key)
        if partitionable:
            us = jnp.moveaxis(jax.vmap(uniform_at, in_axes=(0, None))(keys[:, 1], counts), 2, 0)  # (block, L, k)
        else:
            us = jnp.swapaxes(jax.vmap(lambda kk: jax.random.uniform(kk, (block, n)))(keys[:, 1]), 0, 1)
        if n_head is None:
            step = body
        else:
            def step(st, x):
                return body(st, Variates(head=x[0], key=keys[:, 1], count=x[1] * jnp.uint32(n), n=n))
            us = (us, jax.lax.iota(jnp.uint32, block))
        st, _ = jax.lax.scan(step, st.replace(key=keys[:, 0]), us)
        return st, None

    return jax.lax.scan(one_block, st, None, length=chunk_steps // block)[0]


def chunk_variates(key: jax.Array, chunk_steps: int, n_uniforms: int) -> tuple[jax.Array, jax.Array]:
    """What `scan_in_blocks` draws for one lane with key `key`: (the lane's key after the chunk, variates
    (chunk_steps, n_uniforms) in step order)."""
    block, us = variate_block(chunk_steps), []
    for _ in range(chunk_steps // block):
        key, k_u = jax.random.split(key)
        us.append(jax.random.uniform(k_u, (block, n_uniforms)))
    return key, jnp.concatenate(us)


def _own_buffers(tree):
    """A copy of `tree` with a buffer of its own per leaf (a chunk that donates its input must not get one array
    twice, as `init` gives s and s_start, nor an array the caller still holds)."""
    return jax.tree.map(jnp.copy, tree)


def _take(tree, idx: np.ndarray):
    return jax.tree.map(lambda x: x[jnp.asarray(idx)], tree)


def _put(tree, idx: np.ndarray, part):
    return jax.tree.map(lambda x, y: x.at[jnp.asarray(idx)].set(y), tree, part)


def run_lanes(
    chunk_fn: Callable, carry, consts, n_episodes: int, chunk_steps: int, cap: int, progress: bool, label: str,
    checkpoint: str | Path | None = None, signature: dict[str, Any] | None = None, checkpoint_every_s: float = 300.0,
):
    """Host loop shared by both agents: call the jitted chunk until every lane has `n_episodes` episodes (or the
    step cap). chunk_fn(carry, consts) -> carry, both with a leading lane axis (consts may be None);
    carry.record is the lanes' EpisodeRecord. Returns (carry, total_steps, timings); total_steps is what the
    longest-running lane ran. chunk_fn may donate its carry (`run_chunk(..., donate=True)`): each call gets buffers
    that nothing else holds, and the carry passed in stays valid.

    A lane that has its episodes leaves the batch: the next chunks run only the lanes still going (one compile per
    new batch size). A lane's numbers do not depend on the batch it runs in (tested), so this only saves the steps
    that finished lanes would have run; timings["lane_steps"] counts the steps actually run.

    With `checkpoint` (a file path) the lanes' whole state is written there at most every `checkpoint_every_s`
    seconds, and a call that finds the file continues from it (the chunks are deterministic, so the result equals
    an uninterrupted run's); `signature` (a JSON-like dict naming the run) must then match the one saved, and the
    file is deleted when the run finishes."""
    t0 = time.perf_counter()
    timings = {"compile_s": 0.0, "run_s": 0.0, "lane_steps": 0, "lane_steps_run": 0}
    steps = 0
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None and ckpt.exists():
        ck = results_io.read_checkpoint(ckpt)
        leaves, treedef = jax.tree.flatten(carry)
        if ck.get("signature") != signature or len(ck["leaves"]) != len(leaves) or any(
                np.shape(a) != np.shape(b) for a, b in zip(ck["leaves"], leaves, strict=True)):
            raise ValueError(f"{ckpt} belongs to another run (its signature or lane state differs from this one); "
                             "delete it or use another output folder")
        carry = jax.tree.unflatten(treedef, [jnp.asarray(x, dtype=y.dtype)
                                             for x, y in zip(ck["leaves"], leaves, strict=True)])
        steps, timings = int(ck["steps"]), {**timings, **ck["timings"]}
        if progress:
            print(f"[{label}] resumed from {ckpt} at step {steps}", flush=True)
    saved = time.perf_counter()
    before = timings.pop("total_s_before", 0.0)
    counts = np.array(jax.device_get(carry.record.count))  # a writable host copy
    n_lanes = int(counts.shape[0])
    active = np.flatnonzero(counts < n_episodes)
    sub, sub_consts = ((_own_buffers(carry), consts) if len(active) == n_lanes
                       else (_take(carry, active), _take(consts, active)))
    new_shape = True  # the first chunk of a batch size includes its compile
    while steps < cap and len(active):
        tc = time.perf_counter()
        sub = chunk_fn(sub, sub_consts)
        sub_counts = np.asarray(jax.device_get(sub.record.count))
        dt = time.perf_counter() - tc
        timings["compile_s" if new_shape else "run_s"] += dt
        steps += chunk_steps
        timings["lane_steps"] += len(active) * chunk_steps
        if not new_shape:
            timings["lane_steps_run"] += len(active) * chunk_steps
        new_shape = False
        counts[active] = sub_counts
        if progress:
            print(f"[{label}] step {steps:>9d}  episodes min {counts.min():5d} mean {counts.mean():7.1f} "
                  f"of {n_episodes}  lanes running {len(active):3d}  ({time.perf_counter() - t0:6.1f} s)",
                  flush=True)
        if counts.min() >= n_episodes:
            break
        done = sub_counts >= n_episodes
        if done.any():  # finished lanes leave the batch
            carry = _put(carry, active, sub)
            active = active[~done]
            sub, sub_consts = _take(carry, active), _take(consts, active)
            new_shape = True
        if ckpt is not None and time.perf_counter() - saved >= checkpoint_every_s:
            carry = _put(carry, active, sub)
            so_far = dict(timings, total_s_before=before + time.perf_counter() - t0)
            results_io.write_checkpoint(ckpt, {"signature": signature, "steps": steps, "timings": so_far,
                                               "leaves": [np.asarray(x) for x in jax.tree.leaves(carry)]})
            saved = time.perf_counter()
    carry = sub if len(active) == n_lanes else _put(carry, active, sub)
    timings["total_s"] = before + time.perf_counter() - t0
    timings["lane_steps_per_s"] = timings["lane_steps"] / max(timings["total_s"], 1e-9)
    timings["steps_per_s_after_compile"] = (
        timings["lane_steps_run"] / timings["run_s"] if timings["run_s"] > 0 else float("nan")
    )
    if ckpt is not None and ckpt.exists():
        ckpt.unlink()
    return carry, steps, timings


def run_signature(config, **parts) -> dict[str, Any]:
    """What identifies a run for its checkpoint: the config (`identity_dict`: fields added later, at their
    default, are left out, so a checkpoint written before they existed still matches) and `parts`, as JSON data."""
    return json.loads(json.dumps({"config": identity_dict(config), **parts}, default=str, sort_keys=True))


def records_to_arrays(rec: EpisodeRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rec = jax.device_get(rec)
    lengths = np.asarray(rec.lengths).astype(np.float64)
    lengths[lengths == 0] = np.nan
    return lengths, np.asarray(rec.tasks), np.asarray(rec.solved)


# ----------------------------------------------------------------------------------------------- snapshots
@struct.dataclass
class Skills:
    """The frozen skills of one lane (stack along a leading lane axis)."""

    table: SkillTable
    option_offsets: jax.Array  # (O, tilings, d)
    option_w: jax.Array  # (O, n_actions, tilings, tiles)
    cut_off: jax.Array  # (C,) bool per cluster id: no chain of skills from it reaches every valley
    nodes: options.FrozenNodes  # the table's nodes laid out for the step's search (`options.nearest_cluster_frozen`)


def read_snapshot(snapshot: str | Path | dict) -> dict[str, np.ndarray]:
    """A snapshot written by `run_development` (path) or the same dict of arrays; clear error when missing."""
    if isinstance(snapshot, dict):
        return snapshot
    path = Path(snapshot)
    if not path.exists():
        raise FileNotFoundError(
            f"development snapshot {path} not found: run imrl_jax.agents.development.run_or_load(...) with this "
            "step in DevelopmentConfig.snapshot_steps (it writes <folder>/snapshot_<step>.npz)"
        )
    from imrl_jax.agents.development import load_snapshot

    return load_snapshot(path)


def skills_from_snapshot(snap: dict[str, np.ndarray], index: int, config: TaskConfig, name: str = "snapshot"):
    """Host side: the skills of development seed `index` as numpy arrays, checked against `config`."""
    missing = [k for k in ("option_w", "option_offsets", *(f"table/{f}" for f in TABLE_FIELDS)) if k not in snap]
    if missing:
        raise ValueError(f"{name} lacks {missing}; is it a snapshot written by run_development?")
    n_seeds = int(snap["option_w"].shape[0])
    if not 0 <= index < n_seeds:
        raise ValueError(f"{name} holds {n_seeds} development seeds, seed index {index} requested")
    w = np.asarray(snap["option_w"][index])
    off = np.asarray(snap["option_offsets"][index])
    oc = config.options
    tiles = math.prod(n + 1 for n in oc.resolutions)
    env = MultiValley(config.n_valleys)
    want_w = (env.n_actions, oc.n_tilings, tiles)
    if w.ndim != 4 or w.shape[1:] != want_w:
        raise ValueError(
            f"{name}: option_w per seed has shape {w.shape}, the config's option CMAC needs (O, *{want_w}) "
            f"(resolutions {oc.resolutions}, {oc.n_tilings} tilings, {env.n_actions} actions): snapshot/config "
            "mismatch"
        )
    if off.shape != (w.shape[0], oc.n_tilings, env.obs_dim):
        raise ValueError(f"{name}: option_offsets per seed has shape {off.shape}, expected "
                         f"{(w.shape[0], oc.n_tilings, env.obs_dim)}: snapshot/config mismatch")
    table = {f: np.asarray(snap[f"table/{f}"][index]) for f in TABLE_FIELDS}
    if table["option_src"].shape != (w.shape[0],):
        raise ValueError(f"{name}: the skill table has {table['option_src'].shape} option slots but option_w has "
                         f"{w.shape[0]}")
    if table["nodes"].ndim != 2 or table["nodes"].shape[1] != env.obs_dim:
        raise ValueError(f"{name}: table nodes have shape {table['nodes'].shape}, expected (N, {env.obs_dim})")
    if not np.all(np.isfinite(table["nodes"][table["node_valid"]])):
        raise ValueError(f"{name}: table nodes contain NaN or inf")
    return table, off, w


def skills_digest(snapshot: str | Path | dict, indices: Sequence[int], config: TaskConfig) -> str:
    """A hash of the skills that lanes with development seeds `indices` of `snapshot` start from (graph nodes,
    clusters, skill slots, option values and offsets). Two settings with the same digest, config and RNG seeds
    give the same task-phase results, so one run serves both."""
    import hashlib

    snap = read_snapshot(snapshot)
    h = hashlib.sha1()
    for i in indices:
        table, off, w = skills_from_snapshot(snap, int(i), config)
        for a in (*(table[f] for f in TABLE_FIELDS), off, w):
            a = np.ascontiguousarray(a)
            h.update(str((a.dtype, a.shape)).encode())
            h.update(a.tobytes())
    return h.hexdigest()


def cut_off_clusters(env: MultiValley, table) -> np.ndarray:
    """Host side: (C,) bool over the cluster ids of one lane's table (C = max id + 1): True for a cluster with nodes
    from which no chain of valid skills (source → target cluster) reaches a cluster of every valley. A car there
    can never get to some task's target valley over the skills alone."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    valley = cluster_valleys(env, table)
    n = len(valley)
    out = np.zeros(n, bool)
    if n == 0:
        return out
    src, dst, ok = (np.asarray(getattr(table, f)) for f in ("option_src", "option_dst", "option_valid"))
    keep = ok & (src >= 0) & (dst >= 0) & (src < n) & (dst < n)
    graph = coo_matrix((np.ones(int(keep.sum())), (src[keep], dst[keep])), shape=(n, n)).tocsr()
    reach = np.isfinite(shortest_path(graph, directed=True, unweighted=True))  # reach[i, i] is True
    has_nodes = valley >= 0
    for c in np.flatnonzero(has_nodes):
        out[c] = len(set(valley[reach[c] & has_nodes].tolist())) < env.n_valleys ** 2
    return out


class Capacity(NamedTuple):
    """Array capacities of a batch of lanes' skills (`stack_skills`): node slots, option slots, cluster ids (the
    `cut_off` length) and the frozen search's key multiplier k (a power of two). A lane's numbers do not depend on
    them as long as they hold its own skills (tested), so lanes of different settings can share a batch."""

    nodes: int
    options: int
    clusters: int
    k: int


def skills_capacity(parts: Sequence[tuple[dict, np.ndarray, np.ndarray]], n_valleys: int = 2) -> Capacity:
    """The smallest `Capacity` that holds every lane of `parts` (nodes and skills are filled from index 0 by
    `options.build`)."""
    return _capacity_and_cuts(parts, n_valleys)[0]


def _capacity_and_cuts(parts, n_valleys: int) -> tuple[Capacity, list[np.ndarray]]:
    env = MultiValley(n_valleys)
    cuts = [cut_off_clusters(env, SimpleNamespace(**t)) for t, _, _ in parts]
    n_nodes = max(1, max(int(np.flatnonzero(t["node_valid"]).max(initial=-1)) + 1 for t, _, _ in parts))
    n_opts = max(1, max(int(np.flatnonzero(t["option_valid"]).max(initial=0)) + 1 for t, _, _ in parts))
    k = max(int(options.frozen_nodes(SimpleNamespace(**t)).k) for t, _, _ in parts)
    return Capacity(n_nodes, n_opts, max(1, max(len(c) for c in cuts)), k), cuts


def _fit(a: np.ndarray, n: int, fill) -> np.ndarray:
    """`a` cut or padded with `fill` to n entries along its first axis."""
    a = np.asarray(a)
    if a.shape[0] >= n:
        return a[:n]
    return np.concatenate([a, np.full((n - a.shape[0], *a.shape[1:]), fill, a.dtype)])


def stack_skills(parts: Sequence[tuple[dict, np.ndarray, np.ndarray]], n_valleys: int = 2,
                 capacity: Capacity | None = None) -> Skills:
    """Stack lanes, trimming the node and option capacities to what some lane uses (a smaller nearest-node search
    and smaller value tables), or fitting them to `capacity` (at least `skills_capacity(parts)`; a ValueError
    names what does not fit). The nodes get `SEARCH_CANDIDATES` candidates each for the step's local search where
    the node capacity exceeds `SEARCH_MIN_NODES`, none otherwise."""
    need, cuts = _capacity_and_cuts(parts, n_valleys)
    cap = need if capacity is None else Capacity(*capacity)
    short = [f for f, a, b in zip(Capacity._fields, cap, need, strict=True) if a < b]
    if short:
        raise ValueError(f"capacity {tuple(cap)} is too small for these skills (need {tuple(need)}): {short}")
    tables, offs, ws, cut_off = [], [], [], np.zeros((len(parts), cap.clusters), bool)
    for i, ((t, off, w), c) in enumerate(zip(parts, cuts, strict=True)):
        tables.append(SkillTable(
            nodes=jnp.asarray(_fit(t["nodes"], cap.nodes, 0.0), jnp.float32),
            node_cluster=jnp.asarray(_fit(t["node_cluster"], cap.nodes, -1), jnp.int32),
            node_valid=jnp.asarray(_fit(t["node_valid"], cap.nodes, False), bool),
            option_src=jnp.asarray(_fit(t["option_src"], cap.options, -1), jnp.int32),
            option_dst=jnp.asarray(_fit(t["option_dst"], cap.options, -1), jnp.int32),
            option_valid=jnp.asarray(_fit(t["option_valid"], cap.options, False), bool),
        ))
        offs.append(jnp.asarray(_fit(off, cap.options, 0.0), jnp.float32))
        ws.append(jnp.asarray(_fit(w, cap.options, 0.0), jnp.float32))
        cut_off[i, : len(c)] = c
    n_near = SEARCH_CANDIDATES if cap.nodes > SEARCH_MIN_NODES else 0
    nodes = jax.tree.map(lambda *a: jnp.stack(a), *[options.frozen_nodes(tb, cap.k, n_near) for tb in tables])
    return Skills(table=options.stack(tables), option_offsets=jnp.stack(offs), option_w=jnp.stack(ws),
                  cut_off=jnp.asarray(cut_off), nodes=nodes)


# ----------------------------------------------------------------------------------------------- device
@struct.dataclass
class TaskState:
    """What one lane carries through the scan."""

    env_state: EnvState
    s: jax.Array  # (d,) scaled state
    cluster: jax.Array  # () int32 c(s), cached from the previous step's search
    node: jax.Array  # () int32 the node nearest to s, where the next step's search looks first
    choice: jax.Array  # () int32 running choice: skill slot < O, or O + a for the primitive fallback a
    need_choice: jax.Array  # () bool
    s_start: jax.Array  # (d,) where the running choice was made
    smdp: SMDPReturn  # discounted external return of the running choice
    # Both value tables in CMAC's action-last layout (one row of all actions per tile: fewer, larger gathers).
    option_w: jax.Array  # (O, tilings, tiles, n_actions) skill values (keep learning)
    top_cmac: cmac.CMACParams  # one coding per task, action_last
    top_w: jax.Array  # (n_tasks, tilings, tiles, O + n_actions)
    key: jax.Array
    record: EpisodeRecord
    trace: traces.Trace | None = None  # the running skill's eligibility trace, only with options.trace_lambda > 0


# Lanes of a batch whose top-level work (a choice, an update) and full nearest-node search a step does apart from the
# rest (`TaskAgent.few_lanes`; 0: for the whole batch whenever one lane needs it). In Figure 7 the top level works on
# ~1 step in 4 of a 10-lane batch, and then for 1.1 lanes on average (docs/tasks.md, session 18).
FEW_LANES = 2


def _lane(tree, i):
    """Lane i of a batch's pytree (leading lane axis): one gather per leaf (XLA drops those not used)."""
    return jax.tree.map(lambda x: x[i], tree)


class TaskAgent:
    """Device side of the skill agent for one config and one option capacity O; all methods are pure."""

    def __init__(self, config: TaskConfig, n_options: int, few_lanes: int = FEW_LANES):
        self.config = config
        self.env = MultiValley(config.n_valleys)
        self.params = config.env
        self.bounds = self.env.bounds
        self.n_options = int(n_options)
        self.n_choices = self.n_options + self.env.n_actions
        # One option slot is the exploration slot alone, which is never a choice: no skill can run, every choice
        # is a primitive action, and a step needs neither the skills' values nor c(s') (docs/tasks.md, session
        # 17: the lanes without skills batch apart with this capacity).
        self.skill_free = self.n_options == 1
        # A batch step runs the top level, and the search over every node, for the lanes that need them apart from
        # the others where at most `few_lanes` do (docs/tasks.md, session 18). Without skills every lane chooses
        # on every step, so there is nothing to set apart.
        if int(few_lanes) != few_lanes or few_lanes < 0:
            raise ValueError(f"few_lanes must be a non-negative integer, got {few_lanes!r}")
        self.few_lanes = 0 if self.skill_free else int(few_lanes)
        self._chunk = jax.jit(self._scan_chunk)
        # Donating the lane state lets XLA update the value tables in place; otherwise every call copies them
        # (~100 MB for 10 lanes) into fresh pages (docs/tasks.md, session 12).
        self._chunk_donated = jax.jit(self._scan_chunk, donate_argnums=0)

    def init(self, key: jax.Array, skills: Skills) -> TaskState:
        c = self.config
        k_top, k_env, k_run = jax.random.split(key, 3)
        top_cmac = cmac.make(k_top, c.top_resolutions, c.options.n_tilings, n_codings=self.env.n_tasks,
                             action_last=True)
        obs, env_state = first_task(self.env, k_env, self.params, allowed_tasks(c))
        s = scale(obs, self.bounds)
        cluster, node = options.nearest_node_frozen(skills.nodes, s)
        return TaskState(
            env_state=env_state, s=s, cluster=cluster, node=node,
            choice=jnp.zeros((), jnp.int32), need_choice=jnp.asarray(True), s_start=s, smdp=qlearning.smdp_start(),
            option_w=cmac.to_action_last(skills.option_w), top_cmac=top_cmac,
            top_w=cmac.init_weights(top_cmac, self.n_choices, c.top_init_value), key=k_run,
            record=record_init(c.n_episodes), trace=self._empty_trace(),
        )

    def option_cmac(self, skills: Skills) -> cmac.CMACParams:
        """The skills' coding as the lane state holds their values (`TaskState.option_w`, action-last; the
        snapshot's `Skills.option_w` is in CMAC's default layout)."""
        oc = self.config.options
        return cmac.CMACParams(skills.option_offsets, oc.resolutions, oc.n_tilings, action_last=True)

    def _empty_trace(self) -> traces.Trace | None:
        oc = self.config.options
        if oc.trace_lambda <= 0:
            return None
        return traces.empty(options.trace_length(oc, self.config.qlearning.gamma), oc.n_tilings)

    def choices_available(self, table: SkillTable, cluster: jax.Array, cut_off: jax.Array | None = None) -> jax.Array:
        """(O + n_actions,) bool: the skills starting in `cluster` (never exploration); the primitive actions
        only where there is no such skill (everywhere with `config.primitives`; also where `cut_off[cluster]` with
        `config.primitives_where_cut_off`)."""
        skills = options.available_in_cluster(table, cluster).at[options.EXPLORATION].set(False)
        prim = ~jnp.any(skills) | self.config.primitives
        if self.config.primitives_where_cut_off and cut_off is not None:
            c = jnp.clip(cluster, 0, cut_off.shape[0] - 1)
            prim = prim | ((cluster >= 0) & (cluster < cut_off.shape[0]) & cut_off[c])
        return jnp.concatenate([skills, jnp.broadcast_to(prim, (self.env.n_actions,))])

    @property
    def n_uniforms(self) -> int:
        """Uniform variates one step uses: the choice's ε-greedy draw (two, whatever the option capacity), the
        action's, the protocol's."""
        return 2 + self.env.n_actions + 1 + protocol_uniforms(self.env)

    def agent_step(self, st: TaskState, skills: Skills, u: jax.Array | None = None) -> TaskState:
        """One step of one lane. u: the step's (n_uniforms,) uniform variates; None draws them from st.key (and
        advances it), as a caller stepping by hand would; the chunks draw a whole chunk's variates at once."""
        if u is None:
            k_next, k_u = jax.random.split(st.key)
            u = jax.random.uniform(k_u, (self.n_uniforms,))
            st = st.replace(key=k_next)
        u_choice, u_act = self._split_u(u)
        st = self._choose(st, skills, u_choice)
        st, ended, s_next, terminated, cluster_next, task = self._act(st, skills, u_act)
        return st.replace(top_w=self._top_update(st, skills, ended, s_next, terminated, cluster_next, task))

    def _split_u(self, u: jax.Array) -> tuple[jax.Array, jax.Array]:
        return u[..., :2], u[..., 2:]

    def _choose(self, st: TaskState, skills: Skills, u_choice: jax.Array) -> TaskState:
        """1. Where the last choice ended, choose anew (skill or primitive) by the task's top-level values."""
        avail = self.choices_available(skills.table, st.cluster, skills.cut_off)
        q_top = cmac.q_values(st.top_cmac, st.top_w, st.s, st.env_state.task)
        chosen = qlearning.epsilon_greedy_u2(u_choice, q_top, self.config.qlearning.epsilon, avail)
        return st.replace(
            choice=jnp.where(st.need_choice, chosen, st.choice),
            s_start=jnp.where(st.need_choice, st.s, st.s_start),
            smdp=jax.tree.map(lambda a, b: jnp.where(st.need_choice, a, b), qlearning.smdp_start(), st.smdp),
        )

    def _move(self, st: TaskState, skills: Skills, u_act: jax.Array):
        """2.–3. The choice acts and the domain steps: (action, Q of the running skill at s, stepped env state,
        reward, terminated, truncated)."""
        q = self.config.qlearning
        choice = st.choice
        if self.skill_free:  # the first step chooses before it acts, so choice >= n_options here
            q_opt, action = jnp.zeros(self.env.n_actions, jnp.float32), choice - self.n_options
        else:
            is_skill = choice < self.n_options
            opt = jnp.where(is_skill, choice, options.EXPLORATION)
            q_opt = cmac.q_values(self.option_cmac(skills), st.option_w, st.s, opt)
            u_eps = u_act[: self.env.n_actions + 1]
            action = jnp.where(is_skill, qlearning.epsilon_greedy_u(u_eps, q_opt, q.epsilon),
                               choice - self.n_options)
        obs, env_state, reward, terminated, truncated, _ = self.env.step(st.key, st.env_state, action, self.params)
        return action, q_opt, env_state, reward, terminated, truncated

    def _protocol(self, st: TaskState, env_state: EnvState, terminated, truncated, u_act: jax.Array):
        """6. The task protocol after the step: (env state, record)."""
        c = self.config
        env_state, record, _ = continue_protocol(self.env, None, env_state, terminated, truncated, st.record,
                                                 allowed_tasks(c), u_act[self.env.n_actions + 1 :], c.timeout_reset,
                                                 self.params)
        return env_state, record

    def _act(self, st: TaskState, skills: Skills, u_act: jax.Array):
        """2.–4. and 6. for one lane: `_move`, `_protocol`, `_learn`."""
        action, q_opt, stepped, reward, terminated, truncated = self._move(st, skills, u_act)
        env_state, record = self._protocol(st, stepped, terminated, truncated, u_act)
        return self._learn(st, skills, action, q_opt, stepped, env_state, record, reward, terminated, truncated)

    def _after(self, stepped: EnvState, env_state: EnvState, terminated, truncated):
        """(s', the state the next step starts from): they differ after a timeout with `timeout_reset`, where the
        protocol put the car elsewhere."""
        s_next = scale(self.env.get_obs(stepped), self.bounds)
        if not self.config.timeout_reset:
            return s_next, s_next
        reset = truncated & ~terminated
        return s_next, jnp.where(reset, scale(self.env.get_obs(env_state), self.bounds), s_next)

    def _search_one(self, skills: Skills, st: TaskState, s: jax.Array):
        """(cluster, node) nearest to one lane's s; without skills (`skill_free`) c(s) decides nothing and is not
        searched: the lane keeps the cluster and node of its start."""
        if self.skill_free:
            return st.cluster, st.node
        return options.nearest_node_frozen(skills.nodes, s)

    def search_batch(self, nodes: options.FrozenNodes, s: jax.Array, anchor: jax.Array):
        """(cluster, node) nearest to each lane's s (lane axis first), the answer of `options.nearest_node_frozen`.
        A lane whose s is within the safe radius of its anchor (the node found last) needs to look at the anchor's
        K candidates only (`options.nearest_near`), the others at every node: the batch searches every node for
        those lanes alone where they are at most `few_lanes`, for every lane where more (on ~1 step in 10 some lane
        of 10 is outside, in Figure 7, and then mostly one), and always without candidates (`n_near` 0)."""
        full = jax.vmap(options.nearest_node_frozen)
        if nodes.n_near == 0:
            return full(nodes, s)
        rows = jax.vmap(options.near_row)(nodes, anchor)
        inside = jax.vmap(options.near_inside)(nodes, rows, s)

        def local(*_):
            return jax.vmap(options.nearest_near)(nodes, rows, s)

        def few(idx, *_):
            cluster, node = local()
            fc, fn = jax.vmap(lambda i: options.nearest_node_frozen(_lane(nodes, i), s[i]))(idx)
            return cluster.at[idx].set(fc, mode="drop"), node.at[idx].set(fn, mode="drop")

        return self._by_count(~inside, local, few, lambda *_: full(nodes, s))

    def _first_lanes(self, mask: jax.Array) -> jax.Array:
        """(few_lanes,) int32: the first `few_lanes` lanes where `mask` (L,) holds, in order, then L (out of range:
        a gather there clamps to the last lane and a scatter with mode="drop" leaves it out)."""
        n = mask.shape[0]
        lane = jnp.arange(n, dtype=jnp.int32)
        out = []
        for _ in range(self.few_lanes):
            i = jnp.argmax(mask).astype(jnp.int32)
            out.append(jnp.where(mask[i], i, jnp.int32(n)))
            mask = mask & (lane != i)
        return jnp.stack(out)

    def _by_count(self, mask: jax.Array, none: Callable, few: Callable, full: Callable, *operands):
        """none(*operands) where no lane of `mask` (L,) holds, few(`_first_lanes(mask)`, *operands) where at most
        `few_lanes` do, full(*operands) otherwise: three forms of one answer, at the cost of the lanes they work
        on. For small answers: a table in them would be copied on every step (`_update_by_count`)."""
        n = jnp.sum(mask)
        if self.few_lanes == 0 or mask.shape[0] <= self.few_lanes:
            return jax.lax.cond(n > 0, full, none, *operands)
        return jax.lax.cond(
            n == 0, none,
            lambda *ops: jax.lax.cond(n <= self.few_lanes, lambda *o: few(self._first_lanes(mask), *o), full, *ops),
            *operands)

    def _update_by_count(self, mask: jax.Array, table: jax.Array, few: Callable, full: Callable, *operands):
        """`table` updated by few(`_first_lanes(mask)`, table, *operands) where 1 to `few_lanes` lanes of `mask`
        hold, by full(table, *operands) where more, and as it is where none. Two conditionals in a row, each of
        which either updates the table or passes it on: XLA then updates it in place, where one conditional of
        three branches, or two nested, made it copy the table on every step (session 18)."""
        n = jnp.sum(mask)

        def keep(t, *_):
            return t

        if self.few_lanes == 0 or mask.shape[0] <= self.few_lanes:
            return jax.lax.cond(n > 0, full, keep, table, *operands)
        table = jax.lax.cond((n > 0) & (n <= self.few_lanes), lambda t, *o: few(self._first_lanes(mask), t, *o),
                             keep, table, *operands)
        return jax.lax.cond(n > self.few_lanes, full, keep, table, *operands)

    def _choose_few(self, st: TaskState, skills: Skills, u_choice: jax.Array, idx: jax.Array) -> TaskState:
        """`_choose` of a batch (lane axis first) where only lanes `idx` (`_first_lanes`) need a choice: their
        top-level values are read from the batch's table, which is not copied."""
        eps = self.config.qlearning.epsilon

        def one(i):
            avail = self.choices_available(_lane(skills.table, i), st.cluster[i], skills.cut_off[i])
            q_top = cmac.q_values(_lane(st.top_cmac, i), st.top_w, st.s[i], st.env_state.task[i], lane=i)
            return qlearning.epsilon_greedy_u2(u_choice[i], q_top, eps, avail)

        def put(x, v):
            return x.at[idx].set(v, mode="drop")

        start = jax.tree.map(lambda x: jnp.broadcast_to(x, idx.shape), qlearning.smdp_start())
        return st.replace(choice=put(st.choice, jax.vmap(one)(idx)), s_start=put(st.s_start, st.s[idx]),
                          smdp=jax.tree.map(put, st.smdp, start))

    def _top_few(self, st: TaskState, skills: Skills, idx: jax.Array, s_next, terminated, cluster_next,
                 task) -> jax.Array:
        """`_top_update` of a batch where only lanes `idx` (`_first_lanes`) ended their choice: their SMDP targets
        from the batch's table, and one scatter of their deltas into it."""
        q = self.config.qlearning

        def one(i):
            avail_next = self.choices_available(_lane(skills.table, i), cluster_next[i], skills.cut_off[i])
            tc = _lane(st.top_cmac, i)
            q_next = cmac.q_values(tc, st.top_w, s_next[i], task[i], lane=i)
            y = qlearning.smdp_target(_lane(st.smdp, i), q_next, terminated[i], avail_next)
            return cmac.update_at(tc, st.top_w, st.s_start[i], st.choice[i], y, q.lr, task[i], lane=i)

        at, delta = jax.vmap(one)(idx)  # at[0] is idx itself: lanes out of range are dropped below
        at = tuple(a[:, None] if a.ndim == 1 else a for a in at)
        return st.top_w.at[at].add(delta[:, None], mode="drop")

    def _learn(self, st: TaskState, skills: Skills, action, q_opt, stepped: EnvState, env_state: EnvState,
               record: EpisodeRecord, reward, terminated, truncated, found=None):
        """4. The running skill learns; the lane state moves on. `stepped` is the domain's state after the step,
        `env_state` the same after the protocol; `found`: ((s', s_after), (cluster, node) of s_after) when the
        caller searched (the chunk does, for the whole batch), else None. Returns the lane state (top-level
        values untouched, `need_choice` = the choice ended) and what the top level's update needs: (state, ended,
        s', terminated, c(s'), the task this step ran under: the protocol may have drawn the next)."""
        c = self.config
        q = c.qlearning
        table = skills.table
        opt_cmac = self.option_cmac(skills)
        choice, task = st.choice, st.env_state.task
        is_skill = choice < self.n_options
        opt = jnp.where(is_skill, choice, options.EXPLORATION)
        # The search runs after the protocol: after a timeout with `timeout_reset` the car is elsewhere, and one
        # search per step serves the state the next step starts from.
        if found is None:
            s_next, s_after = self._after(stepped, env_state, terminated, truncated)
            cluster_after, node_after = self._search_one(skills, st, s_after)
        else:
            (s_next, s_after), (cluster_after, node_after) = found
        if self.skill_free:  # a primitive action is a choice of one step, and no skill learns
            smdp = qlearning.smdp_accumulate(st.smdp, reward, q.gamma)
            ended = jnp.ones((), bool)
            st = st.replace(env_state=env_state, s=s_after, need_choice=ended, smdp=smdp, record=record)
            return st, ended, s_next, terminated, st.cluster, task
        if c.timeout_reset:
            # The step that timed out learns as if s' were still in c(s): s' is one step from s, and this is one
            # step in 10⁴.
            cluster_next = jnp.where(truncated & ~terminated, st.cluster, cluster_after)
        else:
            cluster_next = cluster_after

        # 4. The running skill learns from its pseudo-reward only.
        trace = st.trace
        outcome = options.outcome_in_cluster(table, opt, cluster_next)
        skill_ended = cluster_next != table.option_src[opt]
        if c.options.intra_option and c.learn_options:
            # Every skill that may start in s learns from this transition, whichever choice acted.
            learners = options.skill_learners(table, st.cluster, opt, True)
            option_w = options.skill_update(opt_cmac, st.option_w, table, st.s, action, s_next, cluster_next,
                                            learners, c.options, options.discount(c.options, q.gamma), q.lr)
        else:
            r_o = options.pseudo_reward(outcome, c.options.step_reward, c.options.failure_reward)
            q_next = cmac.q_values(opt_cmac, st.option_w, s_next, opt)
            gamma_o = options.discount(c.options, q.gamma)
            y_o = qlearning.one_step_target(r_o, q_next, skill_ended, gamma_o)
            lr_o = jnp.where(is_skill & c.learn_options, q.lr, 0.0)
            if trace is None:
                option_w = cmac.update(opt_cmac, st.option_w, st.s, action, y_o, lr_o, opt, q=q_opt[action])
            else:
                trace = traces.skill_step(trace, opt_cmac, st.s, action, opt, st.need_choice, is_skill,
                                          c.options.trace_lambda * gamma_o, c.options.trace_min)
                option_w = traces.update(opt_cmac, st.option_w, trace, y_o - q_opt[action], lr_o)

        ended = jnp.where(is_skill, skill_ended, True) | terminated | truncated
        smdp = qlearning.smdp_accumulate(st.smdp, reward, q.gamma)
        st = st.replace(env_state=env_state, s=s_after, cluster=cluster_after, node=node_after,
                        need_choice=ended, smdp=smdp, option_w=option_w, record=record, trace=trace)
        return st, ended, s_next, terminated, cluster_next, task

    def _top_update(self, st: TaskState, skills: Skills, ended, s_next, terminated, cluster_next, task) -> jax.Array:
        """5. Top level: SMDP Q-learning on the external reward of `task` (the one the choice ran under), applied
        where the choice ended; returns the new top-level values."""
        q = self.config.qlearning
        avail_next = self.choices_available(skills.table, cluster_next, skills.cut_off)
        q_top_next = cmac.q_values(st.top_cmac, st.top_w, s_next, task)
        y_top = qlearning.smdp_target(st.smdp, q_top_next, terminated, avail_next)
        return cmac.update(st.top_cmac, st.top_w, st.s_start, st.choice, y_top, jnp.where(ended, q.lr, 0.0), task)

    def _scan_chunk(self, st: TaskState, skills: Skills) -> TaskState:
        """A chunk of steps of a batch of lanes (leading axis). The scan runs over the batch, not one lane: the
        top level's work (a choice, an update) and the protocol are skipped on a step where no lane of the batch
        needs them, which with skills running for tens of steps and episodes for thousands is most steps, and the
        top level works for those lanes alone where they are at most `few_lanes` (the result is the same as
        stepping every lane, bit for bit: tested). The variates: `scan_in_blocks`."""
        choose, move, learn = jax.vmap(self._choose), jax.vmap(self._move), jax.vmap(self._learn)
        protocol, top, after = jax.vmap(self._protocol), jax.vmap(self._top_update), jax.vmap(self._after)

        n_head = 2 + self.env.n_actions + 1  # the choice's and the action's; the protocol's where it runs

        def body(st, u):
            u_choice, u_act = self._split_u(u.cols(0, n_head))

            def chosen(s):  # what a choice changes (the tables stay out of the conditional's answer)
                return s.choice, s.s_start, s.smdp

            choice, s_start, smdp = self._by_count(
                st.need_choice, chosen, lambda idx, s: chosen(self._choose_few(s, skills, u_choice, idx)),
                lambda s: chosen(choose(s, skills, u_choice)), st)
            st = st.replace(choice=choice, s_start=s_start, smdp=smdp)
            action, q_opt, stepped, reward, terminated, truncated = move(st, skills, u_act)
            env_state, record = jax.lax.cond(jnp.any(terminated | truncated),
                                             lambda: protocol(st, stepped, terminated, truncated, u.cols(2, u.n)),
                                             lambda: (stepped, st.record))
            states = after(stepped, env_state, terminated, truncated)
            found = (states, (st.cluster, st.node) if self.skill_free else
                      self.search_batch(skills.nodes, states[1], st.node))
            st, ended, s_next, terminated, cluster_next, task = learn(st, skills, action, q_opt, stepped, env_state,
                                                                      record, reward, terminated, truncated, found)

            def top_few(idx, w, s):
                return self._top_few(s.replace(top_w=w), skills, idx, s_next, terminated, cluster_next, task)

            def top_all(w, s):
                return top(s.replace(top_w=w), skills, ended, s_next, terminated, cluster_next, task)

            # The rest of the lane state goes in without the table, which the conditionals update in place.
            top_w = self._update_by_count(ended, st.top_w, top_few, top_all, st.replace(top_w=None))
            return st.replace(top_w=top_w), None

        return scan_in_blocks(body, st, self.config.chunk_steps, self.n_uniforms, n_head)

    def run_chunk(self, st: TaskState, skills: Skills, donate: bool = False) -> TaskState:
        """`chunk_steps` steps of a batch of lanes (jitted). With `donate` the call consumes `st`: its arrays
        are deleted and must not be used afterwards (faster: the tables are updated in place)."""
        return (self._chunk_donated if donate else self._chunk)(st, skills)


def run_tasks_batch(
    config: TaskConfig,
    sources: Sequence[tuple[str | Path | dict, Sequence[int], Sequence[int]]],
    labels: Sequence[str] | None = None,
    progress: bool = True,
    checkpoint: str | Path | None = None,
    checkpoint_every_s: float = 300.0,
) -> list[TaskResults]:
    """Several task-phase runs in one vmapped call (all their lanes advance together).

    sources: per run (snapshot, seeds, snapshot_indices): lane k of a run uses development seed
    snapshot_indices[k] of the snapshot and the RNG seed seeds[k]. Returns one TaskResults per run.
    checkpoint: a file to keep the lanes' state in while running, so that an interrupted call started again with
    the same arguments continues where it was (`run_lanes`).
    """
    if not sources:
        raise ValueError("sources must not be empty")
    labels = list(labels) if labels is not None else [f"run{i}" for i in range(len(sources))]
    parts, keys, sizes = [], [], []
    for (snapshot, seeds, idx), lab in zip(sources, labels, strict=True):
        seeds, idx = [int(s) for s in seeds], [int(i) for i in idx]
        if not seeds or len(seeds) != len(idx):
            raise ValueError(f"{lab}: seeds and snapshot indices must be non-empty and of equal length")
        snap = read_snapshot(snapshot)
        name = str(snapshot) if not isinstance(snapshot, dict) else f"snapshot of {lab}"
        parts += [skills_from_snapshot(snap, i, config, name) for i in idx]
        keys += [jax.random.PRNGKey(s) for s in seeds]
        sizes.append(seeds)
    skills = stack_skills(parts, config.n_valleys)
    agent = TaskAgent(config, int(skills.option_w.shape[1]))
    carry = jax.vmap(agent.init)(jnp.stack(keys), skills)
    signature = run_signature(config, layout="action_last", variates=variate_block(config.chunk_steps),
                              labels=labels, sources=[
        [src if isinstance(src, str | Path) else "dict", se, ix] for src, se, ix in sources])
    chunk = functools.partial(agent.run_chunk, donate=True)
    carry, steps, timings = run_lanes(chunk, carry, skills, config.n_episodes, config.chunk_steps,
                                      step_cap(config), progress, "tasks " + "+".join(labels), checkpoint, signature,
                                      checkpoint_every_s)
    lengths, tasks, solved = records_to_arrays(carry.record)
    out, start = [], 0
    for seeds, lab in zip(sizes, labels, strict=True):
        sl = slice(start, start + len(seeds))
        out.append(TaskResults(config=config, seeds=seeds, steps_per_episode=lengths[sl], tasks=tasks[sl],
                               solved=solved[sl], total_steps=steps, timings=dict(timings), label=lab))
        start += len(seeds)
    return out


def run_and_save(items: Sequence[tuple[Any, str | Path | dict | None, Sequence[int], str, str | Path, str | Path]],
                 progress: bool = True) -> list[str]:
    """Run task-phase settings one after another and save each. items: (config, snapshot, seeds, label, folder,
    checkpoint); a skill setting (TaskConfig) runs as `run_tasks_batch(config, [(snapshot, seeds, seeds)],
    [label], checkpoint=...)`, the flat agent (FlatConfig, snapshot None) as `flat.run_flat`; each is written to
    its folder (`TaskResults.save`). For a worker process of `imrl_jax.runtime.map_on_cores`: the results travel
    as files, and a finished setting survives an interruption of the others. Returns the folders."""
    from imrl_jax.agents.flat import FlatConfig, run_flat

    done = []
    for config, snapshot, seeds, label, folder, ckpt in items:
        seeds = [int(x) for x in seeds]
        if isinstance(config, FlatConfig):
            r = run_flat(config, seeds, progress=progress, checkpoint=ckpt)
        else:
            r = run_tasks_batch(config, [(snapshot, seeds, seeds)], [label], progress=progress, checkpoint=ckpt)[0]
        r.save(folder)
        done.append(str(folder))
    return done


def run_tasks(
    config: TaskConfig,
    snapshot: str | Path | dict,
    seeds: Sequence[int] = (0,),
    snapshot_indices: Sequence[int] | None = None,
    progress: bool = True,
) -> TaskResults:
    """The task phase over the skills of a development snapshot, one lane per seed (vmapped).

    Lane k uses development seed snapshot_indices[k] (default k) and RNG seed seeds[k].
    Returns TaskResults with steps_per_episode (n_seeds, n_episodes).
    """
    seeds = [int(s) for s in seeds]
    idx = list(range(len(seeds))) if snapshot_indices is None else [int(i) for i in snapshot_indices]
    return run_tasks_batch(config, [(snapshot, seeds, idx)], ["skills"], progress)[0]


# ----------------------------------------------------------------------------------------------- reference line
def pumping_action(env: MultiValley, state: EnvState, brake_speed) -> jax.Array:
    """A hand-made controller for the current task (the reference line of Fig. 7). The dynamics are separable per
    axis and every action pushes both axes, so each axis is controlled on its own: an axis whose valley differs
    from the target's pumps energy (push along the velocity, toward the target when at rest) until it crosses;
    an axis already in the target valley brakes (push against the velocity) while its speed exceeds
    `brake_speed`, else pushes toward the target centre."""
    target = jnp.asarray(env.tasks)[state.task, 1]
    centre = env.valley_centre(target)
    p, v = state.position, state.velocity
    here = env.valley_index(p)
    n = env.n_valleys
    axis_here = jnp.stack([here % n, here // n])
    axis_target = jnp.stack([target % n, target // n])
    toward = jnp.sign(centre - p)
    pump = jnp.where(v != 0, jnp.sign(v), toward)
    settle = jnp.where(jnp.abs(v) > brake_speed, -jnp.sign(v), toward)
    push = jnp.where(axis_here != axis_target, pump, settle)
    push = jnp.where(push == 0, 1.0, push)
    # ACTIONS rows: bit 0 = east (+x), bit 1 = south (−y).
    return ((push[0] > 0).astype(jnp.int32) + 2 * (push[1] < 0).astype(jnp.int32)).astype(jnp.int32)


def controller_steps(env: MultiValley, key: jax.Array, task, brake_speed, max_steps: int = 10_000) -> jax.Array:
    """Steps the controller needs for `task` from a random rest start in its floor: () int32 (max_steps if it
    never succeeds)."""
    params = EnvParams(max_steps_in_episode=max_steps)
    _, state = env.reset(key, params, task)

    def body(carry):
        st, _, n = carry
        _, st, _, term, _, _ = env.step(key, st, pumping_action(env, st, brake_speed), params)
        return st, term, n + 1

    def cond(carry):
        return ~carry[1] & (carry[2] < max_steps)

    _, _, n = jax.lax.while_loop(cond, body, (state, jnp.asarray(False), jnp.zeros((), jnp.int32)))
    return n


def estimate_optimal_steps(
    n_valleys: int = 2, n_starts: int = 200, brake_speeds: Sequence[float] = (0.0, 0.005, 0.01, 0.02, 0.03),
    seed: int = 0,
) -> dict[str, Any]:
    """Mean steps per task of the best hand-made controller (`pumping_action`, best `brake_speed` per task) over
    `n_starts` random rest starts in the start floor, as the protocol's episodes mostly start there. An upper bound
    on the optimum. Returns {"per_task": (T,), "mean": float, "brake_speed": (T,)}."""
    env = MultiValley(n_valleys)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_starts)
    f = jax.jit(jax.vmap(jax.vmap(jax.vmap(lambda k, t, b: controller_steps(env, k, t, b),
                                           in_axes=(0, None, None)), in_axes=(None, 0, None)),
                         in_axes=(None, None, 0)))
    steps = np.asarray(f(keys, jnp.arange(env.n_tasks), jnp.asarray(brake_speeds, jnp.float32)))  # (B, T, n)
    mean = steps.mean(axis=-1)  # (B, T)
    best = mean.argmin(axis=0)
    per_task = mean[best, np.arange(env.n_tasks)]
    return {"per_task": per_task, "mean": float(per_task.mean()),
            "brake_speed": np.asarray(brake_speeds)[best], "all": mean}


# ----------------------------------------------------------------------------------------------- navigation baseline
def cluster_valleys(env: MultiValley, table: SkillTable) -> np.ndarray:
    """Host side: the valley of each cluster of one lane's table (majority of its nodes; −1 for a cluster id
    without nodes): (max cluster + 1,) int32."""
    valid = np.asarray(table.node_valid)
    nodes = np.asarray(table.nodes)[valid]
    low, high = env.bounds
    node_valley = np.asarray(env.valley_index(low[:2] + nodes[:, :2] * (high[:2] - low[:2])))
    node_cluster = np.asarray(table.node_cluster)[valid]
    out = np.full(int(node_cluster.max(initial=-1)) + 1, -1, np.int32)
    for c in np.unique(node_cluster):
        out[c] = np.bincount(node_valley[node_cluster == c]).argmax()
    return out


def navigation_choice(env: MultiValley, table: SkillTable, valley_of_cluster: jax.Array, cluster: jax.Array,
                      target: jax.Array, u: jax.Array) -> jax.Array:
    """The hand-made task policy's choice in `cluster` for target valley `target`: () int32 option slot.

    Outside the target valley, an available skill whose target valley is fewest grid steps from `target` (for a
    diagonal task, either neighbour); in the target valley, any available skill; ties at random from `u` (O,)
    uniforms. EXPLORATION (slot 0) when no skill is available there (the caller then acts at random)."""
    n = env.n_valleys
    ncl = valley_of_cluster.shape[0]
    if ncl == 0:
        raise ValueError("valley_of_cluster is empty: the skill table has no clustered nodes (cluster_valleys)")
    dst = jnp.where(table.option_valid, valley_of_cluster[jnp.clip(table.option_dst, 0, ncl - 1)], -1)
    hops = jnp.abs(dst % n - target % n) + jnp.abs(dst // n - target // n)
    here = valley_of_cluster[jnp.clip(cluster, 0, ncl - 1)]
    avail = options.available_in_cluster(table, cluster).at[options.EXPLORATION].set(False)
    score = jnp.where(here == target, 0, hops) + 0.5 * u
    pick = jnp.argmin(jnp.where(avail, score, jnp.inf)).astype(jnp.int32)
    return jnp.where(jnp.any(avail), pick, jnp.int32(options.EXPLORATION))


def navigation_episode(env: MultiValley, params: EnvParams, skills_table: SkillTable, option_cmac: cmac.CMACParams,
                       option_w: jax.Array, valley_of_cluster: jax.Array, task, key: jax.Array,
                       epsilon: float = 0.01) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One episode of `task` from rest in its start floor under `navigation_choice` over frozen skills (ε-greedy on
    their values, no learning; a choice ends when its skill leaves its source cluster; random actions where no skill
    is available): (steps, solved, steps until the car first entered the target valley at any speed; the cap if
    never). A diagnostic of what the skills allow a simple task policy (docs/tasks.md), not part of Fig. 7."""
    table = skills_table
    target = jnp.asarray(env.tasks)[task, 1]
    _, st = env.reset(key, params, task)
    s = scale(env.get_obs(st), env.bounds)
    cap = params.max_steps_in_episode

    def body(c):
        st, s, opt, t, _, k, arrived = c
        arrived = jnp.where((arrived < 0) & (env.valley_index(st.position) == target), t, arrived)
        k, k_u, k_a = jax.random.split(k, 3)
        u = jax.random.uniform(k_u, (table.option_valid.shape[0] + env.n_actions + 2,))
        cl = options.nearest_cluster(table, s)
        need = (opt == options.EXPLORATION) | (cl != table.option_src[opt])
        opt = jnp.where(need, navigation_choice(env, table, valley_of_cluster, cl, target,
                                                u[: table.option_valid.shape[0]]), opt)
        a_skill = qlearning.epsilon_greedy_u(u[-(env.n_actions + 2):-1], cmac.q_values(option_cmac, option_w, s, opt),
                                             epsilon)
        a = jnp.where(opt == options.EXPLORATION, qlearning.uniform_int(u[-1], env.n_actions), a_skill)
        obs, st, _, terminated, truncated, _ = env.step(k_a, st, a, params)
        return st, scale(obs, env.bounds), opt, t + 1, terminated | truncated, k, arrived

    init = (st, s, jnp.int32(options.EXPLORATION), jnp.int32(0), jnp.asarray(False), key, jnp.int32(-1))
    _, _, _, t, _, _, arrived = jax.lax.while_loop(lambda c: ~c[4], body, init)
    solved = t < cap
    return t, solved, jnp.where(arrived < 0, jnp.where(solved, t, cap), arrived)
