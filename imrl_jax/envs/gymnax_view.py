"""gymnax views of both domains: `step_env`, `reset_env`, `get_obs`, `is_terminal`, `action_space(params)`,
`observation_space(params)`, with the auto-reset of the gymnax base class's `step` (docs/baselines.md).

    from imrl_jax.envs.gymnax_view import MultiValleyGymnax, OctopusGymnax
    env = MultiValleyGymnax()                  # a task drawn per episode, obs = scaled state (4) ++ one-hot task (12)
    params = env.default_params                # the domain's own EnvParams (max_steps_in_episode: the 10⁴ cap)
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)   # auto-reset

The base class is gymnax 1.1's `gymnax.environments.environment.Environment` (and its `spaces.Discrete` / `Box`)
where gymnax is importable; elsewhere `ContractEnvironment`, `Discrete` and `Box` below, copies of that contract
(gymnax 1.1 pins gymnasium < 1.4 and this project runs gymnasium 1.4, so it is not a dependency). Either way
`step` is the contract's: `step_env` on the step key, the time limit from `is_truncated`, `reset_env` on the
reset key, the reset observation and state selected where `terminated | truncated`, `info["final_observation"]` the
observation before that selection. The states and params are the domains' own flax dataclasses (both carry `time`
and `max_steps_in_episode`, what the contract reads).

These views are episodic, as every gymnax environment is: a finished episode starts afresh from `reset_env`. The
paper's continuing task protocol (the car stays after a success) is `imrl_jax.agents.ppo.ProtocolLanes`.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.envs import multivalley as mv
from imrl_jax.envs import octopus as oc
from imrl_jax.envs.scaling import scale


class ContractEnvironment:
    """gymnax 1.1's `Environment` contract where gymnax is not installed (its `step`, `reset`, `observe`,
    `is_truncated`, `is_terminal`, `discount` as the release writes them)."""

    @property
    def default_params(self):
        raise NotImplementedError

    @partial(jax.jit, static_argnames=("self",))
    def step(self, key: jax.Array, state, action, params=None):
        """One step; where the episode ended (terminated or truncated) the observation and state returned are
        those of a fresh `reset_env`, and `info["final_observation"]` is the last observation of the episode."""
        if params is None:
            params = self.default_params
        key_step, key_reset = jax.random.split(key)
        obs_st, state_st, reward, terminated, info = self.step_env(key_step, state, action, params)
        truncated = self.is_truncated(state_st, params)
        done = jnp.logical_or(terminated, truncated)
        obs_re, state_re = self.reset_env(key_reset, params)
        state = jax.tree.map(lambda x, y: jax.lax.select(done, x, y), state_re, state_st)
        obs = jax.tree.map(lambda x, y: jax.lax.select(done, x, y), obs_re, obs_st)
        info = {**info, "terminated": terminated, "truncated": truncated, "final_observation": obs_st}
        return obs, state, reward, terminated, truncated, info

    @partial(jax.jit, static_argnames=("self",))
    def reset(self, key: jax.Array, params=None):
        if params is None:
            params = self.default_params
        return self.reset_env(key, params)

    def step_env(self, key, state, action, params):
        raise NotImplementedError

    def reset_env(self, key, params):
        raise NotImplementedError

    def observe(self, key, state, action, params):
        del action
        return self.get_obs(state, params=params, key=key)

    def get_obs(self, state, params=None, key=None):
        raise NotImplementedError

    def is_truncated(self, state, params) -> jax.Array:
        return state.time >= params.max_steps_in_episode

    def is_terminal(self, state, params) -> jax.Array:
        return self.is_terminated(state, params)

    def is_terminated(self, state, params) -> jax.Array:
        raise NotImplementedError

    def discount(self, state, params) -> jax.Array:
        return jax.lax.select(self.is_terminated(state, params), 0.0, 1.0)

    @property
    def name(self) -> str:
        return type(self).__name__


class Discrete:
    """gymnax 1.1's `spaces.Discrete`: the integers 0..n−1, shape (), int32."""

    def __init__(self, num_categories: int, dtype: Any = jnp.int32):
        self.n, self.shape, self.dtype = int(num_categories), (), jnp.dtype(dtype)

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, self.shape, 0, self.n, dtype=self.dtype)

    def contains(self, x) -> jax.Array:
        x = jnp.asarray(x, self.dtype)
        return (x >= 0) & (x < self.n)


class Box:
    """gymnax 1.1's `spaces.Box`: arrays of `shape` between `low` and `high`."""

    def __init__(self, low, high, shape: tuple[int, ...], dtype: Any = jnp.float32):
        self.low, self.high, self.shape, self.dtype = low, high, shape, dtype

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, self.shape, minval=self.low, maxval=self.high).astype(self.dtype)

    def contains(self, x) -> jax.Array:
        return jnp.all(x >= self.low) & jnp.all(x <= self.high)


try:  # the release itself where it is installed, so gymnax's wrappers (isinstance checks on its spaces) accept these
    from gymnax.environments import spaces as _spaces
    from gymnax.environments.environment import Environment as _Base

    Environment, Discrete, Box = _Base, _spaces.Discrete, _spaces.Box  # noqa: F811
    HAVE_GYMNAX = True
except ImportError:  # pragma: no cover - depends on the environment
    Environment = ContractEnvironment
    HAVE_GYMNAX = False


def _check_flag(owner: str, name: str, value) -> None:
    if not isinstance(value, bool):
        raise TypeError(f"{owner}: {name} must be True or False, got {value!r}")


class MultiValleyGymnax(Environment):
    """The multi-valley as a gymnax environment.

    task: None = a task drawn uniformly among the n_tasks at every reset, the observation the state followed by the
    task's one-hot vector (4 + n_tasks); k = task k at every reset (observation 4-D); -1 = the developmental
    period (at rest at valley 0's centre, reward 0, never ends). scaled: the state in the agent's [0, 1] units
    (`envs.scaling`, docs/multivalley.md) or raw `[x, y, vx, vy]`. Episodes end at a success (terminated) or after
    `params.max_steps_in_episode` steps in task mode (truncated; both flags may be True at once, as gymnax allows,
    where the native step says truncated only without a success). Actions: `Discrete(4)` (NW, NE, SW, SE)."""

    def __init__(self, n_valleys: int = 2, task: int | None = None, scaled: bool = True):
        self.env = mv.MultiValley(n_valleys)
        if task is not None:
            if isinstance(task, bool) or not isinstance(task, int | np.integer):
                raise TypeError(f"MultiValleyGymnax: task must be None (drawn per episode), -1 (developmental) or "
                                f"an int in [0, {self.env.n_tasks}), got {task!r}")
            self.env.check_task(int(task))
            task = int(task)
        elif self.env.n_tasks == 0:
            raise ValueError("MultiValleyGymnax: task=None draws a task per episode, but n_valleys=1 has no tasks")
        _check_flag("MultiValleyGymnax", "scaled", scaled)
        self.task, self.scaled = task, scaled
        self._low, self._high = (np.asarray(b, np.float32) for b in self.env.bounds)

    @property
    def default_params(self) -> mv.EnvParams:
        return mv.EnvParams()

    @property
    def name(self) -> str:
        return "MultiValley-v0"

    @property
    def num_actions(self) -> int:
        return self.env.n_actions

    @property
    def obs_dim(self) -> int:
        return self.env.obs_dim + (self.env.n_tasks if self.task is None else 0)

    def get_obs(self, state: mv.EnvState, params=None, key=None) -> jax.Array:
        """(obs_dim,) float32: the (scaled) state, then the one-hot task where tasks are drawn."""
        x = self.env.get_obs(state)
        if self.scaled:
            x = scale(x, (self._low, self._high)).astype(jnp.float32)
        if self.task is None:
            x = jnp.concatenate([x, jax.nn.one_hot(state.task, self.env.n_tasks, dtype=jnp.float32)])
        return x

    def reset_env(self, key: jax.Array, params: mv.EnvParams):
        k_task, k_pos = jax.random.split(key)
        task = (jax.random.randint(k_task, (), 0, self.env.n_tasks, jnp.int32) if self.task is None
                else jnp.int32(self.task))
        _, state = self.env.reset(k_pos, params, task)
        return self.get_obs(state), state

    def step_env(self, key: jax.Array, state: mv.EnvState, action, params: mv.EnvParams):
        _, state, reward, terminated, _, info = self.env.step(key, state, action, params)
        return self.get_obs(state), state, reward, terminated, info

    def is_terminated(self, state: mv.EnvState, params: mv.EnvParams) -> jax.Array:
        """In the target floor with ‖v‖₂ ≤ goal_speed (task mode only)."""
        target = jnp.asarray(self.env._task_table)[jnp.maximum(state.task, 0), 1]
        slow = jnp.sqrt(jnp.sum(state.velocity**2, axis=-1)) <= params.goal_speed
        return (state.task >= 0) & self.env.in_floor(state.position, target, params) & slow

    def is_terminal(self, state, params) -> jax.Array:
        return self.is_terminated(state, params)

    def is_truncated(self, state: mv.EnvState, params: mv.EnvParams) -> jax.Array:
        """The 10⁴-step cap, in task mode only (the developmental period never ends)."""
        return (state.task >= 0) & (state.time >= params.max_steps_in_episode)

    def action_space(self, params=None):
        return Discrete(self.env.n_actions)

    def observation_space(self, params=None):
        if self.scaled:  # the scaled state lies in [0, 1] where the car is inside the declared bounds
            low, high = np.zeros(4, np.float32), np.ones(4, np.float32)
        else:
            low, high = self._low, self._high
        if self.task is None:
            low, high = np.concatenate([low, np.zeros(self.env.n_tasks, np.float32)]), np.concatenate(
                [high, np.ones(self.env.n_tasks, np.float32)])
        return Box(jnp.asarray(low), jnp.asarray(high), (self.obs_dim,), jnp.float32)


class OctopusGymnax(Environment):
    """The octopus arm as a gymnax environment: target None = the developmental period (reward 0, never ends), a
    name of `octopus.TARGETS` or an (x, y) point = the reaching task (−0.01 per step, +100 and terminated at a hit,
    truncated after `params.max_steps_in_episode` = 1 000 steps). Actions: `Box(action_low, action_high,
    (action_dim,))`; observations the (2 + 8N,) vector, scaled by the measured bounds (`scaled`) or raw (then
    unbounded)."""

    def __init__(self, n_compartments: int = 12, action_dim: int = 3, target=None, scaled: bool = True):
        self.env = oc.OctopusArm(n_compartments=n_compartments, action_dim=action_dim)
        _check_flag("OctopusGymnax", "scaled", scaled)
        self._params = self.env.developmental_params() if target is None else self.env.task_params(target)
        self.scaled = scaled
        self._low, self._high = (np.asarray(b, np.float32) for b in self.env.bounds)

    @property
    def default_params(self) -> oc.EnvParams:
        return self._params

    @property
    def name(self) -> str:
        return "OctopusArm-v0"

    @property
    def num_actions(self) -> int:
        return self.env.action_dim

    def get_obs(self, state: oc.EnvState, params=None, key=None) -> jax.Array:
        x = self.env.get_obs(state)
        return scale(x, (self._low, self._high)).astype(x.dtype) if self.scaled else x

    def reset_env(self, key: jax.Array, params: oc.EnvParams):
        _, state = self.env.reset(key, params)
        return self.get_obs(state), state

    def step_env(self, key: jax.Array, state: oc.EnvState, action, params: oc.EnvParams):
        _, state, reward, terminated, _, info = self.env.step(key, state, action, params)
        return self.get_obs(state), state, reward, terminated, info

    def is_terminated(self, state: oc.EnvState, params: oc.EnvParams) -> jax.Array:
        return jnp.asarray(params.has_target) & self.env.target_inside(state, params.target)

    def is_terminal(self, state, params) -> jax.Array:
        return self.is_terminated(state, params)

    def is_truncated(self, state: oc.EnvState, params: oc.EnvParams) -> jax.Array:
        """After max_steps_in_episode in task mode; the developmental period never ends."""
        return jnp.asarray(params.has_target) & (state.time >= params.max_steps_in_episode)

    def action_space(self, params=None):
        return Box(jnp.asarray(self.env.action_low), jnp.asarray(self.env.action_high), (self.env.action_dim,),
                   jnp.float32)

    def observation_space(self, params=None):
        # The measured bounds hold the rollouts they came from, not every reachable state: the box is the
        # scaling's reference, [0, 1] scaled, not a guarantee (docs/octopus.md).
        if self.scaled:
            return Box(jnp.zeros(self.env.obs_dim), jnp.ones(self.env.obs_dim), (self.env.obs_dim,), jnp.float32)
        return Box(-jnp.inf, jnp.inf, (self.env.obs_dim,), jnp.float32)
