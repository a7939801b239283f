"""Novelty motivation: per-option memories S_o of visited states (paper §3.3, docs/motivation.md).

    r_i = −Σ_{j ∈ NN^k_{S_o}(s')} exp(−‖s' − s_j‖² / b²)            (k = 10, b = 0.1 multi-valley / 1 octopus)

computed before s' is stored. With fewer than k stored states the sum runs over those there are; an empty memory
gives r_i = 0 (maximal novelty).

Storage (n_options, dim, capacity), filled from index 0 up to `count`; a slot is valid iff its index < count.
When a memory is full (MMLF's rule, docs/motivation.md): draw 25 stored states at random (with replacement), compare
the new state's nearest-neighbour distance with theirs, and overwrite the candidate with the smallest one (the
most redundant), or drop the new state if its own distance is the smallest (ties drop the new state).

The candidates' nearest-neighbour distances come from a cache (`nn_d2`, `nn_idx`) kept up to date on every insert
in O(capacity), instead of 25 × capacity distances per insert [D, for speed]. It is exact while states are only
added; when a slot is overwritten, the states whose nearest neighbour was the evicted one get their distance to
the new occupant, an upper bound of their true distance, which later inserts tighten again. `exact=True` computes
the candidates' distances exactly instead (slower; the literal rule).
In the hot loop call `observe` (reward then insert of s', one distance computation, reads ordered before writes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax import ops
from imrl_jax.config import check_bool, check_int, check_range


@struct.dataclass
class NoveltyConfig:
    b: float = 0.1  # paper §4.1.2: kernel scale, multi-valley (octopus §4.2: 1.0)
    k: int = struct.field(pytree_node=False, default=10)  # paper §3.3: 10 nearest neighbours
    capacity: int = struct.field(pytree_node=False, default=2500)  # paper §3.3 footnote 1: |S_o| ≤ 2 500
    n_candidates: int = struct.field(pytree_node=False, default=25)  # MMLF: 25 random candidates for eviction
    exact: bool = struct.field(pytree_node=False, default=False)  # exact candidate NN distances instead of cache

    def __post_init__(self):
        check_fields("NoveltyConfig", self)


def check_fields(name: str, config) -> None:
    """Check a config's novelty fields (b, k, capacity, n_candidates, exact); errors name class `name`."""
    check_range(name, "b", config.b, lo=0.0, lo_open=True, leaf=True)  # a leaf: tracers pass unchecked
    check_int(name, "k", config.k, lo=1)
    check_int(name, "capacity", config.capacity, lo=1)
    if config.capacity < config.k:
        raise ValueError(f"{name}.capacity must be >= {name}.k = {config.k}, got {config.capacity}")
    check_int(name, "n_candidates", config.n_candidates, lo=1)
    check_bool(name, "exact", config.exact)


@struct.dataclass
class NoveltyMemory:
    states: jax.Array  # (O, d, C) float32, stored scaled states
    count: jax.Array  # (O,) int32, number of stored states (slots 0..count-1 valid)
    nn_d2: jax.Array  # (O, C) float32, cached squared distance of each stored state to its nearest other one
    nn_idx: jax.Array  # (O, C) int32, slot of that nearest neighbour (−1: none)

    @property
    def capacity(self) -> int:
        return int(self.states.shape[-1])

    def valid(self, option) -> jax.Array:
        """(C,) bool mask of the stored slots of `option`."""
        return jnp.arange(self.capacity) < self.count[option]


def init(n_options: int, capacity: int = 2500, dim: int = 4) -> NoveltyMemory:
    """Empty memories for `n_options` options."""
    if n_options < 1 or capacity < 1 or dim < 1:
        raise ValueError(f"n_options, capacity and dim must be positive, got {n_options}, {capacity}, {dim}")
    return NoveltyMemory(
        states=jnp.zeros((n_options, dim, capacity), jnp.float32),
        count=jnp.zeros((n_options,), jnp.int32),
        nn_d2=jnp.full((n_options, capacity), jnp.inf, jnp.float32),
        nn_idx=jnp.full((n_options, capacity), -1, jnp.int32),
    )


def _nearest(memory: NoveltyMemory, option, s: jax.Array, k: int):
    """Squared distances (C,) to the stored states (inf where invalid) and the k nearest: (d2, (k,) d2, (k,) slot)."""
    return _nearest_of(memory, option, ops.sq_dist(memory.states[option], s), k)


def _nearest_of(memory: NoveltyMemory, option, dist: jax.Array, k: int):
    """`_nearest` given the squared distances dist (C,) to every slot (valid or not)."""
    if k > memory.capacity:
        raise ValueError(f"k={k} exceeds the memory capacity {memory.capacity}")
    # top_k takes the negated distances straight from the fused distance loop (no separate negation pass).
    neg_d2 = jnp.where(memory.valid(option), -dist, -jnp.inf)
    # The barrier keeps XLA from folding later slices of the result (ids[0], ids[1] in the insert) into the top_k:
    # its CPU backend turns top_k into the fast TopK call only when the whole result is used, and otherwise into a
    # full sort of the 2 500 entries (measured ~30x slower per observe).
    neg, ids = jax.lax.optimization_barrier(jax.lax.top_k(neg_d2, k))
    return -neg_d2, -neg, ids


def _reward_from(near_d2, b):
    # exp(-inf) = 0, so missing neighbours (fewer than k stored states) add nothing.
    return -jnp.sum(jnp.exp(-near_d2 / (b * b)))


def reward(memory: NoveltyMemory, option, state: jax.Array, b: float = 0.1, k: int = 10) -> jax.Array:
    """Novelty reward of reaching `state` (d,) under `option` (before storing it): () float32, in [−k, 0]."""
    _, near, _ = _nearest(memory, option, jnp.asarray(state, jnp.float32), k)
    return _reward_from(near, b)


def insert(memory: NoveltyMemory, option, state: jax.Array, key: jax.Array, n_candidates: int = 25,
           exact: bool = False, write=None) -> NoveltyMemory:
    """Store `state` (d,) in the memory of `option`, evicting by the rule in the module docstring when full.
    write: None, or a () bool: where False the memory comes back unchanged (see `observe`)."""
    s = jnp.asarray(state, jnp.float32)
    d2 = jnp.where(memory.valid(option), ops.sq_dist(memory.states[option], s), jnp.inf)
    return _insert(memory, option, _write_row(memory, option, write), s, d2, key, n_candidates, exact)


def observe(memory: NoveltyMemory, option, state: jax.Array, key: jax.Array, b: float = 0.1, k: int = 10,
            n_candidates: int = 25, exact: bool = False, write=None) -> tuple[jax.Array, NoveltyMemory]:
    """`reward` then `insert` of the reached `state`, sharing one neighbour search: (r_i, new memory).

    write: None (store), or a () bool, possibly traced: where False the reward is computed and the memory comes
    back unchanged (for a mechanism that keeps a novelty memory for some of its options only)."""
    s = jnp.asarray(state, jnp.float32)
    return _observe_of(memory, option, s, key, ops.sq_dist(memory.states[option], s), b, k, n_candidates, exact,
                       write)


def _write_row(memory: NoveltyMemory, option_w, write):
    """The option row the insert writes to: `option_w`, or where `write` is False one past the last row, whose
    scatters XLA drops (out-of-range updates are skipped), so nothing is written and nothing is copied."""
    if write is None:
        return option_w
    return jnp.where(write, jnp.asarray(option_w, jnp.int32), memory.count.shape[-1])


def observe_seeds(memory: NoveltyMemory, options, states: jax.Array, keys: jax.Array, b: float = 0.1, k: int = 10,
                  n_candidates: int = 25, exact: bool = False) -> tuple[jax.Array, NoveltyMemory]:
    """`jax.vmap(observe)` over a stack of S memories (states (S, O, d, C)), with one option (S,) int32, state
    (S, d) and key (S,) per memory: (r_i (S,), new memories); the same results (tests/test_novelty.py).

    The distances, which read the whole option memory (d · C floats, ~1 MB on the octopus) and dominate the cost,
    are computed seed by seed, at scalar (seed, option) indices, and only over the stored slots: a loop over blocks
    of `DIST_BLOCK` slots up to the option's count (the other slots are masked anyway). Skill memories restart empty
    at each discovery and fill only as the skill runs, so many steps read a fraction of the memory. The rest
    (top-k, insert) runs vmapped: a seed loop that also wrote made XLA copy the cache arrays on every iteration."""
    options = jnp.asarray(options, jnp.int32)
    states = jnp.asarray(states, jnp.float32)
    dist = jnp.stack([_stored_dist(memory, i, options[i], states[i]) for i in range(states.shape[0])])
    return jax.vmap(lambda m, o, s, key, d: _observe_of(m, o, s, key, d, b, k, n_candidates, exact))(
        memory, options, states, keys, dist)


DIST_BLOCK = 256  # slots per block of `_stored_dist` (98 × 256 float32: 100 kB, within a core's L2)


def _stored_dist(memory: NoveltyMemory, seed: int, option, s: jax.Array) -> jax.Array:
    """(C,) squared distances of s (d,) to the stored slots of memory `seed` (static), `option`, as `ops.sq_dist`
    (the same sum in the same order); slots past the last block holding a stored state are left 0."""
    _, _, dim, cap = memory.states.shape
    width = min(DIST_BLOCK, cap)

    def block(j, dist):
        # the last block's start is clamped to cap - width: it recomputes a few slots, to the same values
        lo = jnp.minimum(j * width, cap - width)
        x = jax.lax.dynamic_slice(memory.states, (seed, option, 0, lo), (1, 1, dim, width))[0, 0]
        return jax.lax.dynamic_update_slice(dist, ops.sq_dist(x, s), (lo,))

    n_blocks = (memory.count[seed, option] + width - 1) // width
    return jax.lax.fori_loop(0, n_blocks, block, jnp.zeros((cap,), jnp.float32))


def _observe_of(memory, option, s, key, dist, b, k, n_candidates, exact, write=None):
    """`observe` given the squared distances dist (C,) of s to every slot."""
    d2, near_d2, ids = _nearest_of(memory, option, dist, k)
    r = _reward_from(near_d2, b)
    # Make the writes depend on r (r <= 0 always, so this adds 0) so that XLA orders the reads before the
    # in-place writes instead of copying the memory (see prediction_error.observe).
    option_w = _write_row(memory, jnp.asarray(option, jnp.int32) + (r > 1.0).astype(jnp.int32), write)
    top = (near_d2, ids) if k >= 2 else None
    return r, _insert(memory, option, option_w, s, d2, key, n_candidates, exact, top)


def eviction_candidates(key: jax.Array, n_candidates: int, capacity: int) -> jax.Array:
    """Slots of the stored states compared for eviction: (n_candidates,) int32, uniform with replacement.

    The key's bits are spread over the candidates by a counter hash (murmur3's 32-bit finaliser of key ^ i·φ)
    instead of another threefry call: on CPU each `jax.random` call is a loop of its own, and this one cost ~15 %
    of an observe (measured). The key itself comes from threefry, so the candidates are as random as its bits."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    k0, k1 = data.reshape(-1)[0].astype(jnp.uint32), data.reshape(-1)[-1].astype(jnp.uint32)
    x = k0 ^ (jnp.arange(n_candidates, dtype=jnp.uint32) * jnp.uint32(0x9E3779B9) + k1)
    x = (x ^ (x >> 16)) * jnp.uint32(0x85EBCA6B)
    x = (x ^ (x >> 13)) * jnp.uint32(0xC2B2AE35)
    x = x ^ (x >> 16)
    u = (x >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)  # 24 bits: exact in float32, u in [0, 1)
    return jnp.minimum(jnp.floor(u * capacity).astype(jnp.int32), capacity - 1)


def _insert(memory, option, option_w, s, d2, key, n_candidates, exact, top=None) -> NoveltyMemory:
    """Write s into `option`'s memory, given d2 (C,): squared distances to every slot, inf where invalid, and
    optionally `top` = (distances (k,), slots (k,)) of the k ≥ 2 nearest in top_k order (ascending distance, ties
    to the lower slot), from which the new state's nearest neighbour other than the slot it goes to is read
    instead of a search over all C slots (same answer: the first of the two nearest that is not that slot)."""
    cap = memory.capacity
    idx = jnp.arange(cap)
    count = memory.count[option]
    valid = idx < count
    full = count >= cap
    nn_d2, nn_idx = memory.nn_d2[option], memory.nn_idx[option]

    cand = eviction_candidates(key, n_candidates, cap)
    if exact:
        x = memory.states[option]  # (d, C)
        xc = x[:, cand]  # (d, n_candidates)
        dc = jnp.sum((x[:, None, :] - xc[:, :, None]) ** 2, axis=0)  # (n_candidates, C)
        dc = jnp.where((idx[None, :] == cand[:, None]) | ~valid[None, :], jnp.inf, dc)
        cand_nn = jnp.min(dc, axis=1)
    else:
        cand_nn = nn_d2[cand]
    best = ops.argmin(cand_nn)
    slot = jnp.where(full, cand[best], count)

    others = valid & (idx != slot)
    # The new state's nearest stored neighbour other than the slot it goes to.
    if top is None:
        d2_others = jnp.where(others, d2, jnp.inf)
        own = ops.argmin(d2_others)
        own_d2 = d2_others[own]
    else:
        near_d2, near_ids = top
        first_is_slot = near_ids[0] == slot
        own = jnp.where(first_is_slot, near_ids[1], near_ids[0])
        own_d2 = jnp.where(first_is_slot, near_d2[1], near_d2[0])  # inf when fewer than 2 others are stored
    new_nn = jnp.minimum(own_d2, d2[slot])  # over all stored states, the candidate in `slot` included
    keep = ~(full & (new_nn <= cand_nn[best]))

    # Cache for the other stored states: the new state may be their new nearest neighbour; those whose nearest
    # neighbour was the evicted occupant of `slot` take the distance to the new occupant (an upper bound).
    upd = keep & others & ((nn_idx == slot) | (d2 < nn_d2))
    at_slot = keep & (idx == slot)
    new_d2 = jnp.where(upd, d2, jnp.where(at_slot, own_d2, nn_d2))
    new_idx = jnp.where(upd, slot, jnp.where(at_slot, jnp.where(jnp.isfinite(own_d2), own, -1), nn_idx))

    col = jnp.where(keep, s, memory.states[option, :, slot])
    return NoveltyMemory(
        states=memory.states.at[option_w, :, slot].set(col),
        count=memory.count.at[option_w].set(jnp.where(full, count, count + 1)),
        nn_d2=memory.nn_d2.at[option_w].set(new_d2),
        nn_idx=memory.nn_idx.at[option_w].set(new_idx),
    )


def reset_option(memory: NoveltyMemory, option) -> NoveltyMemory:
    """Empty the memory of one option slot (for a slot that receives a new skill)."""
    return memory.replace(
        count=memory.count.at[option].set(0),
        nn_d2=memory.nn_d2.at[option].set(jnp.inf),
        nn_idx=memory.nn_idx.at[option].set(-1),
    )
