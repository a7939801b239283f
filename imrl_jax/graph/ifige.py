"""Incremental Force-based Iterative Graph Estimation, IFIGE (paper §3.2.1; decisions in docs/graph.md).

Two layers:

- a pure, jittable and vmappable core on fixed-capacity arrays: `IFIGEState` (a `flax.struct.dataclass`),
  `init_state`, `ifige_update` (one `lax.scan` over a chunk of transitions, strictly in order) and
  `ifige_update_batch` (the same, vmapped over a leading seed axis);
- the host object `IFIGE` that the agent keeps per seed: it validates input, grows the capacity bucket between
  chunks, raises when the node capacity is reached, builds the `TransitionGraph` and saves/loads its state.

Semantics of one transition (s, a, s') (the paper's steps, plus the decisions marked [D]):

1. v = NN_V(s); insert (s, a, s') into v's exemplar buffer; a full buffer drops its oldest exemplar (FIFO).
2. Move v by lines 5-9 of Alg. 1 with T = T_v: v <- v + α · ½ (F_S + F_G).
3. [D] Settle: every exemplar whose nearest node changed because v moved is handed to its new nearest node (the
   paper checks only v's own exemplars; we also hand exemplars of other nodes to v when v moved closer to them, so
   that *every* exemplar is always held by its nearest node). A node keeps the n_v newest exemplars it is
   responsible for; older ones are dropped. Exemplars keep their insertion time when they move.
4. If the farthest pair of S_v is farther apart than ζ, v is replaced by the two centres of a 2-means clustering of
   S_v (seeded with that pair, 10 iterations) [D for seeding]: the first centre keeps v's slot, the second takes the
   next free slot; then settle again for both.

Capacity: the jitted core cannot raise. When a split is needed but every slot is taken it does not split and sets
`overflow`; the host object then discards the chunk's result (the graph stays as it was before the call), retries
with a doubled capacity bucket if the user's `capacity` allows it, and otherwise raises `IFIGECapacityError`.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy.spatial import cKDTree

from imrl_jax import ops
from imrl_jax.config import check_int, check_range
from imrl_jax.graph.transition_graph import TransitionGraph

KMEANS_ITERATIONS = 10  # at most 10 iterations of the 2-means split [D] (docs/graph.md)
BLOCK = 512  # transitions per jitted call; a chunk is cut into blocks so that one compiled length serves all
GROW_MARGIN = 32  # free node slots wanted before a block; fewer and the bucket doubles
MIN_BUCKET = 256  # smallest node capacity compiled: each bucket compiles ~4 s, and with the local searches a
# bigger bucket costs a small graph little (measured: the README main job spent 29 s in IFIGE with 64, 13 s with 256)
NEAR = 48  # candidate nodes of a local search; more and the full search runs (2-8 % of nodes at 150 000 steps)
SLACK = 1.0 + 1e-4  # widens the candidate test so that float rounding cannot drop a node the exact bound admits


@dataclasses.dataclass(frozen=True)
class IFIGEConfig:
    """IFIGE parameters (paper §4.1.2 for the multi-valley; §4.2 uses ζ = 7.5 for the octopus)."""

    alpha: float = 0.25  # §4.1.2: greediness α_i = 0.25 (constant in IFIGE)
    zeta: float = 0.3  # §4.1.2: split-node distance ζ = 0.3 (scaled states)
    n_exemplars: int = 25  # §3.2.1: n_v "typically 25" exemplars per node

    def __post_init__(self):
        check_range("IFIGEConfig", "alpha", self.alpha, lo=0.0, hi=1.0, lo_open=True)
        check_range("IFIGEConfig", "zeta", self.zeta, lo=0.0, lo_open=True)
        check_int("IFIGEConfig", "n_exemplars", self.n_exemplars, lo=2)


class IFIGECapacityError(RuntimeError):
    """The graph needs more nodes than the configured capacity."""


@struct.dataclass
class IFIGEState:
    """Fixed-capacity IFIGE state; C = node capacity, m = n_v exemplars per node, d = state dimension.

    Node slots 0..n_nodes-1 are in use (nodes are never deleted, so used slots stay contiguous). An exemplar slot is
    empty iff its time is -1. Float arrays are stored feature-major ((d, C) and (d, C, m)): XLA on CPU vectorises
    the nearest-node searches over the long node axis that way (about 10x faster than reducing a minor axis of 4).
    """

    nodes: jax.Array  # (d, C) float32 node positions (scaled state units)
    valid: jax.Array  # (C,) bool, slot in use
    n_nodes: jax.Array  # () int32
    ex_s: jax.Array  # (d, C, m) float32 exemplar states s
    ex_next: jax.Array  # (d, C, m) float32 exemplar successor states s'
    ex_action: jax.Array  # (C, m) int32 exemplar actions a
    ex_time: jax.Array  # (C, m) int32 insertion step of the exemplar; -1 = empty slot (FIFO order)
    ex_d2: jax.Array  # (C, m) float32 squared distance of each exemplar s to its node (cache)
    node_r2: jax.Array  # (C,) float32 upper bound on the squared distance of a node to its farthest exemplar s
    step: jax.Array  # () int32 number of transitions processed
    overflow: jax.Array  # () bool, a split was needed with every slot taken (the state is then not trustworthy)

    @property
    def capacity(self) -> int:
        return int(self.valid.shape[-1])


def init_state(start_state, capacity: int, n_exemplars: int) -> IFIGEState:
    """V = {s_0} (paper §3.2.1) with empty exemplar sets; start_state (d,) scaled. vmap it for a seed axis."""
    s0 = jnp.asarray(start_state, jnp.float32)
    c, m, dim = int(capacity), int(n_exemplars), s0.shape[-1]
    return IFIGEState(
        nodes=jnp.zeros((dim, c), jnp.float32).at[:, 0].set(s0),
        valid=jnp.zeros((c,), bool).at[0].set(True),
        n_nodes=jnp.asarray(1, jnp.int32),
        ex_s=jnp.zeros((dim, c, m), jnp.float32),
        ex_next=jnp.zeros((dim, c, m), jnp.float32),
        ex_action=jnp.zeros((c, m), jnp.int32),
        ex_time=jnp.full((c, m), -1, jnp.int32),
        ex_d2=jnp.zeros((c, m), jnp.float32),
        node_r2=jnp.zeros((c,), jnp.float32),
        step=jnp.asarray(0, jnp.int32),
        overflow=jnp.asarray(False),
    )


def grow_capacity(state: IFIGEState, capacity: int) -> IFIGEState:
    """Pad the node axis to `capacity` slots (unbatched state; wrap in `jax.vmap` for a seed axis)."""
    extra = int(capacity) - state.capacity
    if extra < 0:
        raise ValueError(f"cannot shrink capacity from {state.capacity} to {capacity}")

    def pad(x, axis, value):
        widths = [(0, 0)] * x.ndim
        widths[axis] = (0, extra)
        return jnp.pad(x, widths, constant_values=value)

    return state.replace(
        nodes=pad(state.nodes, 1, 0.0),
        valid=pad(state.valid, 0, False),
        ex_s=pad(state.ex_s, 1, 0.0),
        ex_next=pad(state.ex_next, 1, 0.0),
        ex_action=pad(state.ex_action, 0, 0),
        ex_time=pad(state.ex_time, 0, -1),
        ex_d2=pad(state.ex_d2, 0, 0.0),
        node_r2=pad(state.node_r2, 0, 0.0),
    )


# ----------------------------------------------------------------------------------------------- pure core
# All squared distances are sums over the d features in the same order, so a cached distance and a recomputed
# one agree exactly.
def _d2_nodes(points, nodes, valid):
    """Squared distances (..., C) from feature-major points (d, ...) to node slots; unused slots are +inf."""
    d2 = sum((points[k][..., None] - nodes[k]) ** 2 for k in range(points.shape[0]))
    return jnp.where(valid, d2, jnp.inf)


def _masked_mean(x, mask):
    """Mean of feature-major x (d, m) over columns where mask (m,); returns (mean (d,), count)."""
    n = jnp.sum(mask)
    total = jnp.sum(jnp.where(mask, x, 0.0), axis=1)
    return total / jnp.maximum(n, 1), n


def _insert_row(row, s, sn, a, t, d2):
    """Give one exemplar to a node's row (S (d, m), S' (d, m), A (m,), T (m,), D2 (m,)): an empty slot if any, else
    replace the oldest unless the newcomer is older still. Repeated insertion with this rule leaves the row holding
    the n_v newest of everything it was given (FIFO)."""
    rs, rn, ra, rt, rd = row
    empty = rt < 0
    has_empty = jnp.any(empty)
    slot = jnp.where(has_empty, ops.argmax(empty), ops.argmin(rt))
    keep = has_empty | (t > rt[slot])
    return (
        rs.at[:, slot].set(jnp.where(keep, s, rs[:, slot])),
        rn.at[:, slot].set(jnp.where(keep, sn, rn[:, slot])),
        ra.at[slot].set(jnp.where(keep, a, ra[slot])),
        rt.at[slot].set(jnp.where(keep, t, rt[slot])),
        rd.at[slot].set(jnp.where(keep, d2, rd[slot])),
    )


def _get_rows(st: IFIGEState, u):
    """Rows of node(s) u (scalar or (k,)) as an _insert_row tuple (leading k axis for a vector u)."""
    ex_s, ex_n = jnp.moveaxis(st.ex_s[:, u], 0, -2), jnp.moveaxis(st.ex_next[:, u], 0, -2)
    return ex_s, ex_n, st.ex_action[u], st.ex_time[u], st.ex_d2[u]


def _set_rows(st: IFIGEState, u, rows) -> IFIGEState:
    """Write rows back (u scalar, or (k,) with out-of-range entries dropped); in place under jit. The rows' radii
    are recomputed exactly."""
    rs, rn, ra, rt, rd = rows
    rs, rn = jnp.moveaxis(rs, -2, 0), jnp.moveaxis(rn, -2, 0)
    r2 = jnp.max(jnp.where(rt >= 0, rd, 0.0), axis=-1)
    return st.replace(
        node_r2=st.node_r2.at[u].set(r2, mode="drop"),
        ex_s=st.ex_s.at[:, u].set(rs, mode="drop"),
        ex_next=st.ex_next.at[:, u].set(rn, mode="drop"),
        ex_action=st.ex_action.at[u].set(ra, mode="drop"),
        ex_time=st.ex_time.at[u].set(rt, mode="drop"),
        ex_d2=st.ex_d2.at[u].set(rd, mode="drop"),
    )


def _move_node(st: IFIGEState, v, pos) -> IFIGEState:
    """Put node v at pos (d,), refreshing its cached exemplar distances and radius."""
    d2 = ops.sq_dist(st.ex_s[:, v], pos)
    r2 = jnp.max(jnp.where(st.ex_time[v] >= 0, d2, 0.0))
    return st.replace(
        nodes=st.nodes.at[:, v].set(pos), ex_d2=st.ex_d2.at[v].set(d2), node_r2=st.node_r2.at[v].set(r2)
    )


def _near_nodes(st: IFIGEState, x, r2, k: int):
    """Valid nodes u with |u − x|² <= r2 (scalar or (C,)), x itself always included: indices (k,) in increasing
    order padded with C, their mask (k,), and whether all of them fit in k."""
    c = st.valid.shape[0]
    iota = jnp.arange(c)
    hit = (_d2_nodes(st.nodes[:, x], st.nodes, st.valid) <= r2 * SLACK) | (iota == x)
    # top_k of -index picks the hits in increasing index order (measured: as fast as jnp.nonzero(size=k) here).
    score, idx = jax.lax.top_k(jnp.where(hit, -iota.astype(jnp.float32), -jnp.inf), max(1, min(k, c)))
    ok = score > -jnp.inf
    return jnp.where(ok, idx, c), ok, jnp.sum(hit) <= k


def _nearest(points, st: IFIGEState, idx, ok):
    """Nearest node (k,)-index among candidates idx/ok for feature-major points (d, m) and the squared distances
    (m, k); ties go to the lower node index (idx is increasing), as a full argmin does."""
    d2 = _d2_nodes(points, st.nodes[:, jnp.minimum(idx, st.valid.shape[0] - 1)], ok)
    return ops.argmin(d2, axis=-1), d2


def _when(pred, fn, st):
    """fn(st) if pred else st (any pytree), as a while loop of at most one iteration. `lax.cond` on CPU gives its
    result a fresh buffer, so the untaken identity branch copies the whole state every step (measured: 2-3x slower
    per transition at 512 nodes); a while loop updates its carry in place."""
    return jax.lax.while_loop(lambda c: c[0], lambda c: (jnp.asarray(False), fn(c[1])), (pred, st))[1]


def _settle(st: IFIGEState, x, active, near: int) -> IFIGEState:
    """Hand every exemplar to its nearest node after node x alone changed position (or was added); a no-op when
    `active` is False.

    Only x's exemplars can leave for another node (OUT) and exemplars of other nodes can only come to x (IN).
    Each node ends up holding the n_v newest exemplars it is nearest to: x's leavers are set aside, x takes in its
    newcomers, then the leavers go to their new nodes. The loops carry only single rows, never the big state arrays.

    Both searches are local. An exemplar e of x can only go to a node u with d(e, u) <= d(e, x) <= r_x, so
    d(u, x) <= 2 r_x (triangle inequality); an exemplar of u can only come to x if d(u, x) <= 2 r_u (r = a node's
    cached exemplar radius, `node_r2`). So only the nodes within 2 max(r_x, r_u) of x are searched: 10-25 of
    ~400 on the multi-valley. A step with more than `near` of them runs the same code over every node.
    """
    c = st.valid.shape[0]
    idx, ok, fits = _near_nodes(st, x, 4.0 * jnp.maximum(st.node_r2[x], st.node_r2), near)
    st = _when(fits, lambda st: _settle_among(st, x, active, idx, ok), st)
    return _when(~fits, lambda st: _settle_among(st, x, active, jnp.arange(c), st.valid), st)


def _settle_among(st: IFIGEState, x, active, idx, ok) -> IFIGEState:
    """`_settle` with the search restricted to the nodes idx (k,) where ok (k,) (increasing, x among them)."""
    c = st.valid.shape[0]
    row = _get_rows(st, x)
    row_s, _, _, row_t, _ = row
    # OUT: x's exemplars whose nearest node is now another one (ties go to the lower index, as argmin does).
    col, d2_row = _nearest(jnp.moveaxis(row_s, -2, 0), st, idx, ok)  # (m,), (m, k)
    nn_row = idx[col]
    d2_leaver = jnp.take_along_axis(d2_row, col[:, None], axis=1)[:, 0]  # (m,) distance to the new node
    out = active & (row_t >= 0) & (nn_row != x)

    # IN: exemplars of the candidate nodes that x is now nearer to than their own node.
    safe = jnp.minimum(idx, c - 1)
    d2_x = ops.sq_dist(st.ex_s[:, safe], st.nodes[:, x])  # (k, m)
    ex_d2, ex_t = st.ex_d2[safe], st.ex_time[safe]
    owner = idx[:, None]
    closer = (d2_x < ex_d2) | ((d2_x == ex_d2) & (x < owner))
    incoming = active & ok[:, None] & (ex_t >= 0) & closer & (owner != x)
    # Most steps move nothing: skip the hand-over then (measured: about 2x faster on CPU than running it masked).
    moved = jnp.any(out) | jnp.any(incoming)
    return _when(moved, lambda st: _hand_over(st, x, row, nn_row, d2_leaver, out, idx, d2_x, incoming), st)


def _newest(scores, n, m):
    """Flat indices of the min(n, m) largest scores, largest first (ties: lower index), as `lax.top_k` orders
    them; the rest of the (m,) result is 0. Repeated argmax: measured here, `top_k` over 12 800 entries took
    about 3 ms on CPU, a few argmax passes take microseconds, and a hand-over rarely has more than a few newcomers."""

    def pick(k, carry):
        sc, idx = carry
        j = ops.argmax(sc).astype(jnp.int32)
        return sc.at[j].set(-1), idx.at[k].set(j)

    return jax.lax.fori_loop(0, jnp.minimum(n, m), pick, (scores, jnp.zeros((m,), jnp.int32)))[1]


def _hand_over(st: IFIGEState, x, row, nn_row, d2_leaver, out, idx, d2_x, incoming) -> IFIGEState:
    """The moving part of `_settle` (same arguments as computed in `_settle_among`)."""
    c, m = st.ex_time.shape
    row_s, row_n, row_a, row_t, row_d2 = row
    safe = jnp.minimum(idx, c - 1)
    # Only the n_v newest newcomers can end up in x's row, so gather just those (`_newest`, no work when there are
    # none). No loop below reads a state array: XLA on CPU would copy the whole array on every step if one did.
    n_in = jnp.sum(incoming)
    ex_t = st.ex_time[safe]
    top = _newest(jnp.where(incoming, ex_t, -1).reshape(-1), n_in, m)
    tk, tj = top // m, top % m
    tu = safe[tk]
    cand = (st.ex_s[:, tu, tj], st.ex_next[:, tu, tj], st.ex_action[tu, tj], st.ex_time[tu, tj], d2_x[tk, tj])
    cand_ok = (jnp.arange(m) < n_in) & (cand[3] >= 0)

    def in_body(k, buf):
        new = _insert_row(buf, cand[0][:, k], cand[1][:, k], cand[2][k], cand[3][k], cand[4][k])
        return jax.tree.map(lambda a, b: jnp.where(cand_ok[k], a, b), new, buf)

    start = (row_s, row_n, row_a, jnp.where(out, -1, row_t), row_d2)
    new_row = jax.lax.fori_loop(0, jnp.minimum(n_in, m), in_body, start)
    # Newcomers leave their old nodes (whose radii stay upper bounds).
    st = st.replace(ex_time=st.ex_time.at[idx].set(jnp.where(incoming, -1, ex_t), mode="drop"))
    st = _set_rows(st, x, new_row)

    # OUT, continued: gather each leaver's target row once (the first leaver with that target holds the buffer).
    same = out[:, None] & out[None, :] & (nn_row[:, None] == nn_row[None, :])
    rep = ops.argmax(same, axis=1)  # for a leaver j: the first leaver with the same target
    targets = _get_rows(st, nn_row)  # (m, ...) one row per leaver

    def out_body(carry):
        bufs, mask = carry
        j = ops.argmax(mask)
        r = rep[j]
        one = jax.tree.map(lambda b: b[r], bufs)
        one = _insert_row(one, row_s[:, j], row_n[:, j], row_a[j], row_t[j], d2_leaver[j])
        bufs = jax.tree.map(lambda b, o: b.at[r].set(o), bufs, one)
        return bufs, mask.at[j].set(False)

    targets, _ = jax.lax.while_loop(lambda carry: jnp.any(carry[1]), out_body, (targets, out))
    holder = out & (rep == jnp.arange(m))
    return _set_rows(st, jnp.where(holder, nn_row, c), targets)


def _kmeans2(points, mask, c1, c2):
    """2-means of feature-major points (d, m) where mask, from centres c1, c2 (d,); KMEANS_ITERATIONS rounds."""

    def step(_, centres):
        c1, c2 = centres
        g1 = ops.sq_dist(points, c1) <= ops.sq_dist(points, c2)
        m1, n1 = _masked_mean(points, mask & g1)
        m2, n2 = _masked_mean(points, mask & ~g1)
        return jnp.where(n1 > 0, m1, c1), jnp.where(n2 > 0, m2, c2)

    return jax.lax.fori_loop(0, KMEANS_ITERATIONS, step, (c1, c2))


def _settle_and_split(st: IFIGEState, v, zeta, near: int) -> IFIGEState:
    """Settle v (just moved); then, if the farthest pair of S_v is farther apart than ζ, split v: the second
    2-means centre becomes a new node w (settle w), then v moves to the first (settle v), so that every exemplar,
    S_v's included, ends at its nearest node (docs/graph.md). A full graph cannot split: it sets `overflow`
    instead (the host object then retries with more capacity).

    The (up to) three settles are rounds of one loop, so the settle code is compiled once, not three times
    (measured: compile time 5.3 -> 3.8 s per capacity bucket)."""
    c, m = st.ex_time.shape

    def plan(carry):  # after round 0: the split test
        st, n, w, c1 = carry
        s_v, mask = st.ex_s[:, v], st.ex_time[v] >= 0  # (d, m), (m,)
        pair_d2 = sum((s_v[k][:, None] - s_v[k][None, :]) ** 2 for k in range(s_v.shape[0]))
        pair_d2 = jnp.where(mask[:, None] & mask[None, :], pair_d2, -1.0)
        flat = ops.argmax(pair_d2)
        i, j = flat // m, flat % m
        need = pair_d2[i, j] > zeta**2
        # Seed the first centre (which keeps v's slot) with the older exemplar of the pair: independent of slots.
        older_first = st.ex_time[v, i] <= st.ex_time[v, j]
        i, j = jnp.where(older_first, i, j), jnp.where(older_first, j, i)
        full = st.n_nodes >= c
        st = st.replace(overflow=st.overflow | (need & full))

        def split(carry):
            st, _, _, _ = carry
            c1, c2 = _kmeans2(s_v, mask, s_v[:, i], s_v[:, j])
            w = st.n_nodes
            st = st.replace(
                nodes=st.nodes.at[:, w].set(c2),
                valid=st.valid.at[w].set(True),
                n_nodes=w + 1,
                node_r2=st.node_r2.at[w].set(0.0),  # w holds no exemplars yet
            )
            return st, jnp.asarray(3, jnp.int32), w, c1

        return _when(need & ~full, split, (st, n, w, c1))

    def body(carry):
        st, k, n, w, c1 = carry
        st = _when(k == 2, lambda st: _move_node(st, v, c1), st)
        st = _settle(st, jnp.where(k == 1, w, v), jnp.asarray(True), near)
        st, n, w, c1 = _when(k == 0, plan, (st, n, w, c1))
        return st, k + 1, n, w, c1

    one, zero = jnp.asarray(1, jnp.int32), jnp.asarray(0, jnp.int32)
    start = (st, zero, one, jnp.asarray(v, jnp.int32), jnp.zeros_like(st.nodes[:, 0]))
    return jax.lax.while_loop(lambda carry: carry[1] < carry[2], body, start)[0]


def _transition(st: IFIGEState, s, a, sn, alpha, zeta, near: int = NEAR) -> IFIGEState:
    """Process one transition (steps 1-4 of the module docstring); s, sn (d,); requires n_nodes >= 1."""
    t = st.step
    d2_s = _d2_nodes(s, st.nodes, st.valid)  # (C,)
    v = ops.argmin(d2_s).astype(jnp.int32)
    st = _set_rows(st, v, _insert_row(_get_rows(st, v), s, sn, a, t, d2_s[v]))

    # Forces of Alg. 1 lines 5-9 with T = T_v.
    vpos = st.nodes[:, v]
    S, SN = st.ex_s[:, v], st.ex_next[:, v]  # (d, m)
    mask = st.ex_time[v] >= 0
    mean_s, n_s = _masked_mean(S, mask)
    # NN_V(s') for each s' of T_v, among the nodes within 2 max|s' − v| of v: no nearer node can lie farther out.
    reach2 = jnp.max(jnp.where(mask, ops.sq_dist(SN, vpos), 0.0))
    idx, ok, fits = _near_nodes(st, v, 4.0 * reach2, near)
    nn_next = idx[_nearest(SN, st, idx, ok)[0]]
    nn_next = _when(~fits, lambda _: ops.argmin(_d2_nodes(SN, st.nodes, st.valid), axis=-1), nn_next)  # (m,)
    mean_out, n_out = _masked_mean(st.nodes[:, nn_next] - SN + S, mask)
    # Incoming: transitions of T_v whose s' is nearest to v; NN_V(s) = v for every s in S_v (the invariant).
    mean_in, n_in = _masked_mean(vpos[:, None] - S + SN, mask & (nn_next == v))
    f_s = jnp.where(n_s > 0, mean_s - vpos, 0.0)
    target_g = jnp.where(
        (n_out > 0) & (n_in > 0), 0.5 * (mean_out + mean_in), jnp.where(n_out > 0, mean_out, mean_in)
    )
    f_g = jnp.where((n_out > 0) | (n_in > 0), target_g - vpos, 0.0)
    new_v = vpos + alpha * 0.5 * (f_s + f_g)
    st = _move_node(st, v, new_v)

    st = _settle_and_split(st, v, zeta, near)
    return st.replace(step=t + 1)


@functools.partial(jax.jit, static_argnames=("alpha", "zeta", "near"))
def ifige_update(state: IFIGEState, states, actions, next_states, n_valid=None, *, alpha=0.25, zeta=0.3, near=NEAR):
    """Process a chunk (T, d), (T,), (T, d) strictly in order; only the first `n_valid` (default T) are used,
    so that a short chunk can be padded to a compiled length. `near`: candidate nodes of the local searches (any
    value gives the same result; 0 always searches every node).

    Pure and jitted; it cannot raise: check `state.overflow` afterwards (see the module docstring).
    """
    if n_valid is None:
        n_valid = states.shape[0]

    def body(i, st):
        return _transition(st, states[i], actions[i], next_states[i], alpha, zeta, near)

    return jax.lax.fori_loop(0, n_valid, body, state)


@functools.partial(jax.jit, static_argnames=("alpha", "zeta", "near"))
def ifige_update_batch(states_batch: IFIGEState, states, actions, next_states, *, alpha=0.25, zeta=0.3, near=NEAR):
    """`ifige_update` vmapped over a leading seed axis: state pytree (B, ...), chunk (B, T, d), (B, T), (B, T, d).

    All seeds share one capacity and chunk length; grow the capacity with
    `jax.vmap(functools.partial(grow_capacity, capacity=c))(states_batch)` and check `states_batch.overflow`.
    """

    def one(st, s, a, sn):
        def body(st, x):
            return _transition(st, *x, alpha, zeta, near), None

        return jax.lax.scan(body, st, (s, a, sn))[0]

    return jax.vmap(one)(states_batch, states, actions, next_states)


def _radii(ex_time, ex_d2) -> np.ndarray:
    """Exact `node_r2` (n,) from saved rows (n, m): the largest cached exemplar distance of each node."""
    return np.max(np.where(np.asarray(ex_time) >= 0, np.asarray(ex_d2, np.float32), 0.0), axis=1).astype(np.float32)


# ----------------------------------------------------------------------------------------------- host object
def _round_capacity(n: int, limit: int) -> int:
    c = MIN_BUCKET
    while c < n:
        c *= 2
    return min(c, limit)


class IFIGE:
    """One incremental transition graph (host object; one per seed).

    dim: state dimension (scaled [0, 1] states). capacity: the most nodes the graph may ever have; reaching it
    raises `IFIGECapacityError` (the graph is left as it was before the failing `update`). Internally arrays are
    sized to a power-of-two bucket >= MIN_BUCKET that doubles as the graph grows, so cost follows the node count.
    n_actions: number of discrete actions (per-action edge counts); pass actions=None for action-free data.
    """

    def __init__(
        self,
        dim: int,
        alpha: float = IFIGEConfig.alpha,
        zeta: float = IFIGEConfig.zeta,
        n_exemplars: int = IFIGEConfig.n_exemplars,
        capacity: int = 4096,
        n_actions: int = 4,
        start_state=None,
    ):
        if not isinstance(dim, int | np.integer) or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        if not isinstance(capacity, int | np.integer) or capacity < 1:
            raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
        if not isinstance(n_actions, int | np.integer) or n_actions < 1:
            raise ValueError(f"n_actions must be a positive integer, got {n_actions!r}")
        # numbers as Python floats and ints (numpy ones from a saved graph); anything else (a bool, a string, a
        # float n_exemplars) reaches the config's checks as given
        real = lambda v: float(v) if isinstance(v, int | float | np.number) and not isinstance(v, bool) else v  # noqa: E731
        self.config = IFIGEConfig(alpha=real(alpha), zeta=real(zeta),
                                  n_exemplars=int(n_exemplars) if isinstance(n_exemplars, np.integer) else n_exemplars)
        self.dim = int(dim)
        self.capacity = int(capacity)
        self.n_actions = int(n_actions)
        self._state = None  # created by the first update (V = {s_0}, the first transition's s) or here
        if start_state is not None:
            self._start(self._check_states(np.asarray(start_state)[None], "start_state")[0])

    def _start(self, s0: np.ndarray) -> None:
        self._state = init_state(s0, _round_capacity(1, self.capacity), self.config.n_exemplars)

    # ------------------------------------------------------------------ input checks
    def _check_states(self, x: np.ndarray, name: str) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"{name} must have shape (T, {self.dim}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} contains NaN or infinite values")
        return x

    # ------------------------------------------------------------------ updates
    @property
    def state(self) -> IFIGEState:
        """The pure core's state (a pytree; for `ifige_update` or saving)."""
        return self._state

    def update(self, states, actions, next_states) -> IFIGE:
        """Process a chunk of transitions (T, dim), (T,), (T, dim) in order (same result as one at a time)."""
        states = self._check_states(states, "states")
        next_states = self._check_states(next_states, "next_states")
        n = states.shape[0]
        if next_states.shape[0] != n:
            raise ValueError(f"states and next_states differ in length: {n} vs {next_states.shape[0]}")
        if actions is None:
            actions = np.zeros(n, np.int32)
        actions = np.asarray(actions)
        if actions.shape != (n,):
            raise ValueError(f"actions must have shape ({n},), got {actions.shape}")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be integers, got dtype {actions.dtype}")
        if n and (actions.min() < 0 or actions.max() >= self.n_actions):
            raise ValueError(f"actions must lie in [0, {self.n_actions}), got range [{actions.min()}, {actions.max()}]")
        actions = actions.astype(np.int32)

        if n == 0:
            return self
        if self._state is None:
            self._start(states[0])
        before = self._state
        st = before
        alpha, zeta = self.config.alpha, self.config.zeta
        for lo in range(0, n, BLOCK):
            hi = min(lo + BLOCK, n)
            pad = BLOCK - (hi - lo)
            blk_s = np.pad(states[lo:hi], ((0, pad), (0, 0)))
            blk_n = np.pad(next_states[lo:hi], ((0, pad), (0, 0)))
            blk_a = np.pad(actions[lo:hi], (0, pad))
            n_valid = np.int32(hi - lo)
            # Keep GROW_MARGIN slots free so that overflow retries (which redo the block) stay rare.
            want = _round_capacity(int(st.n_nodes) + GROW_MARGIN, self.capacity)
            if want > st.capacity:
                st = grow_capacity(st, want)
            while True:
                new = ifige_update(st, blk_s, blk_a, blk_n, n_valid, alpha=alpha, zeta=zeta)
                if not bool(new.overflow):
                    break
                if st.capacity >= self.capacity:
                    self._state = before  # nothing of this chunk is committed
                    raise IFIGECapacityError(
                        f"IFIGE needs more than capacity={self.capacity} nodes (after "
                        f"{int(before.step)} committed transitions); the graph is unchanged by this update. "
                        f"Create the IFIGE with a larger capacity."
                    )
                st = grow_capacity(st, min(2 * st.capacity, self.capacity))
            st = new
        self._state = st
        return self

    # ------------------------------------------------------------------ views
    @property
    def n_nodes(self) -> int:
        return 0 if self._state is None else int(self._state.n_nodes)

    @property
    def n_transitions(self) -> int:
        return 0 if self._state is None else int(self._state.step)

    @property
    def nodes(self) -> np.ndarray:
        """(n, dim) float64 node positions."""
        if self._state is None:
            return np.zeros((0, self.dim))
        return np.asarray(self._state.nodes)[:, : self.n_nodes].T.astype(np.float64)

    def _exemplar_rows(self, i: int):
        if not 0 <= i < self.n_nodes:
            raise IndexError(f"node index {i} out of range for {self.n_nodes} nodes")
        t = np.asarray(self._state.ex_time)[i]
        order = np.argsort(t, kind="stable")
        return order[t[order] >= 0]

    def exemplars(self, i: int) -> np.ndarray:
        """Node i's exemplar states S_i as an (m_i, dim) float64 array, oldest first."""
        rows = self._exemplar_rows(i)
        return np.asarray(self._state.ex_s)[:, i].T.astype(np.float64)[rows]

    def exemplar_transitions(self, i: int):
        """Node i's exemplar transitions T_i as (states (m_i, dim), actions (m_i,), next_states (m_i, dim))."""
        rows = self._exemplar_rows(i)
        return (
            np.asarray(self._state.ex_s)[:, i].T.astype(np.float64)[rows],
            np.asarray(self._state.ex_action)[i][rows],
            np.asarray(self._state.ex_next)[:, i].T.astype(np.float64)[rows],
        )

    def transition_graph(self) -> TransitionGraph:
        """Edges v -> NN_{V∖{v}}(s') for every exemplar transition (s, a, s') of every node v (§3.2.1)."""
        n = self.n_nodes
        if n < 2:  # V∖{v} is empty: no edges
            empty = np.zeros(0, np.int64)
            return TransitionGraph.from_edges(self.nodes, empty, empty, empty, self.n_actions)
        nodes32 = np.asarray(self._state.nodes)[:, :n].T
        t = np.asarray(self._state.ex_time)[:n]
        src, slot = np.nonzero(t >= 0)
        nxt = np.asarray(self._state.ex_next)[:, :n].transpose(1, 2, 0)[src, slot]
        act = np.asarray(self._state.ex_action)[:n][src, slot]
        # The two nearest nodes of each s' (a k-d tree: ~50x faster than a dense search at 500 nodes); the nearest
        # one that is not v itself is the edge's end.
        _, nn2 = cKDTree(nodes32.astype(np.float64)).query(nxt.astype(np.float64), k=2)
        dst = np.where(nn2[:, 0] == src, nn2[:, 1], nn2[:, 0]).astype(np.int64)
        return TransitionGraph.from_edges(self.nodes, src, dst, act, self.n_actions)

    # ------------------------------------------------------------------ persistence
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The whole state as plain numpy arrays (round-trips through `from_arrays`)."""
        n = self.n_nodes
        st = self._state if self._state is not None else init_state(np.zeros(self.dim), 1, self.config.n_exemplars)
        # To numpy first, then slice: slicing the device arrays to a new n each time compiled a slice per call
        # (measured: 0.27 s per graph, 10 s of a 50 000-step development run with snapshots).
        st = jax.device_get(st)
        return {
            "dim": np.asarray(self.dim),
            "alpha": np.asarray(self.config.alpha),
            "zeta": np.asarray(self.config.zeta),
            "n_exemplars": np.asarray(self.config.n_exemplars),
            "capacity": np.asarray(self.capacity),
            "n_actions": np.asarray(self.n_actions),
            "step": np.asarray(st.step),
            "nodes": np.asarray(st.nodes)[:, :n].T,  # (n, dim)
            "ex_s": np.asarray(st.ex_s)[:, :n].transpose(1, 2, 0),  # (n, n_v, dim)
            "ex_next": np.asarray(st.ex_next)[:, :n].transpose(1, 2, 0),
            "ex_action": np.asarray(st.ex_action)[:n],
            "ex_time": np.asarray(st.ex_time)[:n],
            "ex_d2": np.asarray(st.ex_d2)[:n],
        }

    def checkpoint_arrays(self) -> dict[str, np.ndarray]:
        """`to_arrays` plus what makes a graph read back with `from_arrays` continue bit for bit: `node_r2` (n,), the
        nodes' cached radii (upper bounds after hand-overs, which `from_arrays` otherwise recomputes exactly), and
        `bucket` (), the node slots of its arrays."""
        out = self.to_arrays()
        if self._state is not None:
            out["node_r2"] = np.asarray(jax.device_get(self._state.node_r2))[: self.n_nodes]
            out["bucket"] = np.asarray(self._state.capacity)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict) -> IFIGE:
        """The graph `to_arrays` or `checkpoint_arrays` wrote (with their `node_r2` and `bucket` where given)."""
        g = cls(
            int(arrays["dim"]),
            alpha=float(arrays["alpha"]),
            zeta=float(arrays["zeta"]),
            n_exemplars=int(arrays["n_exemplars"]),
            capacity=int(arrays["capacity"]),
            n_actions=int(arrays["n_actions"]),
        )
        nodes = np.asarray(arrays["nodes"], np.float32)
        n = nodes.shape[0]
        if nodes.ndim != 2 or nodes.shape[1] != g.dim or n > g.capacity:
            raise ValueError(f"nodes must have shape (n <= {g.capacity}, {g.dim}), got {nodes.shape}")
        if n == 0:
            return g
        bucket = int(arrays["bucket"]) if "bucket" in arrays else _round_capacity(n, g.capacity)
        if not n <= bucket <= g.capacity:
            raise ValueError(f"bucket must lie in [{n}, {g.capacity}] for {n} nodes, got {bucket}")
        r2 = np.asarray(arrays["node_r2"], np.float32) if "node_r2" in arrays else _radii(arrays["ex_time"],
                                                                                           arrays["ex_d2"])
        st = init_state(nodes[0], bucket, g.config.n_exemplars)
        g._state = st.replace(
            nodes=st.nodes.at[:, :n].set(nodes.T),
            valid=st.valid.at[:n].set(True),
            n_nodes=jnp.asarray(n, jnp.int32),
            ex_s=st.ex_s.at[:, :n].set(np.asarray(arrays["ex_s"], np.float32).transpose(2, 0, 1)),
            ex_next=st.ex_next.at[:, :n].set(np.asarray(arrays["ex_next"], np.float32).transpose(2, 0, 1)),
            ex_action=st.ex_action.at[:n].set(np.asarray(arrays["ex_action"], np.int32)),
            ex_time=st.ex_time.at[:n].set(np.asarray(arrays["ex_time"], np.int32)),
            ex_d2=st.ex_d2.at[:n].set(np.asarray(arrays["ex_d2"], np.float32)),
            node_r2=st.node_r2.at[:n].set(r2),
            step=jnp.asarray(int(arrays["step"]), jnp.int32),
        )
        return g

    def save(self, path: str | os.PathLike) -> None:
        """Write the state to an .npz file (plain arrays; written to a temporary name, then renamed)."""
        path = os.fspath(path)
        tmp = path + ".tmp.npz"
        np.savez(tmp, **self.to_arrays())
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> IFIGE:
        with np.load(os.fspath(path), allow_pickle=False) as f:
            return cls.from_arrays({k: f[k] for k in f.files})
