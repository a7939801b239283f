"""IFIGE against an independent one-transition-at-a-time numpy reference, plus its invariants and persistence."""

import functools

import jax
import numpy as np
import pytest

from imrl_jax.graph.ifige import IFIGE, IFIGECapacityError, grow_capacity, ifige_update, ifige_update_batch, init_state

ALPHA, ZETA, NV = 0.25, 0.2, 6


class RefIFIGE:
    """Plain float64 IFIGE with the decisions of docs/graph.md / ifige.py: after every change of a node every
    exemplar is regrouped to its nearest node and each node keeps its n_v newest; a split adds the second 2-means
    centre first, then moves v to the first one (regrouping after each)."""

    def __init__(self, s0, alpha, zeta, nv):
        self.nodes = [np.asarray(s0, np.float64)]
        self.ex = [[]]  # per node: list of (time, s, a, s')
        self.alpha, self.zeta, self.nv, self.t = alpha, zeta, nv, 0
        self.split_steps = []

    def nn(self, x, exclude=None):
        d = [np.sum((x - v) ** 2) if i != exclude else np.inf for i, v in enumerate(self.nodes)]
        return int(np.argmin(d))

    def regroup(self):
        pool = [e for ex in self.ex for e in ex]
        self.ex = [[] for _ in self.nodes]
        for e in pool:
            self.ex[self.nn(e[1])].append(e)
        self.ex = [sorted(ex, key=lambda e: e[0])[-self.nv :] for ex in self.ex]

    def step(self, s, a, sn):
        s, sn = np.asarray(s, np.float64), np.asarray(sn, np.float64)
        v = self.nn(s)
        self.ex[v].append((self.t, s, int(a), sn))
        self.ex[v] = sorted(self.ex[v], key=lambda e: e[0])[-self.nv :]
        pos = self.nodes[v]
        S = np.array([e[1] for e in self.ex[v]])
        SN = np.array([e[3] for e in self.ex[v]])
        f_s = S.mean(0) - pos
        nxt = [self.nn(x) for x in SN]
        out = np.mean([self.nodes[u] - x + y for u, x, y in zip(nxt, SN, S, strict=True)], axis=0)
        ins = [pos - y + x for u, x, y in zip(nxt, SN, S, strict=True) if u == v]
        target = 0.5 * (out + np.mean(ins, axis=0)) if ins else out
        self.nodes[v] = pos + self.alpha * 0.5 * (f_s + target - pos)
        self.regroup()
        ex = sorted(self.ex[v], key=lambda e: e[0])
        S = np.array([e[1] for e in ex])
        D = np.sum((S[:, None] - S[None]) ** 2, axis=-1)
        i, j = np.unravel_index(np.argmax(D), D.shape)
        if np.sqrt(D[i, j]) > self.zeta:
            c1, c2 = S[min(i, j)], S[max(i, j)]  # the older exemplar seeds the first centre
            for _ in range(10):
                g1 = np.sum((S - c1) ** 2, 1) <= np.sum((S - c2) ** 2, 1)
                c1 = S[g1].mean(0) if g1.any() else c1
                c2 = S[~g1].mean(0) if (~g1).any() else c2
            self.nodes.append(c2)
            self.ex.append([])
            self.regroup()
            self.nodes[v] = c1
            self.regroup()
            self.split_steps.append(self.t)
        self.t += 1


def walk(n, dim=3, seed=0, step=0.03):
    """A random walk in [0, 1]^dim (reflecting), with random actions in 0..3."""
    rng = np.random.default_rng(seed)
    x = np.empty((n + 1, dim), np.float32)
    x[0] = 0.5
    for t in range(n):
        y = x[t] + rng.normal(0, step, dim)
        x[t + 1] = np.abs(1 - np.abs(1 - np.abs(y)))  # reflect into [0, 1]
    return x[:-1], rng.integers(0, 4, n).astype(np.int32), x[1:]


def check_invariants(g: IFIGE):
    nodes = g.nodes
    for i in range(g.n_nodes):
        ex = g.exemplars(i)
        assert ex.shape[0] <= NV
        if len(ex):
            d = np.sum((ex[:, None, :] - nodes[None]) ** 2, axis=-1)
            np.testing.assert_array_equal(np.argmin(d, axis=1), i)  # each exemplar belongs to its nearest node
            # The cached radius bounds the exemplars' distances (the local searches rely on it).
            assert np.sum((ex - nodes[i]) ** 2, axis=1).max() <= float(g.state.node_r2[i]) * (1 + 1e-5) + 1e-12


@pytest.fixture(scope="module")
def data():
    return walk(300)


@pytest.fixture(scope="module")
def one_by_one(data):
    s, a, sn = data
    g = IFIGE(3, alpha=ALPHA, zeta=ZETA, n_exemplars=NV, capacity=256)
    counts = []
    for t in range(len(s)):
        g.update(s[t : t + 1], a[t : t + 1], sn[t : t + 1])
        counts.append(g.n_nodes)
        if t % 50 == 0:
            check_invariants(g)
    return g, np.array(counts)


def test_matches_reference_step_by_step(data, one_by_one):
    s, a, sn = data
    g, counts = one_by_one
    ref = RefIFIGE(s[0], ALPHA, ZETA, NV)
    ref_counts = []
    for t in range(len(s)):
        ref.step(s[t], a[t], sn[t])
        ref_counts.append(len(ref.nodes))
    assert len(ref.split_steps) >= 5, "test data must exercise splits"
    # A node splits exactly when the reference (farthest pair > ζ) does.
    np.testing.assert_array_equal(counts, ref_counts)
    np.testing.assert_allclose(g.nodes, np.array(ref.nodes), atol=1e-4)
    for i in range(g.n_nodes):
        ex = g.exemplars(i)
        ref_ex = np.array([e[1] for e in ref.ex[i]]).reshape(-1, 3)
        # Same exemplars, in the same FIFO order (oldest first).
        assert ex.shape == ref_ex.shape
        np.testing.assert_allclose(ex, ref_ex, atol=1e-6)
        _, acts, nxt = g.exemplar_transitions(i)
        np.testing.assert_array_equal(acts, [e[2] for e in ref.ex[i]])
        np.testing.assert_allclose(nxt, np.array([e[3] for e in ref.ex[i]]).reshape(-1, 3), atol=1e-6)


def test_chunked_equals_one_by_one(data, one_by_one):
    s, a, sn = data
    g1, _ = one_by_one
    g2 = IFIGE(3, alpha=ALPHA, zeta=ZETA, n_exemplars=NV, capacity=256)
    for lo, hi in [(0, 7), (7, 100), (100, 101), (101, 300)]:
        g2.update(s[lo:hi], a[lo:hi], sn[lo:hi])
        check_invariants(g2)
    for k, v in g1.to_arrays().items():
        np.testing.assert_array_equal(g2.to_arrays()[k], v, err_msg=k)


def test_fifo_keeps_newest_exemplars():
    s, a, sn = walk(40, seed=3, step=0.001)
    g = IFIGE(3, zeta=10.0, n_exemplars=NV)  # one node, no split
    g.update(s, a, sn)
    assert g.n_nodes == 1
    np.testing.assert_allclose(g.exemplars(0), s[-NV:], atol=0)
    _, acts, nxt = g.exemplar_transitions(0)
    np.testing.assert_array_equal(acts, a[-NV:])
    np.testing.assert_allclose(nxt, sn[-NV:], atol=0)


def test_transition_graph_edges_go_to_nearest_other_node(one_by_one):
    g, _ = one_by_one
    tg = g.transition_graph()
    nodes = g.nodes
    want = np.zeros((g.n_nodes, g.n_nodes))
    want_a = np.zeros((4, g.n_nodes, g.n_nodes))
    for v in range(g.n_nodes):
        _, acts, nxt = g.exemplar_transitions(v)
        for a, x in zip(acts, nxt, strict=True):
            d = np.sum((nodes - x) ** 2, axis=1)
            d[v] = np.inf
            want[v, np.argmin(d)] += 1
            want_a[a, v, np.argmin(d)] += 1
    np.testing.assert_array_equal(tg.counts.toarray(), want)
    for a in range(4):
        np.testing.assert_array_equal(tg.action_counts[a].toarray(), want_a[a])
    rows = np.asarray(tg.weights.sum(axis=1)).ravel()
    np.testing.assert_allclose(rows[want.sum(1) > 0], 1.0)
    assert tg.n_nodes == g.n_nodes and np.all(np.diag(want) == 0)


def test_capacity_overflow_raises_and_leaves_graph_unchanged(data):
    s, a, sn = data
    g = IFIGE(3, alpha=ALPHA, zeta=ZETA, n_exemplars=NV, capacity=3)
    g.update(s[:5], a[:5], sn[:5])
    before = g.to_arrays()
    with pytest.raises(IFIGECapacityError, match="capacity=3"):
        g.update(s[5:], a[5:], sn[5:])
    for k, v in before.items():
        np.testing.assert_array_equal(g.to_arrays()[k], v, err_msg=k)


def test_save_load_continues_identically(tmp_path, data, one_by_one):
    s, a, sn = data
    g = IFIGE(3, alpha=ALPHA, zeta=ZETA, n_exemplars=NV, capacity=256)
    g.update(s[:120], a[:120], sn[:120])
    g.save(tmp_path / "g.npz")
    h = IFIGE.load(tmp_path / "g.npz")
    assert h.n_nodes == g.n_nodes and h.n_transitions == 120
    h.update(s[120:], a[120:], sn[120:])
    for k, v in one_by_one[0].to_arrays().items():
        np.testing.assert_array_equal(h.to_arrays()[k], v, err_msg=k)


def test_vmapped_update_equals_single_calls():
    chunks = [walk(150, seed=k, step=0.08) for k in range(2)]
    cap = 128
    singles = [
        ifige_update(init_state(c[0][0], cap, NV), *c, alpha=ALPHA, zeta=ZETA) for c in chunks
    ]
    batch0 = jax.vmap(lambda x: init_state(x, cap, NV))(np.stack([c[0][0] for c in chunks]))
    stacked = [np.stack(x) for x in zip(*chunks, strict=True)]
    batch = ifige_update_batch(batch0, *stacked, alpha=ALPHA, zeta=ZETA)
    for k, single in enumerate(singles):
        assert int(single.n_nodes) > 2
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(batch), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[k])
    grown = jax.vmap(functools.partial(grow_capacity, capacity=2 * cap))(batch)
    assert grown.nodes.shape == (2, 3, 2 * cap)


def test_bad_input_is_rejected():
    g = IFIGE(3)
    with pytest.raises(ValueError, match="shape"):
        g.update(np.zeros((4, 2)), np.zeros(4, int), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        g.update(np.full((4, 3), np.nan), np.zeros(4, int), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="actions"):
        g.update(np.zeros((4, 3)), np.full(4, 7), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="zeta"):
        IFIGE(3, zeta=-1.0)


def test_local_search_equals_full_search():
    """The candidate-node searches give bit-identical graphs to searching every node (near=0), also when the
    candidates often overflow the candidate buffer (near=3) and the full search takes over."""
    s, a, sn = walk(1500, seed=3, step=0.02)
    st = init_state(s[0], 256, NV)
    run = functools.partial(ifige_update, alpha=ALPHA, zeta=0.1)
    results = {near: run(st, s, a, sn, near=near) for near in (0, 3, 48)}
    assert int(results[0].n_nodes) > 60 and not bool(results[0].overflow)
    for near in (3, 48):
        for name in ("nodes", "ex_s", "ex_next", "ex_action", "ex_time", "ex_d2", "n_nodes"):
            got, want = np.asarray(getattr(results[near], name)), np.asarray(getattr(results[0], name))
            np.testing.assert_array_equal(got, want, err_msg=f"near={near}: {name}")


def test_growing_capacity_buckets_give_the_same_graph(monkeypatch, data, one_by_one):
    """Small buckets that double mid-block (the overflow retry) end in the same graph as one large bucket."""
    import imrl_jax.graph.ifige as ifige_module

    monkeypatch.setattr(ifige_module, "MIN_BUCKET", 4)
    monkeypatch.setattr(ifige_module, "GROW_MARGIN", 1)
    s, a, sn = data
    g = IFIGE(3, alpha=ALPHA, zeta=ZETA, n_exemplars=NV, capacity=256)
    g.update(s[:40], a[:40], sn[:40])
    first = g.state.capacity
    g.update(s[40:], a[40:], sn[40:])
    assert first < g.state.capacity < 256, (first, g.state.capacity)
    for k, v in one_by_one[0].to_arrays().items():
        np.testing.assert_array_equal(g.to_arrays()[k], v, err_msg=k)
