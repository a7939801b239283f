"""Uniform random exploration of the 2D multi-valley, for growing transition graphs without an agent.

Used by the Figure 4 script (`--source random`) and the graph benchmark (experiments/bench/bench_graph.py); the
graph itself is docs/graph.md's IFIGE on these scaled transitions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.scaling import scale, unscale


def random_exploration(n_steps: int, seed: int, n_valleys: int = 2):
    """One continuing run of uniform random actions from rest at valley 0's centre (no resets).

    Returns (states, actions, next_states, env): states and next_states (n_steps, 4) float32 in scaled units
    ([0, 1] per dimension of the observation: x, y, vx, vy), next_states[t] == states[t + 1]; actions
    (n_steps,) int32 in [0, env.n_actions); env the `MultiValley(n_valleys)` that ran them. Deterministic in
    `seed` (one `jax.random.PRNGKey(seed)`, split into the reset's key and the actions')."""
    env = MultiValley(n_valleys)
    params = env.default_params
    key = jax.random.PRNGKey(seed)
    k_reset, k_act = jax.random.split(key)
    obs, state = env.reset(k_reset, params)
    actions = jax.random.randint(k_act, (n_steps,), 0, env.n_actions)

    def step(state, a):
        obs, state, *_ = env.step(None, state, a, params)
        return state, obs

    _, next_obs = jax.jit(lambda s, a: jax.lax.scan(step, s, a))(state, actions)
    all_obs = jnp.concatenate([obs[None], next_obs])
    scaled = np.asarray(scale(all_obs, env.bounds), dtype=np.float32)
    return scaled[:-1], np.asarray(actions, np.int32), scaled[1:], env


def node_valleys(env: MultiValley, nodes_scaled: np.ndarray) -> np.ndarray:
    """Valley index (i + n·j, as `env.valley_index`) of each node's position.

    nodes_scaled (N, 4) in scaled units (as a transition graph's nodes) -> (N,) int valley indices."""
    raw = np.asarray(unscale(nodes_scaled, env.bounds))
    return np.asarray(env.valley_index(raw[:, :2]))
