"""Uniform variates drawn by number: how the jitted chunks give each step of each lane its random numbers.

A step of a task-phase lane uses a fixed number of uniform variates (`agent.n_uniforms`): the choice's and the
action's on every step, the protocol's (next task, reset position) only on the rare step where an episode ends.
`scan_in_blocks` draws a block of steps' variates in one call per lane (on CPU each `jax.random` call is a rolled
loop: one call per step cost a fifth of a step) and, with JAX's partitionable threefry, only the leading `n_head`
columns of each step: the others are computed by number (`uniform_at`) where a step asks for them
(`Variates.cols`). Either way a step gets exactly the numbers `chunk_variates` gives, so a lane stepped by hand with
those variates matches the chunk bit for bit (tested).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct
from jax.extend.random import threefry2x32_p

VARIATE_BLOCK = 1_000  # steps whose uniform variates a lane draws in one call (`scan_in_blocks`)


def variate_block(chunk_steps: int) -> int:
    """Steps per draw of a lane's uniform variates in a chunk of `chunk_steps`: gcd(chunk_steps, VARIATE_BLOCK),
    so a chunk of any multiple of 1 000 steps draws the same stream (the results do not depend on chunk_steps)."""
    return math.gcd(int(chunk_steps), VARIATE_BLOCK)


def uniform_at(key: jax.Array, counts: jax.Array) -> jax.Array:
    """Variates number `counts` (any shape, uint32) of the stream `jax.random.uniform(key, shape)` draws in float32:
    `uniform(key, shape).ravel()[counts]`, bit for bit, with JAX's partitionable threefry (its default since 0.5):
    there variate i is a function of the key and i alone, so a step can compute the few it needs and a block can
    lay them out as its loop reads them. key: a raw (2,) uint32 key (`jax.random.PRNGKey`)."""
    counts = jnp.asarray(counts, jnp.uint32)
    # As jax.random: bits i = xor of threefry2x32(key, (hi(i), lo(i))), here hi = 0 (a block has < 2³² variates);
    # a float in [1, 2) from the top 23 bits, minus 1.
    b1, b2 = threefry2x32_p.bind(key[0], key[1], jnp.zeros_like(counts), counts)
    ones = (b1 ^ b2) >> jnp.uint32(32 - 23) | jnp.uint32(0x3F800000)
    return jax.lax.bitcast_convert_type(ones, jnp.float32) - jnp.float32(1.0)


@struct.dataclass
class Variates:
    """One step's uniform variates of a batch of lanes in a chunk (`scan_in_blocks`): columns [0, n_head) drawn with
    the block, the others computed only where a step asks for them (the protocol's, on the few steps where an
    episode ends); either way the numbers `chunk_variates` gives."""

    head: jax.Array  # (lanes, n_head) float32
    key: jax.Array  # (lanes, 2) each lane's key of the block
    count: jax.Array  # () uint32: the place of this step's first variate in the block's stream (step × n)
    n: int = struct.field(pytree_node=False)  # variates per step

    def cols(self, start: int, stop: int) -> jax.Array:
        """(lanes, stop − start): columns [start, stop) of the step's variates."""
        k = self.head.shape[-1]
        if stop <= k:
            return self.head[:, start:stop]
        more = self.count + jnp.arange(max(start, k), stop, dtype=jnp.uint32)
        lazy = jax.vmap(uniform_at, in_axes=(0, None))(self.key, more)
        return lazy if start >= k else jnp.concatenate([self.head[:, start:], lazy], axis=-1)


def scan_in_blocks(body: Callable, st, chunk_steps: int, n_uniforms: int, n_head: int | None = None):
    """`chunk_steps` steps of a batch of lanes: body(st, u) -> (st, None) with u (lanes, n_uniforms), st.key
    (lanes, 2) the lanes' keys. Each block of `variate_block(chunk_steps)` steps first splits every lane's key and
    draws the block's variates from one half in one call (on CPU each `jax.random` call is a rolled loop: one call
    per step cost a fifth of a step). Blocks, not the whole chunk: a chunk's variates in one array (30 MB
    for 10 lanes × 20 000 steps) were allocated afresh and transposed on every call and fell out of the cache
    (docs/runtime.md). `chunk_variates` gives one lane's variates for stepping by hand.

    n_head: u is a `Variates` whose first n_head columns the block draws, the others only where a step asks for
    them. The block draws them step-minor (variate j of every step, then j + 1), which XLA's CPU code vectorises
    where it did not the step-major draw, and moves them to step-major for the loop (all 21 variates of a
    20-lane step 2.6 → 1.4 µs, the first 7 alone 0.5)."""
    block = variate_block(chunk_steps)
    n = int(n_uniforms)
    k = n if n_head is None else int(n_head)
    # Variates by number need the partitionable threefry; without it the block draws all of them, as before.
    partitionable = bool(jax.config.jax_threefry_partitionable)
    if partitionable:  # variate j of step t is number t·n + j of the block's stream
        counts = (jax.lax.iota(jnp.uint32, block)[None, :] * jnp.uint32(n) + jax.lax.iota(jnp.uint32, k)[:, None])

    def one_block(st, _):
        keys = jax.vmap(jax.random.split)(st.key)
        if partitionable:
            us = jnp.moveaxis(jax.vmap(uniform_at, in_axes=(0, None))(keys[:, 1], counts), 2, 0)  # (block, L, k)
        else:
            us = jnp.swapaxes(jax.vmap(lambda kk: jax.random.uniform(kk, (block, n)))(keys[:, 1]), 0, 1)
        if n_head is None:
            step = body
        else:
            def step(st, x):
                return body(st, Variates(head=x[0], key=keys[:, 1], count=x[1] * jnp.uint32(n), n=n))
            us = (us, jax.lax.iota(jnp.uint32, block))
        st, _ = jax.lax.scan(step, st.replace(key=keys[:, 0]), us)
        return st, None

    return jax.lax.scan(one_block, st, None, length=chunk_steps // block)[0]


def chunk_variates(key: jax.Array, chunk_steps: int, n_uniforms: int) -> tuple[jax.Array, jax.Array]:
    """What `scan_in_blocks` draws for one lane with key `key`: (the lane's key after the chunk, variates
    (chunk_steps, n_uniforms) in step order)."""
    block, us = variate_block(chunk_steps), []
    for _ in range(chunk_steps // block):
        key, k_u = jax.random.split(key)
        us.append(jax.random.uniform(k_u, (block, n_uniforms)))
    return key, jnp.concatenate(us)
