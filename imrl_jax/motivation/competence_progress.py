"""Competence-progress motivation: the value of practising a skill is the change of its own success rate
(docs/progress.md; the paper's §5 names competence progress as future work).

For a skill o with outcomes y_1, y_2, ... of its executions (1 = it ended in its target cluster, 0 = it ended
anywhere else), newest last, and the window W:

    LP_o = | mean(newest W outcomes) − mean(the W outcomes before those) |      (LP_o = lp_ref before 2W exist)
    r_i  = −k · (1 − min(1, LP_o / lp_ref))                                     per step of an execution of o

so zero progress gives −k, the reward of the least novel state under novelty, and full progress gives 0, that of
the most novel one. LP_o is read before the step's outcome is recorded: it stays fixed during an execution, and
the windows move when the execution ends. An ending that is neither a success nor a failure (an empty slot, an
execution cut off by a discovery call) is not recorded.

The exploration option (slot 0, `options.EXPLORATION`) has no outcomes: its reward is novelty's, from a novelty
memory of its own (one option row, `novelty.init(1, ...)`), updated exactly as the novelty mechanism updates its
slot 0. Per skill: a ring buffer of its last 2W outcomes (int8) and a count of the executions recorded.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax.config import check_int, check_range
from imrl_jax.learn import options as opts
from imrl_jax.motivation import novelty


@struct.dataclass
class CompetenceProgressConfig:
    # [D] executions per window: a used skill slot ends 80-200 executions in a 150 000-step run (docs/progress.md)
    window: int = struct.field(pytree_node=False, default=10)
    lp_ref: float = 1.0  # [D] progress that earns the most novel state's reward (1: success rate 0 -> 1)
    # The exploration option's novelty (NoveltyConfig's fields and defaults, paper §3.3, §4.1.2).
    b: float = 0.1
    k: int = struct.field(pytree_node=False, default=10)
    capacity: int = struct.field(pytree_node=False, default=2500)
    n_candidates: int = struct.field(pytree_node=False, default=25)
    exact: bool = struct.field(pytree_node=False, default=False)

    def __post_init__(self):
        name = "CompetenceProgressConfig"
        check_int(name, "window", self.window, lo=1)
        check_range(name, "lp_ref", self.lp_ref, lo=0.0, hi=1.0, lo_open=True, leaf=True)  # tracers pass
        novelty.check_fields(name, self)


@struct.dataclass
class ProgressState:
    explore: novelty.NoveltyMemory  # the exploration option's novelty memory: one row, (1, d, capacity)
    outcomes: jax.Array  # (O, 2W) int8 ring buffer of execution outcomes (1 success, 0 failure); row 0 unused
    count: jax.Array  # (O,) int32 executions recorded since the slot was emptied; the next goes to count % 2W

    @property
    def window(self) -> int:
        return int(self.outcomes.shape[-1]) // 2


def init(n_options: int, window: int = 10, capacity: int = 2500, dim: int = 4) -> ProgressState:
    """Empty windows for `n_options` option slots and an empty exploration memory."""
    if n_options < 1 or window < 1:
        raise ValueError(f"n_options and window must be positive, got {n_options}, {window}")
    return ProgressState(
        explore=novelty.init(1, capacity, dim),
        outcomes=jnp.zeros((n_options, 2 * window), jnp.int8),
        count=jnp.zeros((n_options,), jnp.int32),
    )


def progress(state: ProgressState, option, lp_ref: float = 1.0) -> jax.Array:
    """LP of `option`: () float32, |mean of its newest W outcomes − mean of the W before|; lp_ref before 2W."""
    w2 = state.outcomes.shape[-1]
    w = w2 // 2
    n = state.count[option]
    age = jnp.arange(w2)  # 0 = the newest execution
    y = state.outcomes[option][(n - 1 - age) % w2].astype(jnp.float32)
    lp = jnp.abs(jnp.sum(y[:w]) - jnp.sum(y[w:])) / w
    return jnp.where(n >= w2, lp, jnp.asarray(lp_ref, jnp.float32))


def skill_reward(state: ProgressState, option, lp_ref: float = 1.0, k: int = 10) -> jax.Array:
    """−k · (1 − min(1, LP / lp_ref)): () float32 in [−k, 0]."""
    return -k * (1.0 - jnp.minimum(1.0, progress(state, option, lp_ref) / lp_ref))


def record(state: ProgressState, option, ended, outcome) -> ProgressState:
    """Push the outcome of an execution of skill `option` that `ended` () bool at this step with `outcome` ()
    (options.SUCCESS -> 1, FAILURE -> 0); anything else (running, RUNNING at an end, exploration) records nothing."""
    option = jnp.asarray(option, jnp.int32)
    w2 = state.outcomes.shape[-1]
    n = state.count[option]
    push = ended & ((outcome == opts.SUCCESS) | (outcome == opts.FAILURE)) & (option != opts.EXPLORATION)
    # where nothing is pushed the row index is out of range, and XLA drops those scatters (no copy, no write)
    row = jnp.where(push, option, state.count.shape[-1])
    y = (outcome == opts.SUCCESS).astype(jnp.int8)
    return state.replace(outcomes=state.outcomes.at[row, n % w2].set(y), count=state.count.at[row].set(n + 1))


def _record_event(state: ProgressState, option, event) -> ProgressState:
    return state if event is None else record(state, option, event.ended, event.outcome)


def reward(state: ProgressState, option, s_next: jax.Array, b: float = 0.1, k: int = 10,
           lp_ref: float = 1.0) -> jax.Array:
    """Intrinsic reward of reaching s_next (d,) under `option`: novelty's for exploration, the skill's progress
    reward otherwise; () float32 in [−k, 0]."""
    r_explore = novelty.reward(state.explore, 0, s_next, b=b, k=k)
    return jnp.where(option == opts.EXPLORATION, r_explore, skill_reward(state, option, lp_ref, k))


def insert(state: ProgressState, option, s_next: jax.Array, key: jax.Array, event=None, n_candidates: int = 25,
           exact: bool = False) -> ProgressState:
    """Store s_next in the exploration memory where `option` explores; record `event` (fields ended, outcome;
    None: no execution ended) in the windows of a skill."""
    explore = novelty.insert(state.explore, 0, s_next, key, n_candidates=n_candidates, exact=exact,
                             write=option == opts.EXPLORATION)
    return _record_event(state.replace(explore=explore), option, event)


def observe(state: ProgressState, option, s_next: jax.Array, key: jax.Array, event=None, b: float = 0.1,
            k: int = 10, lp_ref: float = 1.0, n_candidates: int = 25,
            exact: bool = False) -> tuple[jax.Array, ProgressState]:
    """`reward` then `insert`, one neighbour search in the exploration memory: (r_i, new state)."""
    is_explore = option == opts.EXPLORATION
    r_explore, explore = novelty.observe(state.explore, 0, s_next, key, b=b, k=k, n_candidates=n_candidates,
                                         exact=exact, write=is_explore)
    r = jnp.where(is_explore, r_explore, skill_reward(state, option, lp_ref, k))  # LP before this step's outcome
    return r, _record_event(state.replace(explore=explore), option, event)


def reset_option(state: ProgressState, option) -> ProgressState:
    """Empty one slot: its windows, and for the exploration slot its novelty memory."""
    option = jnp.asarray(option, jnp.int32)
    explore = novelty.reset_option(state.explore, jnp.where(option == opts.EXPLORATION, 0, 1))  # 1: dropped
    return state.replace(explore=explore, outcomes=state.outcomes.at[option].set(0),
                         count=state.count.at[option].set(0))


def memory_bytes(state: ProgressState) -> int:
    """Bytes of the state's arrays (one seed's when unbatched)."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state)))
