"""CMAC (tile coding) action values over the [0, 1]-scaled state (docs/learn.md, paper §4.1.2).

One coding per action; `n_tilings` tilings, each shifted by its own uniform random offset per dimension in
[0, 1/n_d); Q(s, a) is the sum of the `n_tilings` active weights. A batch of `n_codings` independent codings (one
per option slot, each with its own offsets) lives in one array so the agent indexes it with a traced option id.

Layout (dense tables, no hashing):
    params.offsets  (n_codings, n_tilings, d) float32
    weights         (n_codings, n_actions, n_tilings, tiles_per_tiling) float32             (default)
                    (n_codings, n_tilings, tiles_per_tiling, n_actions) float32             (action_last=True)
The default is the layout of the development snapshots. `action_last` keeps a tile's values of all actions side by
side, so reading Q(s, ·) gathers n_tilings rows instead of n_tilings × n_actions scalars: the task-phase agents use
it, where the lookups are most of a step (docs/tasks.md, 2026-12-15: 8.4 → 3.8 µs for a lookup and an update of
10 lanes). Every function here takes either layout; `to_action_last` converts.
With an offset in [0, 1/n) the shifted coordinate (s + o)·n lies in [0, n + 1), so each dimension needs n + 1
tiles: (7, 7, 5, 5) gives 8·8·6·6 = 2 304 tiles per tiling, 2 304 × 10 × 4 actions × 4 B = 360 KiB per coding.
Dense tables have no collisions and need no hash; they fit the memory budget (docs/learn.md).

States outside [0, 1] are clamped into [0, 1] before tiling (the outermost tiles extend to infinity); a NaN state
lands in tile 0 of every dimension (jitted code cannot raise: validate states on the host).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class CMACParams:
    """Tile offsets of `n_codings` independent codings; the shape-setting values are static."""

    offsets: jax.Array  # (n_codings, n_tilings, d) float32, in [0, 1/n_d) per dimension
    resolutions: tuple[int, ...] = struct.field(pytree_node=False)  # tiles per unit interval, per dimension
    n_tilings: int = struct.field(pytree_node=False)
    action_last: bool = struct.field(pytree_node=False, default=False)  # weights layout (module docstring)

    @property
    def n_codings(self) -> int:
        return int(self.offsets.shape[-3])

    @property
    def dim(self) -> int:
        return len(self.resolutions)

    @property
    def tiles_per_dim(self) -> tuple[int, ...]:
        return tuple(n + 1 for n in self.resolutions)

    @property
    def tiles_per_tiling(self) -> int:
        return math.prod(self.tiles_per_dim)

    @property
    def strides(self) -> tuple[int, ...]:
        """Row-major strides that flatten a per-dimension tile index into one index per tiling."""
        t = self.tiles_per_dim
        return tuple(math.prod(t[i + 1 :]) for i in range(len(t)))


def make(key: jax.Array, resolutions: Sequence[int], n_tilings: int, n_codings: int = 1,
         action_last: bool = False) -> CMACParams:
    """Draw the offsets of `n_codings` codings: for tiling t of coding c, offset[c, t, i] ~ U[0, 1/n_i).
    `action_last` picks the weights layout (module docstring); it does not change the offsets drawn."""
    res = tuple(int(n) for n in resolutions)
    if len(res) == 0 or any(n < 1 for n in res) or any(n != r for n, r in zip(res, resolutions, strict=True)):
        raise ValueError(f"resolutions must be a non-empty sequence of positive integers, got {resolutions!r}")
    if int(n_tilings) != n_tilings or n_tilings < 1:
        raise ValueError(f"n_tilings must be a positive integer, got {n_tilings!r}")
    if int(n_codings) != n_codings or n_codings < 1:
        raise ValueError(f"n_codings must be a positive integer, got {n_codings!r}")
    width = 1.0 / jnp.asarray(res, jnp.float32)
    u = jax.random.uniform(key, (int(n_codings), int(n_tilings), len(res)), jnp.float32)
    # u < 1 strictly, so offsets stay strictly below one tile width.
    return CMACParams(offsets=u * width, resolutions=res, n_tilings=int(n_tilings), action_last=bool(action_last))


def weight_index(params: CMACParams, coding, action, tiling, tile) -> tuple:
    """The index of weight (coding, action, tiling, tile) in `params`' layout; numpy broadcasting rules apply, and
    `action=slice(None)` puts the actions on the last axis of the result in both layouts."""
    return (coding, tiling, tile, action) if params.action_last else (coding, action, tiling, tile)


def to_action_last(weights: jax.Array) -> jax.Array:
    """Default-layout weights (..., n_codings, n_actions, n_tilings, tiles) in the action-last layout
    (..., n_codings, n_tilings, tiles, n_actions); the same values."""
    return jnp.moveaxis(jnp.asarray(weights), -3, -1)


def init_weights(params: CMACParams, n_actions: int, init_value: float) -> jax.Array:
    """Weights (n_codings, n_actions, n_tilings, tiles_per_tiling), or (n_codings, n_tilings, tiles_per_tiling,
    n_actions) with `params.action_last`, each init_value / n_tilings so Q starts at init_value everywhere."""
    if int(n_actions) != n_actions or n_actions < 1:
        raise ValueError(f"n_actions must be a positive integer, got {n_actions!r}")
    shape = (params.n_codings, int(n_actions), params.n_tilings, params.tiles_per_tiling)
    if params.action_last:
        shape = (params.n_codings, params.n_tilings, params.tiles_per_tiling, int(n_actions))
    return jnp.full(shape, init_value / params.n_tilings, jnp.float32)


def tile_indices(params: CMACParams, state: jax.Array, coding: jax.Array | int = 0) -> jax.Array:
    """Flat index of the active tile in each tiling of `coding`: (n_tilings,) int32, or (K, n_tilings) for a
    vector of K codings. `state` is (d,) in [0, 1]."""
    res = jnp.asarray(params.resolutions, jnp.float32)
    s = jnp.asarray(state, jnp.float32)
    chex.assert_shape(s, (params.dim,))  # a batch of states would broadcast against the tilings: vmap instead
    s = jnp.clip(s, 0.0, 1.0)
    offsets = params.offsets[coding]  # (n_tilings, d)
    per_dim = jnp.floor((s[None, :] + offsets) * res[None, :]).astype(jnp.int32)
    # (s + o)·n < n + 1 in exact arithmetic; the clip guards float rounding and NaN.
    per_dim = jnp.clip(per_dim, 0, jnp.asarray(params.resolutions, jnp.int32)[None, :])
    return per_dim @ jnp.asarray(params.strides, jnp.int32)


def q_values(params: CMACParams, weights: jax.Array, state: jax.Array, coding: jax.Array | int = 0,
             lane: jax.Array | int | None = None) -> jax.Array:
    """Q(state, ·) of `coding`: (n_actions,). lane: `weights` are those of many lanes (a leading lane axis) and
    `params` lane `lane`'s; Q is read from that lane's weights with the one gather (no copy of its table)."""
    idx = tile_indices(params, state, coding)
    if params.action_last:
        rows = _flat_rows(params, coding, idx)
        flat = weights.reshape(weights.shape[: weights.ndim - 4] + (-1, weights.shape[-1]))
        at = (rows,) if lane is None else (lane, rows)
        return flat.at[at].get(mode="promise_in_bounds").sum(axis=0)
    # One gather of n_tilings x n_actions weights (indexing weights[coding] first would copy the whole coding).
    at = weight_index(params, coding, slice(None), jnp.arange(params.n_tilings), idx)
    active = weights[at if lane is None else (lane, *at)]  # (tilings, A)
    return active.sum(axis=0)


def update(
    params: CMACParams,
    weights: jax.Array,
    state: jax.Array,
    action: jax.Array | int,
    target: jax.Array | float,
    lr: jax.Array | float,
    coding: jax.Array | int = 0,
    q: jax.Array | None = None,
) -> jax.Array:
    """Move Q(state, action) of `coding` toward `target`: every active weight += lr·(target − Q)/n_tilings.

    With lr = 1, Q(state, action) equals `target` afterwards (up to float rounding). Returns the new weights.
    q: Q(state, action) as `q_values(params, weights, state, coding)[action]` gave it, when the caller has it
    (saves a gather in a hot loop; it must be of these weights).
    """
    # Each tiling has exactly one active tile, so the scattered indices never collide.
    if params.action_last:
        idx = tile_indices(params, state, coding)
        rows = _flat_rows(params, coding, idx)
        flat = weights.reshape(-1, weights.shape[-1])
        if q is None:
            q = flat.at[rows, action].get(mode="promise_in_bounds").sum()
        delta = _delta(params, lr, target, q)
        return flat.at[rows, action].add(delta, mode="promise_in_bounds").reshape(weights.shape)
    at, delta = update_at(params, weights, state, action, target, lr, coding, q)
    return weights.at[at].add(delta)


def _delta(params: CMACParams, lr, target, q) -> jax.Array:
    """How far each active weight moves: lr·(target − Q)/n_tilings (any matching shapes)."""
    return jnp.asarray(lr, jnp.float32) * (jnp.asarray(target, jnp.float32) - q) / params.n_tilings


def _flat_rows(params: CMACParams, coding, idx: jax.Array) -> jax.Array:
    """(n_tilings,) uint32: the active tiles' rows of an action-last table seen as (codings·tilings·tiles,
    n_actions), for a coding in range. One index instead of three, and unsigned, so the gather has no wrap of
    negative indices to compute (XLA still clamps it into the table), the same weights read and updated (2026-12-21:
    a lookup of 20 lanes 3.9 → 3.5 µs, the whole task-phase step −4 %)."""
    t = jnp.arange(params.n_tilings, dtype=jnp.int32)
    return ((jnp.asarray(coding, jnp.int32) * params.n_tilings + t) * params.tiles_per_tiling + idx).astype(jnp.uint32)


def update_at(params: CMACParams, weights: jax.Array, state: jax.Array, action: jax.Array | int,
              target: jax.Array | float, lr: jax.Array | float, coding: jax.Array | int = 0,
              q: jax.Array | None = None, lane: jax.Array | int | None = None) -> tuple[tuple, jax.Array]:
    """`update` as (index, delta): the active weights of (coding, action), one per tiling, and the () amount each
    moves, so that `weights.at[index].add(delta)` is `update`. lane: as in `q_values` (the index then starts with
    it). A caller that updates a few lanes of a batch gathers with `lane` under `vmap` and scatters once."""
    idx = tile_indices(params, state, coding)
    tilings = jnp.arange(params.n_tilings)
    at = weight_index(params, coding, action, tilings, idx)
    if lane is not None:
        at = (lane, *at)
    if q is None:
        q = weights[at].sum()
    delta = _delta(params, lr, target, q)
    return at, delta


def q_values_all(params: CMACParams, weights: jax.Array, state: jax.Array) -> jax.Array:
    """Q(state, ·) of every coding at once: (n_codings, n_actions)."""
    codings = jnp.arange(params.n_codings)
    idx = tile_indices(params, state, codings)  # (n_codings, n_tilings): tile_indices broadcasts over codings
    tilings = jnp.arange(params.n_tilings)[None, :]
    active = weights[weight_index(params, codings[:, None], slice(None), tilings, idx)]  # (n_codings, n_tilings, A)
    return active.sum(axis=1)


def update_all(
    params: CMACParams,
    weights: jax.Array,
    state: jax.Array,
    action: jax.Array | int,
    targets: jax.Array,
    lrs: jax.Array,
) -> jax.Array:
    """`update` of every coding c toward targets[c] with learning rate lrs[c] (both (n_codings,)), all for the
    same state and action. A coding with lr 0 is left exactly as it was."""
    chex.assert_shape([targets, lrs], (params.n_codings,))
    codings = jnp.arange(params.n_codings)[:, None]
    tilings = jnp.arange(params.n_tilings)[None, :]
    idx = tile_indices(params, state, codings[:, 0])  # (n_codings, n_tilings)
    at = weight_index(params, codings, action, tilings, idx)
    q = weights[at].sum(axis=1)  # (n_codings,)
    delta = _delta(params, lrs, targets, q)
    delta = jnp.where(jnp.asarray(lrs) != 0, delta, 0.0)  # no NaN/inf leaks into codings that do not learn
    return weights.at[at].add(delta[:, None])


def nbytes_per_coding(params: CMACParams, n_actions: int, itemsize: int = 4) -> int:
    """Bytes of one coding's table: tiles_per_tiling × n_tilings × n_actions × itemsize."""
    return int(params.tiles_per_tiling * params.n_tilings * n_actions * itemsize)

