"""argmin / argmax with the semantics of `jnp.argmin` / `jnp.argmax`, built from plain min / max reductions.

On XLA's CPU backend `jnp.argmin` lowers to a variadic (value, index) reduction that is not vectorised; measured on
this project's 2-core CPU, an argmin over (16, 2 500) float32 took 87 µs where `jnp.min` took 10 µs. Two plain
reductions (the extreme value, then the smallest index holding it, with the index as float32) give the same answer
in about a quarter of the time. The hot loops (nearest node, nearest stored state, eviction) call these.

Same answer as jnp: the first index of the extreme; an all-inf (or all −inf for argmax) row gives 0; a row with a
NaN gives its first NaN. Arrays that are not floating point or bool, or longer than 2²⁴ along `axis` (float32 no
longer holds every index exactly), go to jnp.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_EXACT_INDEX = 1 << 24


def _arg(x: jax.Array, axis: int | None, extreme, fallback) -> jax.Array:
    x = jnp.asarray(x)
    if axis is None:  # as jnp: an index into the flattened array
        x, axis = x.reshape(-1), 0
    if x.dtype == jnp.bool_:
        x = x.astype(jnp.float32)
    axis = axis % x.ndim
    n = x.shape[axis]
    if not jnp.issubdtype(x.dtype, jnp.floating) or n >= _EXACT_INDEX or n == 0:
        return fallback(x, axis=axis).astype(jnp.int32)
    m = extreme(x, axis=axis, keepdims=True)
    shape = [1] * x.ndim
    shape[axis] = n
    iota = jnp.arange(n, dtype=jnp.float32).reshape(shape)
    # Where m is NaN there is a NaN in the row (min/max propagate it) and x == m holds nowhere: take the first NaN.
    hit = (x == m) | jnp.isnan(x)
    return jnp.min(jnp.where(hit, iota, jnp.inf), axis=axis).astype(jnp.int32)


def argmin(x: jax.Array, axis: int | None = None) -> jax.Array:
    """Index of the smallest entry along `axis` (int32; None: of the flattened array), as jnp.argmin."""
    return _arg(x, axis, jnp.min, jnp.argmin)


def argmax(x: jax.Array, axis: int | None = None) -> jax.Array:
    """Index of the largest entry along `axis` (int32; None: of the flattened array), as jnp.argmax."""
    return _arg(x, axis, jnp.max, jnp.argmax)


def sq_dist(points: jax.Array, x: jax.Array) -> jax.Array:
    """Squared Euclidean distances (...) from feature-major points (d, ...) to one point x (d,).

    Written as d elementwise terms summed in feature order, not `jnp.sum(..., axis=0)`: XLA's CPU backend fuses
    these (and a gather of the points) into one loop, where the reduction over the short leading axis went to a
    separate, slower kernel (measured ~2x on the novelty memory's observe). The fixed order also makes a cached
    distance and a recomputed one agree exactly (IFIGE relies on that)."""
    return sum((points[k] - x[k]) ** 2 for k in range(points.shape[0]))


def min_last(x: jax.Array) -> jax.Array:
    """`jnp.min(x, axis=-1)`, the same answer (NaN propagates), as a halving tree of elementwise minima over the
    last axis (padded with +inf to a power of two). XLA's CPU backend splits a reduction of more than 32 elements
    into a `reduce-window` of 32 and a second reduce, two kernels that are not vectorised; the tree fuses into one
    loop with its inputs. For short rows (the 64 candidates of the nearest-node search: docs/tasks.md, 2026-12-21).
    """
    x = jnp.asarray(x)
    n = x.shape[-1]
    if n == 0:
        raise ValueError("min_last of an empty axis")
    width = 1 << (n - 1).bit_length()
    if width != n:
        fill = jnp.inf if jnp.issubdtype(x.dtype, jnp.floating) else jnp.iinfo(x.dtype).max
        x = jnp.concatenate([x, jnp.full(x.shape[:-1] + (width - n,), fill, x.dtype)], axis=-1)
    while width > 1:
        width //= 2
        x = jnp.minimum(x[..., :width], x[..., width:])
    return x[..., 0]
