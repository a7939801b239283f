"""The "No skills" baseline of Fig. 7 (paper §4.1.3; spec ALGORITHMS.md §5): a monolithic agent that learns one
flat policy per task by one-step Q-learning over the 4 primitive actions, one CMAC (7, 7, 5, 5) × 10 tilings per
task initialised to 0 [D], ε-greedy (ε 0.01), γ 0.99, lr 1, under the same continuing task protocol as the skill
agent (`imrl_jax.agents.tasks.continue_protocol`). A success is terminal (target = r); a timeout bootstraps.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax.agents.tasks import (
    EpisodeRecord,
    TaskResults,
    _check_common,
    allowed_tasks,
    continue_protocol,
    first_task,
    protocol_uniforms,
    record_init,
    records_to_arrays,
    run_lanes,
    run_signature,
    scan_in_blocks,
    step_cap,
    variate_block,
)
from imrl_jax.config import to_dict
from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac, qlearning, traces
from imrl_jax.learn.qlearning import QLearningConfig


@dataclasses.dataclass(frozen=True)
class FlatConfig:
    """The flat baseline; defaults are the paper's multi-valley values."""

    n_episodes: int = 5_000  # §4.1.3 / Fig. 7: 5 000 episodes
    n_valleys: int = 2  # §4.1.1: 2 × 2 valleys, 12 tasks
    env: EnvParams = dataclasses.field(default_factory=EnvParams)  # §4.1.1 dynamics, §4.1.3 goal and 10⁴-step cap
    resolutions: tuple[int, ...] = (7, 7, 5, 5)  # ALGORITHMS.md §5 [D]: the option policies' 7²·5² tiles (§4.1.2)
    n_tilings: int = 10  # §4.1.2: 10 tilings
    init_value: float = 0.0  # ALGORITHMS.md §5 [D]: values initialised to 0
    qlearning: QLearningConfig = dataclasses.field(default_factory=QLearningConfig)  # §4.1.2: γ 0.99, ε 0.01, lr 1
    chunk_steps: int = 20_000  # steps per jitted call
    max_total_steps: int = 0  # safety cap on steps per lane; 0 = n_episodes × max_episode_steps
    task_subset: tuple[int, ...] = ()  # task indices in play; () = all 12 (§4.1.3); a subset is for tests
    # as TaskConfig.timeout_reset: False = after a timeout the car stays (ALGORITHMS.md §1 [D]); True = any task,
    # the car reset to rest in its start floor
    timeout_reset: bool = dataclasses.field(default=False, metadata={"added": True})
    # [D] 0 = one-step Q-learning, the paper's "Q-Learning" (§4.1.2). λ > 0: naive Q(λ) with replacing traces, as
    # MMLF's TD agents learn (imrl_jax.learn.traces; docs/tasks.md gives the evidence); pairs whose eligibility
    # (λγ)^k falls below trace_min (MMLF's default 0.1) are dropped.
    trace_lambda: float = dataclasses.field(default=0.0, metadata={"added": True})
    trace_min: float = dataclasses.field(default=0.1, metadata={"added": True})

    def __post_init__(self):
        _check_common(self, "FlatConfig")
        traces.length_for(self.trace_lambda, self.qlearning.gamma, self.trace_min)  # raises on bad values
        if len(self.resolutions) != MultiValley.obs_dim or any(int(n) != n or n < 1 for n in self.resolutions):
            raise ValueError(f"FlatConfig.resolutions must be {MultiValley.obs_dim} positive integers, "
                             f"got {self.resolutions!r}")

    @property
    def max_episode_steps(self) -> int:
        return int(self.env.max_steps_in_episode)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


@struct.dataclass
class FlatState:
    env_state: EnvState
    s: jax.Array  # (d,) scaled state
    w_cmac: cmac.CMACParams  # one coding per task, action_last
    w: jax.Array  # (n_tasks, tilings, tiles, n_actions)
    key: jax.Array
    record: EpisodeRecord
    trace: traces.Trace | None = None  # only with trace_lambda > 0


class FlatAgent:
    """Device side of the flat agent; all methods are pure."""

    def __init__(self, config: FlatConfig):
        self.config = config
        self.env = MultiValley(config.n_valleys)
        self.params = config.env
        self.bounds = self.env.bounds
        self._chunk = jax.jit(self._scan_chunk)
        self._chunk_donated = jax.jit(self._scan_chunk, donate_argnums=0)  # as tasks.TaskAgent

    def init(self, key: jax.Array) -> FlatState:
        c = self.config
        k_cmac, k_env, k_run = jax.random.split(key, 3)
        # Action-last layout: a lookup of Q(s, ·) gathers one row of all actions per tiling (cmac docstring).
        w_cmac = cmac.make(k_cmac, c.resolutions, c.n_tilings, n_codings=self.env.n_tasks, action_last=True)
        obs, env_state = first_task(self.env, k_env, self.params, allowed_tasks(c))
        trace = None
        if c.trace_lambda > 0:
            trace = traces.empty(traces.length_for(c.trace_lambda, c.qlearning.gamma, c.trace_min), c.n_tilings)
        return FlatState(
            env_state=env_state, s=scale(obs, self.bounds), w_cmac=w_cmac,
            w=cmac.init_weights(w_cmac, self.env.n_actions, c.init_value), key=k_run,
            record=record_init(c.n_episodes), trace=trace,
        )

    @property
    def n_uniforms(self) -> int:
        """Uniform variates one step uses: the ε-greedy draw and the protocol's."""
        return self.env.n_actions + 1 + protocol_uniforms(self.env)

    def agent_step(self, st: FlatState, u: jax.Array | None = None) -> FlatState:
        """One step of one lane. u: the step's (n_uniforms,) variates; None draws them from st.key (advancing it)."""
        if u is None:
            k_next, k_u = jax.random.split(st.key)
            u = jax.random.uniform(k_u, (self.n_uniforms,))
            st = st.replace(key=k_next)
        return self._end(*self._learn(st, u), u)

    def _learn(self, st: FlatState, u: jax.Array):
        """ε-greedy action, the domain's step, the Q-learning update: (state with the new values and trace,
        stepped env state, s', terminated, truncated)."""
        c = self.config
        q = c.qlearning
        n_a = self.env.n_actions + 1
        task = st.env_state.task
        q_s = cmac.q_values(st.w_cmac, st.w, st.s, task)
        action = qlearning.epsilon_greedy_u(u[:n_a], q_s, q.epsilon)
        obs, env_state, reward, terminated, truncated, _ = self.env.step(st.key, st.env_state, action, self.params)
        s_next = scale(obs, self.bounds)
        y = qlearning.one_step_target(reward, cmac.q_values(st.w_cmac, st.w, s_next, task), terminated, q.gamma)
        trace = st.trace
        if trace is None:
            w = cmac.update(st.w_cmac, st.w, st.s, action, y, q.lr, task, q=q_s[action])
        else:
            trace = traces.visit(trace, st.w_cmac, st.s, action, task, c.trace_lambda * q.gamma, c.trace_min)
            w = traces.update(st.w_cmac, st.w, trace, y - q_s[action], q.lr)
        return st.replace(w=w, trace=trace), env_state, s_next, terminated, truncated

    def _end(self, st: FlatState, env_state, s_next, terminated, truncated, u: jax.Array) -> FlatState:
        """The task protocol after the step (a no-op unless the episode ended) and the next state."""
        c = self.config
        env_state, record, ended = continue_protocol(self.env, None, env_state, terminated, truncated, st.record,
                                                     allowed_tasks(c), u[self.env.n_actions + 1 :],
                                                     c.timeout_reset, self.params)
        if c.timeout_reset:
            s_next = jnp.where(truncated & ~terminated, scale(self.env.get_obs(env_state), self.bounds), s_next)
        trace = st.trace
        if trace is not None:
            # MMLF clears the traces when an episode starts; here the next task also has another coding.
            trace = jax.tree.map(lambda a, b: jnp.where(ended, a, b), traces.clear(trace), trace)
        return st.replace(env_state=env_state, s=s_next, record=record, trace=trace)

    def _scan_chunk(self, st: FlatState, _unused) -> FlatState:
        """A chunk of steps of a batch of lanes (leading axis); the protocol runs only on steps where some lane's
        episode ended (the same numbers as stepping each lane, bit for bit: tested). The variates:
        `tasks.scan_in_blocks`."""
        learn, end = jax.vmap(self._learn), jax.vmap(self._end)

        n_head = self.env.n_actions + 1  # the action's; the protocol's where it runs

        def body(st, u):
            st, env_state, s_next, terminated, truncated = learn(st, u.cols(0, n_head))
            st = jax.lax.cond(jnp.any(terminated | truncated),
                              lambda: end(st, env_state, s_next, terminated, truncated, u.cols(0, u.n)),
                              lambda: st.replace(env_state=env_state, s=s_next))
            return st, None

        return scan_in_blocks(body, st, self.config.chunk_steps, self.n_uniforms, n_head)

    def run_chunk(self, st: FlatState, consts=None, donate: bool = False) -> FlatState:
        """`chunk_steps` steps of a batch of lanes (jitted); `donate` consumes `st` (`tasks.TaskAgent.run_chunk`)."""
        return (self._chunk_donated if donate else self._chunk)(st, consts)


def run_flat(config: FlatConfig, seeds: Sequence[int] = (0,), progress: bool = True,
             checkpoint: str | Path | None = None, checkpoint_every_s: float = 300.0) -> TaskResults:
    """The flat baseline for every seed (vmapped). Returns TaskResults with steps_per_episode
    (n_seeds, n_episodes). checkpoint: as in `tasks.run_tasks_batch` (an interrupted call continues)."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must not be empty")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {seeds}")
    agent = FlatAgent(config)
    carry = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in seeds]))
    signature = run_signature(config, layout="action_last", variates=variate_block(config.chunk_steps), seeds=seeds)
    carry, steps, timings = run_lanes(functools.partial(agent.run_chunk, donate=True), carry, None, config.n_episodes,
                                      config.chunk_steps, step_cap(config), progress, "flat", checkpoint, signature,
                                      checkpoint_every_s)
    lengths, tasks, solved = records_to_arrays(carry.record)
    return TaskResults(config=config, seeds=seeds, steps_per_episode=lengths, tasks=tasks, solved=solved,
                       total_steps=steps, timings=timings, label="flat")
