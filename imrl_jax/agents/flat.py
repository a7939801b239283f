"""The "No skills" baseline of Fig. 7 (paper §4.1.3; docs/tasks.md): a monolithic agent that learns one flat
policy per task by one-step Q-learning over the 4 primitive actions, one CMAC (7, 7, 5, 5) × 10 tilings per task
initialised to 0 [D], ε-greedy (ε 0.01), γ 0.99, lr 1, under the same continuing task protocol as the skill agent
(`imrl_jax.agents.protocol`). A success is terminal (target = r); a timeout bootstraps.

`FlatAgent.step` is the definition (one lane); `batch_step` is the same for a batch of lanes, running the protocol
only on steps where some lane's episode ended (bit for bit the same numbers: tested).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax.agents.protocol import (
    EpisodeRecord,
    PhaseConfig,
    check_qlearning,
    continue_protocol,
    first_task,
    protocol_uniforms,
    record_init,
)
from imrl_jax.config import check_int, check_ints, check_nested, check_range, to_dict
from imrl_jax.envs.multivalley import EnvState, MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac, qlearning, traces
from imrl_jax.learn.qlearning import QLearningConfig


@dataclasses.dataclass(frozen=True)
class FlatConfig:
    """The flat baseline; defaults are the paper's multi-valley values except where a comment says deviation (the
    table in docs/tasks.md)."""

    protocol: PhaseConfig = dataclasses.field(default_factory=PhaseConfig)  # §4.1.3: episodes, domain, protocol
    resolutions: tuple[int, ...] = (7, 7, 5, 5)  # [D] docs/tasks.md: the option policies' 7²·5² tiles (§4.1.2)
    n_tilings: int = 10  # §4.1.2: 10 tilings
    init_value: float = 0.0  # [D] docs/tasks.md: values initialised to 0
    # §4.1.2: ε 0.01, lr 1; [D, deviation] γ 0.999 where the paper states 0.99 (docs/tasks.md: under 0.99 flat
    # stays near 3 700 steps per episode on a pair of tasks whose optimum is ~200; under 0.999 it reaches ~260)
    qlearning: QLearningConfig = dataclasses.field(default_factory=lambda: QLearningConfig(gamma=0.999))
    # [D] 0 = one-step Q-learning, the paper's "Q-Learning" (§4.1.2). λ > 0: naive Q(λ) with replacing traces, as
    # MMLF's TD agents learn (imrl_jax.learn.traces; docs/tasks.md gives the evidence); pairs whose eligibility
    # (λγ)^k falls below trace_min (MMLF's default 0.1) are dropped.
    trace_lambda: float = dataclasses.field(default=0.0, metadata={"added": True})
    trace_min: float = dataclasses.field(default=0.1, metadata={"added": True})

    def __post_init__(self):
        name = "FlatConfig"
        check_nested(name, self, {"protocol": PhaseConfig, "qlearning": QLearningConfig})
        check_qlearning(self.qlearning, name)
        check_int(name, "n_tilings", self.n_tilings, lo=1)
        check_range(name, "init_value", self.init_value)
        check_range(name, "trace_lambda", self.trace_lambda, lo=0.0, hi=1.0)
        check_range(name, "trace_min", self.trace_min, lo=0.0, hi=1.0, lo_open=True)
        try:
            traces.length_for(self.trace_lambda, self.qlearning.gamma, self.trace_min)  # λγ < 1: it must decay
        except ValueError as e:
            raise ValueError(f"{name}: {e}") from None
        check_ints(name, "resolutions", self.resolutions, lo=1, length=MultiValley.obs_dim)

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
        self.env = MultiValley(config.protocol.n_valleys)
        self.params = config.protocol.env
        self.bounds = self.env.bounds

    def init(self, key: jax.Array) -> FlatState:
        c = self.config
        k_cmac, k_env, k_run = jax.random.split(key, 3)
        # Action-last layout: a lookup of Q(s, ·) gathers one row of all actions per tiling (cmac docstring).
        w_cmac = cmac.make(k_cmac, c.resolutions, c.n_tilings, n_codings=self.env.n_tasks, action_last=True)
        obs, env_state = first_task(self.env, k_env, self.params, c.protocol.allowed_tasks())
        trace = None
        if c.trace_lambda > 0:
            trace = traces.empty(traces.length_for(c.trace_lambda, c.qlearning.gamma, c.trace_min), c.n_tilings)
        return FlatState(
            env_state=env_state, s=scale(obs, self.bounds), w_cmac=w_cmac,
            w=cmac.init_weights(w_cmac, self.env.n_actions, c.init_value), key=k_run,
            record=record_init(c.protocol.n_episodes), trace=trace,
        )

    @property
    def n_uniforms(self) -> int:
        """Uniform variates one step uses: the ε-greedy draw and the protocol's."""
        return self.env.n_actions + 1 + protocol_uniforms(self.env)

    @property
    def n_head(self) -> int:
        """The leading variates every step uses (the action's); the protocol's follow (`SkillAgent.n_head`)."""
        return self.env.n_actions + 1

    @property
    def chunk_steps(self) -> int:
        return self.config.protocol.chunk_steps

    def step(self, st: FlatState, u: jax.Array | None = None) -> FlatState:
        """One step of one lane, the definition. u: the step's (n_uniforms,) variates; None draws them from st.key
        (advancing it)."""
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
        terminal = terminated | (truncated & c.protocol.timeout_terminal)
        y = qlearning.one_step_target(reward, cmac.q_values(st.w_cmac, st.w, s_next, task), terminal, q.gamma)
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
                                                     c.protocol.allowed_tasks(), u[self.env.n_actions + 1 :],
                                                     c.protocol.timeout_reset, self.params)
        if c.protocol.timeout_reset:
            s_next = jnp.where(truncated & ~terminated, scale(self.env.get_obs(env_state), self.bounds), s_next)
        trace = st.trace
        if trace is not None:
            # MMLF clears the traces when an episode starts; here the next task also has another coding.
            trace = jax.tree.map(lambda a, b: jnp.where(ended, a, b), traces.clear(trace), trace)
        return st.replace(env_state=env_state, s=s_next, record=record, trace=trace)

    def batch_step(self, st: FlatState, consts, u) -> FlatState:
        """`step` for a batch of lanes (leading axis); the protocol runs only on steps where some lane's episode
        ended (the same numbers as stepping each lane, bit for bit: tested). consts: unused (the skill agent's
        skills); u: the step's variates as `SkillAgent.batch_step` takes them."""
        learn, end = jax.vmap(self._learn), jax.vmap(self._end)
        st, env_state, s_next, terminated, truncated = learn(st, u.cols(0, self.n_head))
        return jax.lax.cond(jnp.any(terminated | truncated),
                            lambda: end(st, env_state, s_next, terminated, truncated, u.cols(0, u.n)),
                            lambda: st.replace(env_state=env_state, s=s_next))
