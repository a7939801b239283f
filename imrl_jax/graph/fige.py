"""Force-based Iterative Graph Estimation, FIGE: the batch method of the paper's Algorithm 1 (§3.2.1).

Decisions (docs/graph.md): INITIALIZE is greedy farthest-point selection over the start states s (the first
point drawn with `key`); α_i = α_0 (1 − i/K) decreases linearly from α_0 = 0.5 towards 0 over the K iterations;
an empty set gives a zero force: F_S[v] = 0 when no s has v as nearest node, and F_G uses the mean of whichever
of T→(v), T←(v) is non-empty (0 when both are empty) — the same rule as IFIGE. Edge weights are the empirical
transition frequencies N^a_{vv'} = #{(s, a, s') : NN_V(s) = v, NN_V(s') = v'} (lines 13-15).

Jitted JAX on whole arrays; distances are computed feature-major (see ifige.py) in blocks to bound memory.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax import ops
from imrl_jax.graph.transition_graph import TransitionGraph


@dataclasses.dataclass(frozen=True)
class FIGEConfig:
    """Batch FIGE parameters (Alg. 1; the schedule is docs/graph.md [D])."""

    n_iterations: int = 30  # K = 30 iterations [D]
    alpha0: float = 0.5  # α_0 = 0.5, decreasing linearly to 0 [D]


BLOCK = 8192  # points per nearest-node block


def _nearest(points_t, nodes_t):
    """Index (N,) of the nearest node for feature-major points (d, N) and nodes (d, C)."""
    d, n = points_t.shape
    pad = (-n) % BLOCK
    p = jnp.pad(points_t, ((0, 0), (0, pad))).reshape(d, -1, BLOCK).transpose(1, 0, 2)  # (B, d, BLOCK)

    def block(x):
        d2 = sum((x[k][:, None] - nodes_t[k][None, :]) ** 2 for k in range(d))
        return ops.argmin(d2, axis=1)

    return jax.lax.map(block, p).reshape(-1)[:n]


def _group_mean(values_t, groups, n_groups):
    """Per-group mean (d, C) and count (C,) of feature-major values (d, N) by group index (N,)."""
    count = jax.ops.segment_sum(jnp.ones(groups.shape[0]), groups, n_groups)
    total = jax.vmap(lambda x: jax.ops.segment_sum(x, groups, n_groups))(values_t)
    return total / jnp.maximum(count, 1.0), count


def fige_forces(nodes_t, states_t, next_states_t):
    """Forces F_S, F_G (d, C) of Alg. 1 lines 5-9 on nodes (d, C) from feature-major transitions (d, N)."""
    c = nodes_t.shape[1]
    nn_s = _nearest(states_t, nodes_t)
    nn_n = _nearest(next_states_t, nodes_t)
    mean_s, n_s = _group_mean(states_t, nn_s, c)
    mean_out, n_out = _group_mean(nodes_t[:, nn_n] - next_states_t + states_t, nn_s, c)
    mean_in, n_in = _group_mean(nodes_t[:, nn_s] - states_t + next_states_t, nn_n, c)
    f_s = jnp.where(n_s > 0, mean_s - nodes_t, 0.0)
    target = jnp.where(
        (n_out > 0) & (n_in > 0), 0.5 * (mean_out + mean_in), jnp.where(n_out > 0, mean_out, mean_in)
    )
    f_g = jnp.where((n_out > 0) | (n_in > 0), target - nodes_t, 0.0)
    return f_s, f_g


def farthest_point_init(states_t, n_nodes: int, key):
    """Greedy farthest-point selection of n_nodes states (d, N) -> (d, n_nodes); the first one drawn at random."""
    d, n = states_t.shape
    first = jax.random.randint(key, (), 0, n)
    chosen = jnp.zeros((n_nodes,), jnp.int32).at[0].set(first)
    min_d2 = sum((states_t[k] - states_t[k, first]) ** 2 for k in range(d))

    def body(i, carry):
        chosen, min_d2 = carry
        nxt = ops.argmax(min_d2).astype(jnp.int32)
        d2 = sum((states_t[k] - states_t[k, nxt]) ** 2 for k in range(d))
        return chosen.at[i].set(nxt), jnp.minimum(min_d2, d2)

    chosen, _ = jax.lax.fori_loop(1, n_nodes, body, (chosen, min_d2))
    return states_t[:, chosen]


@functools.partial(jax.jit, static_argnames=("n_nodes", "n_iterations"))
def fige_nodes(states, next_states, key, *, n_nodes: int, n_iterations: int, alpha0: float = FIGEConfig.alpha0):
    """Node positions (n_nodes, d) after INITIALIZE and K iterations (Alg. 1 lines 2-12); states (N, d)."""
    s_t, n_t = states.T, next_states.T
    nodes_t = farthest_point_init(s_t, n_nodes, key)

    def body(i, nodes_t):
        alpha = alpha0 * (1.0 - i / n_iterations)
        f_s, f_g = fige_forces(nodes_t, s_t, n_t)
        return nodes_t + alpha * 0.5 * (f_s + f_g)

    nodes_t = jax.lax.fori_loop(0, n_iterations, body, nodes_t)
    return nodes_t.T, _nearest(s_t, nodes_t), _nearest(n_t, nodes_t)


def fige(
    states,
    actions,
    next_states,
    n_nodes: int,
    n_iterations: int = FIGEConfig.n_iterations,
    key=None,
    n_actions: int | None = None,
    alpha0: float = FIGEConfig.alpha0,
) -> TransitionGraph:
    """Batch FIGE on transitions (N, d), (N,) int, (N, d) -> TransitionGraph with n_nodes nodes.

    Edges v -> v' = NN_V(s') for every transition with NN_V(s) = v (self-loops included); `n_actions` defaults
    to max(actions) + 1; `key` (a jax PRNG key) picks the first INITIALIZE point (default PRNGKey(0)).
    """
    states = np.asarray(states, np.float32)
    next_states = np.asarray(next_states, np.float32)
    actions = np.asarray(actions)
    if states.ndim != 2 or next_states.shape != states.shape:
        raise ValueError(f"states, next_states must both have shape (N, d), got {states.shape}, {next_states.shape}")
    if actions.shape != (states.shape[0],) or not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"actions must be integers of shape ({states.shape[0]},), got {actions.dtype}{actions.shape}")
    if not (np.all(np.isfinite(states)) and np.all(np.isfinite(next_states))):
        raise ValueError("states or next_states contain NaN or infinite values")
    if not isinstance(n_nodes, int | np.integer) or not 1 <= n_nodes <= states.shape[0]:
        raise ValueError(f"n_nodes must be an integer in [1, {states.shape[0]}] (transitions), got {n_nodes!r}")
    if not isinstance(n_iterations, int | np.integer) or n_iterations < 0:
        raise ValueError(f"n_iterations must be a non-negative integer, got {n_iterations!r}")
    if actions.size and actions.min() < 0:
        raise ValueError("actions must be non-negative")
    n_actions = int(actions.max()) + 1 if n_actions is None else int(n_actions)
    if actions.size and actions.max() >= n_actions:
        raise ValueError(f"actions must lie in [0, {n_actions}), got max {actions.max()}")
    key = jax.random.PRNGKey(0) if key is None else key
    nodes, src, dst = fige_nodes(
        states, next_states, key, n_nodes=int(n_nodes), n_iterations=int(n_iterations), alpha0=float(alpha0)
    )
    return TransitionGraph.from_edges(np.asarray(nodes), np.asarray(src), np.asarray(dst), actions, n_actions)
