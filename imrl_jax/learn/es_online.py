"""The (16+40)-ES run online, one option execution at a time (paper §4.2.2; docs/octopus.md).

A skill's policy is evaluated by executing it: every execution of the option is one evaluation of the current
child (its pseudo-return over at most 10 steps). After `n_evals` (10) executions the next child takes over; after
all λ (40) children, their mean returns are the fitness of an `es.tell`, and an `es.ask` draws the next λ children.
So a generation costs λ · n_evals = 400 executions.

    st = init(key, x0, params)            # asks the first children
    theta = current(st)                   # (n,) the weights the option executes now
    st = record(st, pseudo_return)        # one execution done; may complete the generation
    st = advance_where(st, params)        # tell + ask where a generation is complete (`due`), else unchanged
    st = step(st, ret, params)            # record then advance under a lax.cond (one option alone)

Split in two so that a batch of many options and seeds can `record` every step (cheap: scalars and a (λ,) sum)
and run the costly `advance` (λ × n normal variates) only on steps where some option completed a generation
(`jax.lax.cond` on `jnp.any(due(st))` outside the vmap). All functions are pure and jittable; vmap them over
option slots and seeds.

Keys: `init` splits its key into (es.init, first es.ask, the running key); each `advance` splits the running key
into (next running key, the es.ask key). The same sequence of direct `es.init/ask/tell` calls gives the same
states (tests/test_es_online.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax.learn import es

N_EVALS = 10  # paper §4.2.2: "each weight vector has been evaluated 10 times"


@struct.dataclass
class OnlineESState:
    """One option's online ES. Shapes: λ children, n weights."""

    es: es.ESState
    children: jax.Array  # (λ, n) float32, the generation being evaluated
    fitness_sum: jax.Array  # (λ,) float32, summed pseudo-returns of each child's executions so far
    child: jax.Array  # () int32, index of the child evaluated now (λ: generation complete, `advance` due)
    count: jax.Array  # () int32, executions of the current child so far (< n_evals)
    key: jax.Array  # the running key (for the asks of later generations)
    evaluations: jax.Array  # () int32, executions recorded in all

    @property
    def generation(self) -> jax.Array:
        """() int32, completed generations (`tell`s)."""
        return self.es.generation


def init(key: jax.Array, x0: jax.Array, params: es.ESParams = es.DEFAULT) -> OnlineESState:
    """An ES around x0 (n,) with its first λ children asked."""
    k_init, k_ask, k_run = jax.random.split(key, 3)
    st = es.init(k_init, x0, params)
    x, st = es.ask(k_ask, st, params)
    return OnlineESState(
        es=st, children=x, fitness_sum=jnp.zeros((params.lam,), jnp.float32),
        child=jnp.zeros((), jnp.int32), count=jnp.zeros((), jnp.int32), key=k_run,
        evaluations=jnp.zeros((), jnp.int32),
    )


def current(st: OnlineESState) -> jax.Array:
    """(n,) the weights of the child evaluated now (the last child while an `advance` is due)."""
    lam = st.children.shape[0]
    return st.children[jnp.minimum(st.child, lam - 1)]


def best(st: OnlineESState) -> jax.Array:
    """(n,) the best weights known: the best parent after the first generation, else the current child."""
    return jnp.where(st.es.generation > 0, st.es.parents[0], current(st))


def due(st: OnlineESState) -> jax.Array:
    """() bool: all λ children are evaluated and `advance` has not run yet."""
    return st.child >= st.children.shape[0]


def record(st: OnlineESState, pseudo_return, active=True, n_evals: int = N_EVALS) -> OnlineESState:
    """One execution of the current child returned `pseudo_return`; `active` False leaves st unchanged (for a
    masked batch). A complete generation waits for `advance` (further records are ignored until then)."""
    active = jnp.asarray(active) & ~due(st)
    fsum = st.fitness_sum.at[jnp.minimum(st.child, st.children.shape[0] - 1)].add(
        jnp.where(active, jnp.asarray(pseudo_return, jnp.float32), 0.0))
    count = st.count + active.astype(jnp.int32)
    done = count >= n_evals
    return st.replace(
        fitness_sum=fsum,
        child=st.child + done.astype(jnp.int32),
        count=jnp.where(done, 0, count),
        evaluations=st.evaluations + active.astype(jnp.int32),
    )


def advance(st: OnlineESState, params: es.ESParams = es.DEFAULT, n_evals: int = N_EVALS) -> OnlineESState:
    """`es.tell` with the children's mean returns, then `es.ask` of the next generation (call where `due`)."""
    fitness = st.fitness_sum / n_evals
    s = es.tell(st.children, fitness, st.es, params)
    k_run, k_ask = jax.random.split(st.key)
    x, s = es.ask(k_ask, s, params)
    return st.replace(es=s, children=x, fitness_sum=jnp.zeros_like(st.fitness_sum),
                      child=jnp.zeros_like(st.child), count=jnp.zeros_like(st.count), key=k_run)


def advance_where(st: OnlineESState, params: es.ESParams = es.DEFAULT, n_evals: int = N_EVALS) -> OnlineESState:
    """`advance` where `due`, st unchanged elsewhere (vmap-friendly: both are computed)."""
    new = advance(st, params, n_evals)
    return jax.tree.map(lambda a, b: jnp.where(due(st), a, b), new, st)


def step(st: OnlineESState, pseudo_return, params: es.ESParams = es.DEFAULT, active=True,
         n_evals: int = N_EVALS) -> OnlineESState:
    """`record` then `advance` if the generation is complete (lax.cond: for one option, not under vmap)."""
    st = record(st, pseudo_return, active, n_evals)
    return jax.lax.cond(due(st), lambda s: advance(s, params, n_evals), lambda s: s, st)
