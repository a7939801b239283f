"""Batch FIGE (Alg. 1): node movement on clustered data, empirical edge weights, zero force for empty sets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.graph.fige import farthest_point_init, fige, fige_forces

MEANS = np.array([[0.2, 0.2], [0.8, 0.2], [0.2, 0.8], [0.8, 0.8]])


def clustered(n_per=200, seed=0):
    """Four tight clusters; transitions stay inside their cluster, except every 10th, which jumps to the next."""
    rng = np.random.default_rng(seed)
    label = np.repeat(np.arange(4), n_per)
    s = MEANS[label] + rng.normal(0, 0.03, (4 * n_per, 2))
    nxt_label = np.where(np.arange(4 * n_per) % 10 == 0, (label + 1) % 4, label)
    sn = MEANS[nxt_label] + rng.normal(0, 0.03, (4 * n_per, 2))
    a = rng.integers(0, 3, 4 * n_per)
    return s.astype(np.float32), a, sn.astype(np.float32)


def nearest(x, nodes):
    return np.argmin(np.sum((x[:, None] - nodes[None]) ** 2, -1), 1)


def test_nodes_move_to_cluster_means():
    s, a, sn = clustered()
    init = np.asarray(farthest_point_init(jnp.asarray(s.T), 4, jax.random.PRNGKey(1))).T
    g = fige(s, a, sn, n_nodes=4, n_iterations=30, key=jax.random.PRNGKey(1))
    err_before = np.linalg.norm(init[:, None] - MEANS[None], axis=-1).min(1)
    err_after = np.linalg.norm(g.nodes[:, None] - MEANS[None], axis=-1).min(1)
    assert sorted(nearest(g.nodes, MEANS)) == [0, 1, 2, 3]  # one node per cluster
    assert np.all(err_after < 0.25 * err_before)
    assert np.all(err_after < 0.02)


def test_edge_weights_are_empirical_frequencies():
    s, a, sn = clustered(n_per=50, seed=2)
    g = fige(s, a, sn, n_nodes=6, n_iterations=5, key=jax.random.PRNGKey(0), n_actions=3)
    src, dst = nearest(s, g.nodes), nearest(sn, g.nodes)
    for act in range(3):
        n = np.zeros((6, 6))
        np.add.at(n, (src[a == act], dst[a == act]), 1)
        np.testing.assert_array_equal(g.action_counts[act].toarray(), n)
        rows = n.sum(1, keepdims=True)
        w = np.divide(n, rows, out=np.zeros_like(n), where=rows > 0)
        np.testing.assert_allclose(g.action_weights(act).toarray(), w, atol=1e-12)
    assert g.counts.sum() == len(s)


def test_empty_sets_give_zero_force():
    s = np.array([[0.0, 0.0], [0.1, 0.0]], np.float32)
    sn = np.array([[0.1, 0.0], [0.1, 0.1]], np.float32)
    nodes = np.array([[0.0, 0.0], [0.1, 0.05], [5.0, 5.0]], np.float32)  # node 2 is nobody's nearest node
    f_s, f_g = (np.asarray(f).T for f in fige_forces(jnp.asarray(nodes.T), jnp.asarray(s.T), jnp.asarray(sn.T)))
    np.testing.assert_array_equal(f_s[2], 0.0)
    np.testing.assert_array_equal(f_g[2], 0.0)
    # Node 0: S = {s0}; outgoing s0 -> s'0 = (0.1, 0) nearest node 1; no transition ends at node 0, so F_G uses the
    # outgoing mean alone: NN(s') - s' + s - v.
    np.testing.assert_allclose(f_s[0], s[0] - nodes[0], atol=1e-7)
    np.testing.assert_allclose(f_g[0], nodes[1] - sn[0] + s[0] - nodes[0], atol=1e-7)
    # Node 1: S = {s1}; outgoing s1 -> (0.1, 0.1) nearest node 1; incoming: s0 -> node 1 and s1 -> node 1.
    out = nodes[1] - sn[1] + s[1]
    inc = np.mean([nodes[0] - s[0] + sn[0], nodes[1] - s[1] + sn[1]], axis=0)
    np.testing.assert_allclose(f_g[1], 0.5 * (out + inc) - nodes[1], atol=1e-7)


def test_farthest_point_init_is_greedy():
    rng = np.random.default_rng(0)
    x = rng.random((100, 3)).astype(np.float32)
    chosen = np.asarray(farthest_point_init(jnp.asarray(x.T), 5, jax.random.PRNGKey(3))).T
    first = int(jax.random.randint(jax.random.PRNGKey(3), (), 0, 100))
    want = [first]
    for _ in range(4):
        d = np.min(np.sum((x[:, None] - x[want][None]) ** 2, -1), 1)
        want.append(int(np.argmax(d)))
    np.testing.assert_allclose(chosen, x[want])


def test_bad_input():
    s, a, sn = clustered(n_per=5)
    with pytest.raises(ValueError, match="n_nodes"):
        fige(s, a, sn, n_nodes=100, n_iterations=3)
    with pytest.raises(ValueError, match="NaN"):
        fige(np.full_like(s, np.nan), a, sn, n_nodes=2, n_iterations=3)
