"""Linear function forms of the octopus learners (paper §4.2.2; spec ALGORITHMS.md §6).

* Option policy: a_j = tanh(Σ_k w_jk s_k + b_j), one row of weights and a bias per action dimension; its parameters
  as one flat vector are what the (μ+λ)-ES (`imrl_jax.learn.es`) evolves.
* Top level: Q(s, o) = Σ_k w_ok s_k + b_o, one row per option, learned by Q-learning (lr 0.1, γ 0.99, ε 0.01 in
  the paper; the targets come from `imrl_jax.learn.qlearning`).

States are the agent's scaled states (ALGORITHMS.md §0); the bias is the last column of every weight matrix.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def n_policy_params(state_dim: int, action_dim: int) -> int:
    """Length of the flat parameter vector of a policy: action_dim × (state_dim + 1)."""
    return action_dim * (state_dim + 1)


def policy(theta: jax.Array, state: jax.Array) -> jax.Array:
    """Action (action_dim,) in (−1, 1) of the tanh-linear policy with flat parameters theta
    (action_dim × (state_dim + 1),), row-major: row j = (w_j1 … w_jd, b_j)."""
    d = state.shape[-1]
    if theta.shape[-1] % (d + 1):
        raise ValueError(f"theta has {theta.shape[-1]} entries, not a multiple of state_dim + 1 = {d + 1}")
    w = theta.reshape(-1, d + 1)
    return jnp.tanh(w[:, :d] @ state + w[:, d])


def init_q(n_options: int, state_dim: int, init_value: float = 0.0) -> jax.Array:
    """Weights (n_options, state_dim + 1) with Q(s, o) = init_value everywhere (all in the bias)."""
    return jnp.zeros((n_options, state_dim + 1), jnp.float32).at[:, -1].set(init_value)


def q_values(w: jax.Array, state: jax.Array) -> jax.Array:
    """Q(s, ·): (n_options,) for weights (n_options, state_dim + 1)."""
    return w[:, :-1] @ state + w[:, -1]


def q_update(w: jax.Array, state: jax.Array, option, target, lr) -> jax.Array:
    """One gradient step of ½ (y − Q(s, o))² on row `option`: w_o += lr · (y − Q(s, o)) · (s, 1)."""
    x = jnp.concatenate([state, jnp.ones((1,), state.dtype)])
    err = target - w[option] @ x
    return w.at[option].add(lr * err * x)
