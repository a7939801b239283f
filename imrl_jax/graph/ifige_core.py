"""The pure core of IFIGE (paper §3.2.1; the host object and the decisions: `imrl_jax.graph.ifige`, docs/graph.md).

Fixed-capacity arrays, jittable and vmappable: `IFIGEState` (a `flax.struct.dataclass`), `init_state`,
`grow_capacity`, `ifige_update` (one `lax.scan` over a chunk of transitions, strictly in order) and
`ifige_update_batch` (the same, vmapped over a leading seed axis). The semantics of one transition are in the
docstring of `imrl_jax.graph.ifige`. The core cannot raise: a split needed with every slot taken sets `overflow`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax import ops

KMEANS_ITERATIONS = 10  # at most 10 iterations of the 2-means split [D] (docs/graph.md)
NEAR = 48  # candidate nodes of a local search; more and the full search runs (2-8 % of nodes at 150 000 steps)
SLACK = 1.0 + 1e-4  # widens the candidate test so that float rounding cannot drop a node the exact bound admits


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
