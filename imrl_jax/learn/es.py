"""(μ+λ) evolution strategy for the octopus option policies (paper §4.2.2; docs/octopus.md, as MMLF does it).

One generation:
  * `ask`: λ children, each a Gaussian mutation x = parent + σ·N(0, I) of a parent drawn uniformly (no
    recombination);
  * the caller evaluates them (for a skill: the mean pseudo-return of 10 executions);
  * `tell`: plus-selection, the best μ of parents ∪ children become the parents, parents keeping their old fitness;
    then the global step size follows the 1/5 rule: σ × 1.5 if more than 1/5 of the λ children entered the parent
    set, σ × 0.666 if fewer, unchanged at exactly 1/5.

Fitness is maximised. Same shape as evosax: `init(key, x0, params) -> state`, `ask(key, state, params) -> (x, state)`,
`tell(x, fitness, state, params) -> state`; all pure and jittable, vmap them over seeds.

Decisions [D]: the μ initial parents are x0 + σ₀·N(0, I) with fitness −inf (not evaluated), so the first `tell` keeps
the best μ children; the step size is left alone while some parent is still unevaluated (with λ ≥ μ, the first
generation only: its success share says nothing about σ).
Ties in selection go to the children (`ties_to_children`, default): a child as good as a parent replaces it and
counts as a success of the 1/5 rule, so on a plateau of equal fitness (every episode of a sparse-reward task before
the first hit) σ grows and the search widens, where ties to the parents make σ collapse. Measured with the flat
octopus policy (experiments/octopus_flat_es.py, 3 seeds, 40 generations, 100-step episodes): ties to the children
reached B in 13–15 steps and C on 3 of 3 seeds, ties to the parents B in 18–21 steps and C on 1 of 3 (σ → 0);
neither reached A. The price: on a plateau σ grows without bound. Among children, and among parents, the lower
index wins.
A NaN fitness counts as −inf (never selected): jitted code cannot raise, so check fitness on the host if it may be
NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ESParams:
    sigma_init: float = 1.0  # [D] (docs/octopus.md): initial standard deviation
    sigma_up: float = 1.5  # MMLF's 1/5 rule: factor when more than 1/5 of the children were selected
    sigma_down: float = 0.666  # ... and when fewer
    success_rate: float = 0.2  # the 1/5 of the rule
    mu: int = struct.field(pytree_node=False, default=16)  # paper §4.2.2: (16+40)-ES
    lam: int = struct.field(pytree_node=False, default=40)
    ties_to_children: bool = struct.field(pytree_node=False, default=True)  # [D], module docstring

    def __post_init__(self):
        if not (isinstance(self.mu, int) and isinstance(self.lam, int) and self.mu >= 1 and self.lam >= 1):
            raise ValueError(f"mu and lam must be positive ints, got mu={self.mu!r}, lam={self.lam!r}")
        for name in ("sigma_init", "sigma_up", "sigma_down", "success_rate"):
            v = getattr(self, name)
            if isinstance(v, int | float) and not v == v:  # NaN
                raise ValueError(f"{name} is NaN")
        if isinstance(self.sigma_init, int | float) and self.sigma_init <= 0:
            raise ValueError(f"sigma_init must be > 0, got {self.sigma_init}")
        if isinstance(self.sigma_up, int | float) and isinstance(self.sigma_down, int | float) and not (
                self.sigma_up > 1.0 > self.sigma_down > 0.0):
            raise ValueError(f"need sigma_up > 1 > sigma_down > 0, got {self.sigma_up}, {self.sigma_down}")
        if isinstance(self.success_rate, int | float) and not 0.0 < self.success_rate < 1.0:
            raise ValueError(f"success_rate must lie in (0, 1), got {self.success_rate}")


DEFAULT = ESParams()  # the paper's (16+40)-ES


@struct.dataclass
class ESState:
    parents: jax.Array  # (μ, n) float32
    fitness: jax.Array  # (μ,) float32, −inf = not evaluated yet
    sigma: jax.Array  # () float32, global mutation step size
    generation: jax.Array  # () int32, number of `tell`s so far
    parent_of: jax.Array  # (λ,) int32, the parent of each child of the last `ask`

    @property
    def best(self) -> jax.Array:
        """(n,) the best parent (the first of the parents, which `tell` keeps sorted by fitness)."""
        return self.parents[0]


def init(key: jax.Array, x0: jax.Array, params: ESParams = DEFAULT) -> ESState:
    """μ initial parents around x0 (n,), not evaluated."""
    x0 = jnp.asarray(x0, jnp.float32)
    if x0.ndim != 1:
        raise ValueError(f"x0 must be a vector (n,), got shape {x0.shape}")
    noise = jax.random.normal(key, (params.mu, x0.shape[0]), jnp.float32)
    return ESState(
        parents=x0 + params.sigma_init * noise,
        fitness=jnp.full((params.mu,), -jnp.inf, jnp.float32),
        sigma=jnp.asarray(params.sigma_init, jnp.float32),
        generation=jnp.zeros((), jnp.int32),
        parent_of=jnp.zeros((params.lam,), jnp.int32),
    )


def ask(key: jax.Array, state: ESState, params: ESParams = DEFAULT) -> tuple[jax.Array, ESState]:
    """λ children (λ, n), each a Gaussian mutation of a uniformly drawn parent."""
    k_parent, k_noise = jax.random.split(key)
    mu, n = state.parents.shape
    idx = jax.random.randint(k_parent, (params.lam,), 0, mu)
    x = state.parents[idx] + state.sigma * jax.random.normal(k_noise, (params.lam, n), jnp.float32)
    return x, state.replace(parent_of=idx.astype(jnp.int32))


def tell(x: jax.Array, fitness: jax.Array, state: ESState, params: ESParams = DEFAULT) -> ESState:
    """Plus-selection of the best μ of parents ∪ children (x (λ, n), fitness (λ,)), then the 1/5 rule."""
    mu = state.parents.shape[0]
    if x.shape != (params.lam, state.parents.shape[1]) or fitness.shape != (params.lam,):
        raise ValueError(f"tell needs x of shape {(params.lam, state.parents.shape[1])} and fitness of shape "
                         f"({params.lam},), got {x.shape} and {fitness.shape}")
    f = jnp.asarray(fitness, jnp.float32)
    # −0 becomes +0: top_k orders floats totally (−0 below +0), which would break ties between them (a select,
    # since XLA simplifies f + 0.0 away).
    f = jnp.where(jnp.isnan(f), -jnp.inf, jnp.where(f == 0.0, 0.0, f))
    x = jnp.asarray(x, jnp.float32)
    # top_k orders by fitness, ties to the lower index of the pool; −inf stays last.
    if params.ties_to_children:
        pool_f, pool_x = jnp.concatenate([f, state.fitness]), jnp.concatenate([x, state.parents])
        _, keep = jax.lax.top_k(pool_f, mu)
        n_children = jnp.sum(keep < params.lam)
    else:
        pool_f, pool_x = jnp.concatenate([state.fitness, f]), jnp.concatenate([state.parents, x])
        _, keep = jax.lax.top_k(pool_f, mu)
        n_children = jnp.sum(keep >= mu)
    rate = n_children / params.lam
    factor = jnp.where(rate > params.success_rate, params.sigma_up,
                       jnp.where(rate < params.success_rate, params.sigma_down, 1.0))
    evaluated = jnp.all(jnp.isfinite(state.fitness))  # no step-size change in the first generation
    return state.replace(
        parents=pool_x[keep],
        fitness=pool_f[keep],
        sigma=jnp.where(evaluated, state.sigma * factor, state.sigma).astype(jnp.float32),
        generation=state.generation + 1,
    )
