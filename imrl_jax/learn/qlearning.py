"""One-step and SMDP Q-learning targets and masked ε-greedy choice (docs/learn.md, paper §4.1.2).

All functions are pure and jittable; masks are boolean arrays over the choices (actions or options).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax import ops
from imrl_jax.config import check_range


@struct.dataclass
class QLearningConfig:
    gamma: float = 0.99  # paper §4.1.2: discount factor
    epsilon: float = 0.01  # paper §4.1.2: all policies ε-greedy
    lr: float = 1.0  # paper §4.1.2: learning rate 1 (multi-valley CMACs)

    def __post_init__(self):
        # pytree leaves: tracers and placeholders inside jit and vmap pass unchecked (config.check_range)
        check_range("QLearningConfig", "gamma", self.gamma, lo=0.0, hi=1.0, leaf=True)
        check_range("QLearningConfig", "epsilon", self.epsilon, lo=0.0, hi=1.0, leaf=True)
        check_range("QLearningConfig", "lr", self.lr, lo=0.0, leaf=True)


def max_available(q: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """max over the available entries of q (..., n); 0 where none is available (treated like a terminal state)."""
    if mask is None:
        return jnp.max(q, axis=-1)
    best = jnp.max(jnp.where(mask, q, -jnp.inf), axis=-1)
    return jnp.where(jnp.any(mask, axis=-1), best, 0.0)


def one_step_target(reward, next_q, terminated, gamma: float, next_mask=None) -> jax.Array:
    """y = r + γ max_{a' available} Q(s', a'); y = r when `terminated`."""
    boot = max_available(next_q, next_mask)
    return jnp.asarray(reward, jnp.float32) + jnp.where(terminated, 0.0, gamma * boot)


@struct.dataclass
class SMDPReturn:
    """Discounted return of a running option, accumulated one step at a time (fits a `lax.scan` carry).

    ret = Σ_{j<k} γ^j r_{t+j+1}, discount = γ^k, steps = k, after k steps since the option started.
    """

    ret: jax.Array  # () float32
    discount: jax.Array  # () float32
    steps: jax.Array  # () int32


def smdp_start() -> SMDPReturn:
    """The accumulator of an option that has just been chosen (k = 0)."""
    return SMDPReturn(ret=jnp.zeros((), jnp.float32), discount=jnp.ones((), jnp.float32),
                      steps=jnp.zeros((), jnp.int32))


def smdp_accumulate(acc: SMDPReturn, reward, gamma: float, discount_once: bool = False) -> SMDPReturn:
    """Add the reward of one more step of the running option. discount_once (static): the raw rewards are summed
    and the bootstrap discounted once, y = Σ r + γ max Q, as the TD agents of the author's framework MMLF do;
    default the SMDP return Σ γʲ r + γᵏ max Q (Sutton et al. 1999)."""
    r = jnp.asarray(reward, jnp.float32)
    if discount_once:
        return SMDPReturn(ret=acc.ret + r, discount=jnp.full_like(acc.discount, gamma), steps=acc.steps + 1)
    return SMDPReturn(ret=acc.ret + acc.discount * r, discount=acc.discount * gamma, steps=acc.steps + 1)


def smdp_target(acc: SMDPReturn, next_q, terminated, next_mask=None) -> jax.Array:
    """y = Σ_{j<k} γ^j r_{t+j+1} + γ^k max_{o' available} Q(s_{t+k}, o'); no bootstrap when `terminated`
    (the episode ended, not merely the option)."""
    boot = max_available(next_q, next_mask)
    return acc.ret + jnp.where(terminated, 0.0, acc.discount * boot)


def smdp_target_closed(rewards, gamma: float, next_q, terminated=False, next_mask=None) -> jax.Array:
    """Closed form of the SMDP target for an option that ran k = len(rewards) steps: rewards (k,)."""
    r = jnp.asarray(rewards, jnp.float32)
    k = r.shape[0]
    ret = jnp.sum(r * gamma ** jnp.arange(k, dtype=jnp.float32))
    boot = max_available(next_q, next_mask)
    return ret + jnp.where(terminated, 0.0, gamma**k * boot)


def _uniform_among_u(u: jax.Array, mask: jax.Array) -> jax.Array:
    """Index drawn uniformly among the True entries of mask (n,) by the uniform variates u (n,); 0 if none."""
    return ops.argmax(jnp.where(mask, u, -1.0))


def greedy(key: jax.Array, q: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """argmax of q (n,) over the available entries, ties broken uniformly at random. Returns () int32;
    0 if nothing is available."""
    return greedy_u(jax.random.uniform(key, q.shape), q, mask)


def greedy_u(u: jax.Array, q: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """`greedy` with its tie-breaking variates given: u (n,) uniform in [0, 1)."""
    if mask is None:
        mask = jnp.ones(q.shape, bool)
    best = jnp.max(jnp.where(mask, q, -jnp.inf))
    return _uniform_among_u(u, mask & (q == best))


def epsilon_greedy(key: jax.Array, q: jax.Array, epsilon, mask: jax.Array | None = None) -> jax.Array:
    """With probability ε a uniformly random available choice, otherwise `greedy`. q, mask: (n,).

    Returns () int32, always an available index (0 if the mask is all False, e.g. the exploration option).
    """
    return epsilon_greedy_u(jax.random.uniform(key, (q.shape[0] + 1,)), q, epsilon, mask)


def epsilon_greedy_u(u: jax.Array, q: jax.Array, epsilon, mask: jax.Array | None = None) -> jax.Array:
    """`epsilon_greedy` from given variates u (n + 1,) uniform in [0, 1): u[0] decides whether to explore, u[1:]
    draw the random choice or break the greedy ties (only one of the two is used, so they may share).

    The hot loops draw all of a step's variates in one `jax.random.uniform` call: on CPU each call is a rolled
    threefry loop of its own, and a dozen of them per step cost about a third of the step (measured).
    """
    chex.assert_rank(q, 1)
    chex.assert_shape(u, (q.shape[0] + 1,))  # a short u (2,) would broadcast its one tie-breaker over all choices
    if mask is None:
        mask = jnp.ones(q.shape, bool)
    chex.assert_shape(mask, q.shape)
    explore = u[0] < epsilon
    rand = _uniform_among_u(u[1:], mask)
    return jnp.where(explore, rand, greedy_u(u[1:], q, mask))


def among_u(u: jax.Array, mask: jax.Array) -> jax.Array:
    """The ⌊u·n⌋-th True entry of mask (n,) (n its count) for one uniform u in [0, 1): an index drawn uniformly
    among the True entries by a single variate; 0 if there is none. Entries after the last True one do not change
    the answer, so padding a choice set with slots that are never available leaves every draw as it was."""
    c = jnp.cumsum(mask.astype(jnp.int32))
    r = jnp.minimum(jnp.floor(u * c[-1]).astype(jnp.int32), c[-1] - 1)
    return ops.argmax((mask & (c == r + 1)).astype(jnp.float32))


def epsilon_greedy_u2(u: jax.Array, q: jax.Array, epsilon, mask: jax.Array | None = None) -> jax.Array:
    """`epsilon_greedy` from two variates u (2,): u[0] < ε explores, u[1] draws the random choice or breaks the
    greedy ties (`among_u`). Unlike `epsilon_greedy_u` the draws do not depend on how many choices follow the last
    available one, so a task agent's numbers do not depend on its option capacity (docs/tasks.md, 2026-12-17)."""
    if mask is None:
        mask = jnp.ones(q.shape, bool)
    best = jnp.max(jnp.where(mask, q, -jnp.inf))
    return among_u(u[1], jnp.where(u[0] < epsilon, mask, mask & (q == best)))


def uniform_int(u: jax.Array, n: int) -> jax.Array:
    """An integer uniform on {0, ..., n−1} from a uniform variate u in [0, 1): () int32."""
    return jnp.minimum(jnp.floor(u * n).astype(jnp.int32), n - 1)
