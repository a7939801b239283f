"""Linear function forms of the octopus learners (paper §4.2.2; docs/octopus.md).

* Option policy: a_j = tanh(Σ_k w_jk s_k + b_j), one row of weights and a bias per action dimension; its parameters
  as one flat vector are what the (μ+λ)-ES (`imrl_jax.learn.es`) evolves.
* Top level: Q(s, o) = Σ_k w_ok s_k + b_o, one row per option, learned by Q-learning (lr 0.1, γ 0.99, ε 0.01 in
  the paper; the targets come from `imrl_jax.learn.qlearning`).

States are the agent's scaled states (docs/multivalley.md); the bias is the last column of every weight matrix.
The Q step is `optax.sgd` on the TD loss ½ (y − Q(s, o))² (`q_loss`), so a caller may swap in another optax
transformation (`q_step` takes one).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import optax


def n_policy_params(state_dim: int, action_dim: int) -> int:
    """Length of the flat parameter vector of a policy: action_dim × (state_dim + 1)."""
    return action_dim * (state_dim + 1)


def policy(theta: jax.Array, state: jax.Array) -> jax.Array:
    """Action (action_dim,) in (−1, 1) of the tanh-linear policy with flat parameters theta
    (action_dim × (state_dim + 1),), row-major: row j = (w_j1 … w_jd, b_j)."""
    chex.assert_rank([theta, state], 1)  # a batch of thetas would reshape into extra action rows: vmap instead
    d = state.shape[-1]
    if theta.shape[-1] % (d + 1):
        raise ValueError(f"theta has {theta.shape[-1]} entries, not a multiple of state_dim + 1 = {d + 1}")
    w = theta.reshape(-1, d + 1)
    return jnp.tanh(w[:, :d] @ state + w[:, d])


def init_q(n_options: int, state_dim: int, init_value: float = 0.0) -> jax.Array:
    """Weights (n_options, state_dim + 1) with Q(s, o) = init_value everywhere (all in the bias)."""
    return jnp.zeros((n_options, state_dim + 1), jnp.float32).at[:, -1].set(init_value)


def _check(w: jax.Array, state: jax.Array) -> None:
    """Trace-time shapes: w (n_options, d + 1), state (d,) (a batched state would broadcast silently)."""
    chex.assert_rank(w, 2)
    chex.assert_shape(state, (w.shape[1] - 1,))


def q_values(w: jax.Array, state: jax.Array) -> jax.Array:
    """Q(s, ·): (n_options,) for weights (n_options, state_dim + 1)."""
    _check(w, state)
    return w[:, :-1] @ state + w[:, -1]


def q_loss(w: jax.Array, state: jax.Array, option, target) -> jax.Array:
    """The TD loss ½ (y − Q(s, o))² of row `option`, the target y held fixed (no gradient flows into it)."""
    _check(w, state)
    chex.assert_rank([option, target], 0)
    x = jnp.concatenate([state, jnp.ones((1,), state.dtype)])
    return 0.5 * (jax.lax.stop_gradient(target) - w[option] @ x) ** 2


def q_step(optimizer: optax.GradientTransformation, opt_state: optax.OptState, w: jax.Array, state: jax.Array,
           option, target) -> tuple[jax.Array, optax.OptState]:
    """One step of `optimizer` on `q_loss`: (new weights, new optimizer state)."""
    grads = jax.grad(q_loss)(w, state, option, target)
    updates, opt_state = optimizer.update(grads, opt_state, w)
    return optax.apply_updates(w, updates), opt_state


def q_update(w: jax.Array, state: jax.Array, option, target, lr) -> jax.Array:
    """One SGD step of `q_loss` on row `option`: w_o += lr · (y − Q(s, o)) · (s, 1), the other rows unchanged.

    Not bit-identical to the closed form `w.at[option].add(lr * (y − Q) * x)` it replaced: optax multiplies the
    gradient −(y − Q)·x by −lr, i.e. rounds (y − Q)·x before the product with lr instead of lr·(y − Q) first, so a
    step can differ in its last bits (≤ 2 ulps of the step, measured; tests/test_linear.py checks it against the
    closed form). Nothing reproduced uses this step yet (the octopus top level is not in any figure).
    """
    optimizer = optax.sgd(lr)
    return q_step(optimizer, optimizer.init(w), w, state, option, target)[0]


def q_update_normalized(w: jax.Array, state: jax.Array, option, target, lr, eps: float = 0.0) -> jax.Array:
    """Normalised LMS (NLMS) step on row `option`: w_o += lr · (y − Q(s, o)) · x / (eps + ‖x‖²), x = (s, 1).

    The step moves Q(s, o) by exactly lr · (y − Q(s, o)) (eps = 0), whatever the size of the state. The plain step
    (`q_update`) diverges once lr · ‖x‖² > 2: on the octopus's 99 scaled inputs ‖x‖² is about 24–28, so the paper's
    lr 0.1 gives 2.4–2.8 (docs/octopus.md). ‖x‖² ≥ 1 through the bias, so eps = 0 is safe."""
    _check(w, state)
    chex.assert_rank([option, target], 0)
    x = jnp.concatenate([state, jnp.ones((1,), state.dtype)])
    delta = target - w[option] @ x
    return w.at[option].add(lr * delta / (eps + x @ x) * x)
