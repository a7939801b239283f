"""Prediction-error motivation: per-option k-NN models of the option's effect (paper §3.3, docs/motivation.md).

    P̂_o(s) = s + (1/k) Σ_{j ∈ NN^k_{T_o}(s)} (s'_j − s_j)          r_i = −1 + tanh(σ ‖s' − P̂_o(s)‖²)

k = 10, σ = 10⁴, |T_o| ≤ 2 500. With fewer than k stored transitions the mean runs over those there are; an empty
model predicts P̂_o(s) = s (no change), so its reward is −1 + tanh(σ ‖s' − s‖²).
When the model is full, a new transition from s replaces the oldest (earliest inserted) of the k stored
transitions whose start states are nearest to s (paper §3.3).

Storage (n_options, dim, capacity), filled from index 0 up to `count`. The model stores the start state s_j and
the displacement s'_j − s_j (what the prediction needs) and an insertion stamp from a per-option clock.
In the hot loop call `observe` (reward then insert, one neighbour search, reads ordered before the writes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax import ops
from imrl_jax.config import check_int, check_range


@struct.dataclass
class PredictionErrorConfig:
    sigma: float = 1e4  # paper §4.1.2: scale of the prediction error
    k: int = struct.field(pytree_node=False, default=10)  # paper §3.3: 10-nearest-neighbour regression
    capacity: int = struct.field(pytree_node=False, default=2500)  # paper §3.3: |T_o| ≤ 2 500

    def __post_init__(self):
        name = "PredictionErrorConfig"
        check_range(name, "sigma", self.sigma, lo=0.0, lo_open=True, leaf=True)  # a leaf: tracers pass unchecked
        check_int(name, "k", self.k, lo=1)
        check_int(name, "capacity", self.capacity, lo=1)
        if self.capacity < self.k:
            raise ValueError(f"{name}.capacity must be >= {name}.k = {self.k}, got {self.capacity}")


@struct.dataclass
class PredictionModel:
    starts: jax.Array  # (O, d, C) float32, start states s_j
    deltas: jax.Array  # (O, d, C) float32, displacements s'_j − s_j
    stamp: jax.Array  # (O, C) int32, insertion time of each transition (per-option clock)
    count: jax.Array  # (O,) int32, number of stored transitions (slots 0..count-1 valid)
    clock: jax.Array  # (O,) int32, transitions ever inserted into each option's model

    @property
    def capacity(self) -> int:
        return int(self.starts.shape[-1])

    def valid(self, option) -> jax.Array:
        """(C,) bool mask of the stored slots of `option`."""
        return jnp.arange(self.capacity) < self.count[option]


def init(n_options: int, capacity: int = 2500, dim: int = 4) -> PredictionModel:
    """Empty models for `n_options` options."""
    if n_options < 1 or capacity < 1 or dim < 1:
        raise ValueError(f"n_options, capacity and dim must be positive, got {n_options}, {capacity}, {dim}")
    return PredictionModel(
        starts=jnp.zeros((n_options, dim, capacity), jnp.float32),
        deltas=jnp.zeros((n_options, dim, capacity), jnp.float32),
        stamp=jnp.zeros((n_options, capacity), jnp.int32),
        count=jnp.zeros((n_options,), jnp.int32),
        clock=jnp.zeros((n_options,), jnp.int32),
    )


def _neighbours(model: PredictionModel, option, s: jax.Array, k: int):
    """Slots (k,) of the k stored start states nearest to s, and which of them are real (k,) bool."""
    if k > model.capacity:
        raise ValueError(f"k={k} exceeds the model capacity {model.capacity}")
    neg_d2 = -ops.sq_dist(model.starts[option], s)  # one fused loop on CPU (ops.sq_dist)
    neg, ids = jax.lax.top_k(jnp.where(model.valid(option), neg_d2, -jnp.inf), k)
    return ids, jnp.isfinite(neg)


def _predict_from(model: PredictionModel, option, s: jax.Array, ids: jax.Array, real: jax.Array) -> jax.Array:
    moves = model.deltas[option, :, ids]  # (k, d): only the neighbours' columns
    n = jnp.maximum(real.sum(), 1)
    return s + jnp.where(real[:, None], moves, 0.0).sum(axis=0) / n


def predict(model: PredictionModel, option, state: jax.Array, k: int = 10) -> jax.Array:
    """P̂_o(state): (d,) float32 (state itself when the model of `option` is empty)."""
    s = jnp.asarray(state, jnp.float32)
    ids, real = _neighbours(model, option, s, k)
    return _predict_from(model, option, s, ids, real)


def reward(model: PredictionModel, option, state: jax.Array, next_state: jax.Array, sigma: float = 1e4,
           k: int = 10) -> jax.Array:
    """r_i = −1 + tanh(σ ‖s' − P̂_o(s)‖²): () float32 in [−1, 0]."""
    err = jnp.asarray(next_state, jnp.float32) - predict(model, option, state, k)
    return -1.0 + jnp.tanh(sigma * jnp.sum(err * err))


def insert(model: PredictionModel, option, state: jax.Array, next_state: jax.Array, key: jax.Array | None = None,
           k: int = 10) -> PredictionModel:
    """Store the transition state -> next_state under `option`; when full, overwrite the oldest of the k
    neighbours of `state`. `key` is unused (the rule is deterministic); it keeps the motivation interface."""
    del key
    s = jnp.asarray(state, jnp.float32)
    ids, real = _neighbours(model, option, s, k)
    return _write(model, option, option, s, jnp.asarray(next_state, jnp.float32), ids, real)


def observe(model: PredictionModel, option, state: jax.Array, next_state: jax.Array, key: jax.Array | None = None,
            sigma: float = 1e4, k: int = 10) -> tuple[jax.Array, PredictionModel]:
    """`reward` then `insert` with one neighbour search: (r_i, new model). Use this in the hot loop."""
    del key
    s, s2 = jnp.asarray(state, jnp.float32), jnp.asarray(next_state, jnp.float32)
    ids, real = _neighbours(model, option, s, k)
    err = s2 - _predict_from(model, option, s, ids, real)
    r = -1.0 + jnp.tanh(sigma * jnp.sum(err * err))
    # Make the writes depend on r (r < 1 always, so this adds 0): without a data dependence between the
    # prediction's reads and the insert's writes, XLA copies the whole model every step (measured ~10x slower).
    option_w = jnp.asarray(option, jnp.int32) + (r > 1.0).astype(jnp.int32)
    return r, _write(model, option, option_w, s, s2, ids, real)


def _write(model, option, option_w, s, s2, ids, real) -> PredictionModel:
    count = model.count[option]
    full = count >= model.capacity
    age = jnp.where(real, model.stamp[option, ids], jnp.iinfo(jnp.int32).max)
    slot = jnp.where(full, ids[ops.argmin(age)], count)
    t = model.clock[option]
    return PredictionModel(
        starts=model.starts.at[option_w, :, slot].set(s),
        deltas=model.deltas.at[option_w, :, slot].set(s2 - s),
        stamp=model.stamp.at[option_w, slot].set(t),
        count=model.count.at[option_w].set(jnp.where(full, count, count + 1)),
        clock=model.clock.at[option_w].set(t + 1),
    )


def reset_option(model: PredictionModel, option) -> PredictionModel:
    """Empty the model of one option slot (for a slot that receives a new skill)."""
    return model.replace(count=model.count.at[option].set(0), clock=model.clock.at[option].set(0))
