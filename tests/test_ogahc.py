"""OGAHC (docs/ogahc.md): small graphs with known answers, an independent brute-force reference, constraints
across invocations, and the multi-valley acceptance test."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import scipy.sparse as sp

from imrl_jax.graph.ogahc import (
    BOUNDARY_SHARE,
    DEFAULT_PSI,
    Partition,
    cluster_centres,
    cluster_counts,
    node_cluster,
    ogahc,
    relative_neighbours,
    relative_neighbours_by_distance,
    skills,
    wilson_upper,
)
from imrl_jax.graph.transition_graph import TransitionGraph


# --------------------------------------------------------------------------------------------------- helpers
def graph_from_counts(counts: np.ndarray, nodes: np.ndarray | None = None) -> TransitionGraph:
    counts = np.asarray(counts, dtype=np.float64)
    n = counts.shape[0]
    if nodes is None:
        nodes = np.random.default_rng(0).random((n, 2))
    c = sp.csr_matrix(counts)
    return TransitionGraph(nodes=np.asarray(nodes, dtype=np.float64), counts=c, action_counts=(c,))


def clique_counts(sizes, per_edge=1.0) -> np.ndarray:
    n = sum(sizes)
    counts = np.zeros((n, n))
    start = 0
    for s in sizes:
        block = slice(start, start + s)
        counts[block, block] = per_edge
        start += s
    np.fill_diagonal(counts, 0.0)
    return counts


def blocks_of(sizes):
    out, start = [], 0
    for s in sizes:
        out.append(np.arange(start, start + s))
        start += s
    return out


def scalar_wilson(k: float, n: float, z: float) -> float:
    """The Wilson score upper bound written out for one proportion (independent of the vectorised version)."""
    if n == 0:
        return 1.0 if z > 0 else 0.0
    p = k / n
    return min(
        1.0, (p + z * z / (2 * n) + z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / (1 + z * z / n)
    )


def ref_linkage(counts, dist, a: list[int], b: list[int], linkage: str, reading: str, z: float) -> float:
    """Linkage of clusters a, b recomputed from node-level data with plain Python loops."""
    if linkage == "mean_shortest_path":
        u = a + b
        return sum(dist[x][y] for x in u for y in u) / len(u) ** 2
    n = counts.shape[0]

    def crossing(src, dst):
        if reading == "node_mean":
            tot = 0.0
            for v in src:
                out = sum(counts[v][w] for w in range(n))
                if out > 0:
                    tot += sum(counts[v][w] for w in dst) / out
            return tot / len(src)
        n_src = sum(counts[v][w] for v in src for w in range(n))
        k = sum(counts[v][w] for v in src for w in dst)
        return scalar_wilson(k, n_src, z if reading == "wilson" else 0.0)

    return -0.5 * (crossing(a, b) + crossing(b, a))


def ref_ogahc(counts, psi, linkage="random_walk", reading="wilson", z=3.0, cannot=None):
    """Brute force: recompute every admissible pair's linkage from scratch before each merge."""
    n = counts.shape[0]
    dist = None
    if linkage == "mean_shortest_path":  # Floyd–Warshall on the undirected hop graph
        dist = [
            [0.0 if i == j else (1.0 if counts[i][j] + counts[j][i] > 0 else math.inf) for j in range(n)]
            for i in range(n)
        ]
        for k, i, j in itertools.product(range(n), repeat=3):
            dist[i][j] = min(dist[i][j], dist[i][k] + dist[k][j])
    clusters = [[v] for v in range(n)]
    lab = [(-1 if cannot is None else int(cannot[v])) for v in range(n)]
    merges = []
    while True:
        best = None
        for ia, ib in itertools.combinations(range(len(clusters)), 2):
            a, b = clusters[ia], clusters[ib]
            if not any(counts[x][y] + counts[y][x] > 0 for x in a for y in b):
                continue
            if lab[ia] >= 0 and lab[ib] >= 0 and lab[ia] != lab[ib]:
                continue
            val = ref_linkage(counts, dist, a, b, linkage, reading, z)
            if best is None or val < best[0]:
                best = (val, ia, ib)
        if best is None or best[0] > psi:
            break
        val, ia, ib = best
        merges.append(val)
        clusters[ia] = clusters[ia] + clusters[ib]
        lab[ia] = max(lab[ia], lab[ib])
        del clusters[ib], lab[ib]
    return sorted(sorted(c) for c in clusters), merges


def clusters_of(p: Partition) -> list[list[int]]:
    return sorted(sorted(np.flatnonzero(p.labels == c).tolist()) for c in p.cluster_ids)


def dendrogram_clusters(p: Partition) -> list[list[int]]:
    """Rebuild the final clusters from the merge sequence alone."""
    n = p.n_nodes
    members = {v: [v] for v in range(n)}
    for t, (a, b) in enumerate(p.merges.tolist()):
        members[n + t] = members.pop(a) + members.pop(b)
    return sorted(sorted(m) for m in members.values())


# --------------------------------------------------------------------------------------------------- unit tests
def test_wilson_upper_matches_scalar_formula():
    rng = np.random.default_rng(1)
    n = rng.integers(0, 60, size=200).astype(float)
    k = np.floor(rng.random(200) * (n + 1))
    for z in (0.0, 1.0, 3.0):
        got = wilson_upper(k, n, z)
        want = np.array([scalar_wilson(a, b, z) for a, b in zip(k, n, strict=True)])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    # an upper bound: never below the plain ratio
    pos = n > 0
    assert np.all(wilson_upper(k, n, 3.0)[pos] >= k[pos] / n[pos] - 1e-12)


def test_two_cliques_joined_by_one_edge():
    sizes = (25, 25)
    counts = clique_counts(sizes)
    counts[0, 25] = counts[25, 0] = 1.0
    g = graph_from_counts(counts)
    p = ogahc(g, "random_walk", min_cluster_size=20)
    assert p.n_clusters == 2
    for blk in blocks_of(sizes):  # each clique lies in one cluster, except perhaps one end of the bridge
        assert np.max(np.bincount(p.labels[blk])) >= len(blk) - 1
    s = skills(p, g, min_count=1, ratio=0.0)  # the paper's rule: any edge joins two clusters
    ids = sorted(p.cluster_ids.tolist())
    assert s == [(ids[0], ids[1]), (ids[1], ids[0])]
    assert dendrogram_clusters(p) == clusters_of(p)


def test_four_blobs_on_a_ring():
    sizes = (30, 30, 30, 30)
    counts = clique_counts(sizes)
    blocks = blocks_of(sizes)
    rng = np.random.default_rng(2)
    for q in range(4):  # a few bridge edges between ring neighbours only
        a, b = blocks[q], blocks[(q + 1) % 4]
        for _ in range(2):
            x, y = rng.choice(a), rng.choice(b)
            counts[x, y] = counts[y, x] = 1.0
    g = graph_from_counts(counts)
    p = ogahc(g, "random_walk", min_cluster_size=20)
    assert p.n_clusters == 4
    owner = [np.bincount(p.labels[blk]).argmax() for blk in blocks]
    assert len(set(owner)) == 4
    for blk, o in zip(blocks, owner, strict=True):
        assert np.mean(p.labels[blk] == o) >= 0.9
    s = skills(p, g, min_count=1, ratio=0.0)
    assert len(s) == 8
    ring = {(owner[q], owner[(q + d) % 4]) for q in range(4) for d in (1, 3)}
    assert set(s) == ring


@pytest.mark.parametrize("reading", ["wilson", "count", "node_mean"])
def test_random_walk_matches_brute_force_reference(reading):
    rng = np.random.default_rng(3)
    for trial in range(4):
        n = 14
        counts = np.where(rng.random((n, n)) < 0.3, rng.integers(1, 25, (n, n)), 0).astype(float)
        np.fill_diagonal(counts, 0.0)
        g = graph_from_counts(counts)
        psi = [-0.3, -0.2, -0.12, -0.075][trial]
        p = ogahc(g, "random_walk", psi=psi, reading=reading)
        want, want_merges = ref_ogahc(counts, psi, reading=reading)
        assert clusters_of(p) == want
        np.testing.assert_allclose(p.merge_linkage, want_merges, rtol=1e-10)


def test_cannot_link_matches_reference():
    rng = np.random.default_rng(4)
    n = 12
    counts = np.where(rng.random((n, n)) < 0.4, rng.integers(1, 25, (n, n)), 0).astype(float)
    np.fill_diagonal(counts, 0.0)
    cannot = rng.integers(-1, 2, n)  # -1 = free, 0 / 1 = two previous clusters
    nodes = rng.random((n, 2))
    g = graph_from_counts(counts, nodes)
    prev = Partition(
        labels=cannot.clip(min=0) + 100 * (cannot < 0),
        nodes=nodes,
        established=np.array([0, 1]),
        merges=np.zeros((0, 2), np.int64),
        merge_linkage=np.zeros(0),
        merge_size=np.zeros(0, np.int64),
        prelabels=np.full(n, -1),
        next_id=101,
        linkage="random_walk",
        psi=-0.075,
        min_cluster_size=1,
    )
    p = ogahc(g, "random_walk", psi=-0.05, previous=prev)
    np.testing.assert_array_equal(p.prelabels, np.where(cannot >= 0, cannot, -1))
    want, _ = ref_ogahc(counts, -0.05, cannot=cannot)
    assert clusters_of(p) == want
    for c in p.cluster_ids:
        assert len(set(cannot[p.labels == c].tolist()) - {-1}) <= 1


def chain_counts(m: int) -> np.ndarray:
    counts = np.zeros((m, m))
    for i in range(m - 1):
        counts[i, i + 1] = counts[i + 1, i] = 1.0
    return counts


def segment_mean_path(m: int) -> float:
    """Mean hop distance over all ordered pairs (self pairs included) of an m-node path: Σ|i-j| / m²."""
    return sum(abs(i - j) for i in range(m) for j in range(m)) / m**2


@pytest.mark.parametrize("psi", [1.5, 3.0, 4.0])
def test_chain_splits_where_psi_says(psi):
    m_max = max(m for m in range(1, 60) if segment_mean_path(m) <= psi)  # longest segment within ψ
    # a chain of m_max nodes is one cluster; one node more and it must split
    p = ogahc(graph_from_counts(chain_counts(m_max)), "mean_shortest_path", psi=psi)
    assert p.n_clusters == 1
    n = 3 * m_max + 2
    p = ogahc(graph_from_counts(chain_counts(n)), "mean_shortest_path", psi=psi)
    segs = clusters_of(p)
    assert p.n_clusters >= math.ceil(n / m_max)
    for s in segs:  # contiguous, within ψ
        assert s == list(range(s[0], s[-1] + 1))
        assert segment_mean_path(len(s)) <= psi
    starts = sorted(segs)
    for a, b in zip(starts, starts[1:], strict=False):  # neighbouring segments could not have merged
        assert segment_mean_path(len(a) + len(b)) > psi
    np.testing.assert_allclose(p.merge_linkage, [segment_mean_path(int(s)) for s in p.merge_size])


def test_mean_shortest_path_matches_reference_and_unreachable_never_merges():
    rng = np.random.default_rng(5)
    n = 12
    counts = np.where(rng.random((n, n)) < 0.15, 1.0, 0.0)
    np.fill_diagonal(counts, 0.0)
    counts[:6, 6:] = counts[6:, :6] = 0.0  # two components
    g = graph_from_counts(counts)
    p = ogahc(g, "mean_shortest_path", psi=2.0)
    for c in p.cluster_ids:
        members = np.flatnonzero(p.labels == c)
        assert np.all(members < 6) or np.all(members >= 6)
    _, want_merges = ref_ogahc(counts, 2.0, linkage="mean_shortest_path")
    # ties in the merge order may differ, but every merge is within ψ and the merge count agrees
    assert len(p.merge_linkage) == len(want_merges)
    assert np.all(p.merge_linkage <= 2.0)


# --------------------------------------------------------------------------------------------------- constraints
def two_cliques_graph(rng, m=25, nodes=None, per_edge=1.0):
    counts = clique_counts((m, m), per_edge)
    counts[0, m] = counts[m, 0] = 1.0
    if nodes is None:
        nodes = np.concatenate([rng.normal(0.2, 0.02, (m, 2)), rng.normal(0.8, 0.02, (m, 2))])
    return graph_from_counts(counts, nodes)


def test_second_invocation_same_partition_same_identities():
    rng = np.random.default_rng(6)
    counts = clique_counts((25, 25, 3))
    counts[0, 25] = counts[25, 0] = 1.0
    counts[1, 50] = counts[50, 1] = 5.0  # a small group hanging off the first clique
    nodes = rng.random((53, 2))
    g = graph_from_counts(counts, nodes)
    p1 = ogahc(g, "random_walk", psi=-0.3)
    p2 = ogahc(g, "random_walk", psi=-0.3, previous=p1)
    np.testing.assert_array_equal(p1.labels, p2.labels)
    np.testing.assert_array_equal(p1.established, p2.established)
    assert skills(p1, g) == skills(p2, g)
    assert p2.next_id == p1.next_id  # nothing new was created


def test_previously_separated_nodes_never_merge():
    rng = np.random.default_rng(7)
    g1 = two_cliques_graph(rng)
    p1 = ogahc(g1, "random_walk", min_cluster_size=20)
    assert p1.n_clusters == 2 and len(p1.established) == 2
    # now the cliques are densely joined: unconstrained they merge, constrained they stay apart
    counts = clique_counts((50,))
    g2 = graph_from_counts(counts, g1.nodes)
    assert ogahc(g2, "random_walk", min_cluster_size=20).n_clusters == 1
    p2 = ogahc(g2, "random_walk", previous=p1, min_cluster_size=20)
    assert p2.n_clusters == 2
    np.testing.assert_array_equal(p2.labels, p1.labels)  # identities carried over


def test_far_new_nodes_are_free_and_near_ones_are_bound():
    rng = np.random.default_rng(8)
    g1 = two_cliques_graph(rng)
    p1 = ogahc(g1, "random_walk", min_cluster_size=20)
    # add a clique of 25 new nodes densely tied to both old cliques
    m = 25
    counts = clique_counts((m, m, m))
    counts[0, m] = counts[m, 0] = 1.0
    new = np.arange(2 * m, 3 * m)
    for v in new:
        for w in rng.choice(2 * m, 10, replace=False):
            counts[v, w] = counts[w, v] = 1.0
    far = np.concatenate([g1.nodes, rng.normal(5.0, 0.02, (m, 2))])  # far from every previous node
    p_far = ogahc(graph_from_counts(counts, far), "random_walk", previous=p1, zeta=0.3, min_cluster_size=20)
    assert np.all(p_far.prelabels[new] == -1)
    merged_with_old = set(p_far.labels[new].tolist()) & set(p1.cluster_ids.tolist())
    assert merged_with_old  # free nodes join an old cluster
    near = np.concatenate([g1.nodes, g1.nodes[:m] + 0.01])  # right next to the first clique's nodes
    p_near = ogahc(graph_from_counts(counts, near), "random_walk", previous=p1, zeta=0.3, min_cluster_size=20)
    np.testing.assert_array_equal(p_near.prelabels[new], p1.labels[:m])
    assert p_near.n_clusters == 2
    np.testing.assert_array_equal(p_near.labels[new], p1.labels[:m])


def test_small_clusters_hand_on_no_constraints():
    rng = np.random.default_rng(9)
    g1 = two_cliques_graph(rng, m=10, per_edge=5.0)
    p1 = ogahc(g1, "random_walk", min_cluster_size=20)
    assert p1.n_clusters == 2 and p1.established.size == 0
    assert skills(p1, g1) == []
    g2 = graph_from_counts(clique_counts((20,), 5.0), g1.nodes)
    p2 = ogahc(g2, "random_walk", previous=p1, min_cluster_size=20)
    assert np.all(p2.prelabels == -1) and p2.n_clusters == 1
    p3 = ogahc(g2, "random_walk", previous=ogahc(g1, "random_walk", min_cluster_size=5), min_cluster_size=5)
    assert p3.n_clusters == 2


def test_identity_conflict_largest_claimant_wins():
    rng = np.random.default_rng(10)
    g1 = graph_from_counts(clique_counts((30,)), rng.normal(0.5, 0.01, (30, 2)))
    p1 = ogahc(g1, "random_walk")
    (old,) = p1.cluster_ids.tolist()
    # the same area now holds two separate cliques (20 + 10 nodes), both near the old cluster
    g2 = graph_from_counts(clique_counts((20, 10)), g1.nodes)
    p2 = ogahc(g2, "random_walk", previous=p1)
    assert p2.n_clusters == 2
    assert np.all(p2.labels[:20] == old)
    assert np.all(p2.labels[20:] == p1.next_id)


def test_node_cluster_maps_states_to_nearest_node():
    rng = np.random.default_rng(11)
    g = two_cliques_graph(rng)
    p = ogahc(g, "random_walk")
    states = rng.random((40, 2))
    d = np.linalg.norm(states[:, None, :] - g.nodes[None, :, :], axis=-1)
    np.testing.assert_array_equal(node_cluster(p, states), p.labels[d.argmin(axis=1)])
    np.testing.assert_array_equal(node_cluster(p), p.labels)
    assert node_cluster(p, states[0]) == p.labels[d[0].argmin()]


# --------------------------------------------------------------------------------------------------- validation
def test_bad_input_raises_clear_errors():
    rng = np.random.default_rng(12)
    g = two_cliques_graph(rng)
    with pytest.raises(ValueError, match="unknown linkage"):
        ogahc(g, "single")
    with pytest.raises(ValueError, match="reading"):
        ogahc(g, "random_walk", reading="pooled")
    with pytest.raises(ValueError, match=r"\[-1, 0\)"):
        ogahc(g, "random_walk", psi=0.075)
    with pytest.raises(ValueError, match="finite"):
        ogahc(g, "random_walk", psi=float("nan"))
    with pytest.raises(ValueError, match="> 0"):
        ogahc(g, "mean_shortest_path", psi=-3.0)
    with pytest.raises(ValueError, match="min_cluster_size"):
        ogahc(g, "random_walk", min_cluster_size=0)
    with pytest.raises(ValueError, match="zeta"):
        ogahc(g, "random_walk", zeta=-1.0)
    p = ogahc(g, "random_walk")
    g3 = graph_from_counts(clique_counts((50,)), rng.random((50, 3)))
    with pytest.raises(ValueError, match="dimension"):
        ogahc(g3, "random_walk", previous=p)
    with pytest.raises(ValueError, match="nodes"):
        skills(p, graph_from_counts(clique_counts((5,))))
    bad = TransitionGraph(nodes=np.full((50, 2), np.nan), counts=g.counts, action_counts=g.action_counts)
    with pytest.raises(ValueError, match="NaN"):
        ogahc(bad, "random_walk")
    assert DEFAULT_PSI == {"random_walk": -0.075, "mean_shortest_path": 3.0}


def test_skill_rule_min_count_and_ratio_against_reference():
    sizes = (25, 25, 25)
    counts = clique_counts(sizes, per_edge=2.0)
    rng = np.random.default_rng(13)
    for x, y in zip(range(5, 11), range(30, 36), strict=True):  # clusters 0-1: 12 pooled transitions
        counts[x, y] = counts[y, x] = 1.0
    for x, y in zip(range(40, 43), range(60, 63), strict=True):  # clusters 1-2: 3, one direction only
        counts[x, y] = 1.0
    g = graph_from_counts(counts, rng.random((75, 2)))
    p = ogahc(g, "random_walk", min_cluster_size=20)
    assert len(p.established) == 3
    n = counts.shape[0]
    pooled = {}
    for v, w in itertools.product(range(n), range(n)):  # reference: pooled counts by plain loops
        a, b = int(p.labels[v]), int(p.labels[w])
        if a != b:
            pooled[(a, b)] = pooled.get((a, b), 0.0) + counts[v, w]
            pooled[(b, a)] = pooled.get((b, a), 0.0) + counts[v, w]
    strongest = {a: max(c for (x, _), c in pooled.items() if x == a) for a, _ in pooled}
    for k, r in itertools.product((1, 3, 10, 12, 13), (0.0, 0.2, 0.3, 1.0)):
        want = sorted(
            ab for ab, c in pooled.items() if c >= k and c >= r * max(strongest[ab[0]], strongest[ab[1]])
        )
        assert skills(p, g, min_count=k, ratio=r) == want
    assert len(skills(p, g, min_count=1, ratio=0.0)) == 4 and len(skills(p, g, min_count=10, ratio=0.0)) == 2
    assert len(skills(p, g, min_count=1, ratio=0.3)) == 2  # 3 < 0.3 * 12
    m = cluster_counts(p, g)
    ids = p.cluster_ids.tolist()
    for a, b in itertools.permutations(ids, 2):
        assert m[ids.index(a), ids.index(b)] + m[ids.index(b), ids.index(a)] == pooled.get((a, b), 0.0)
    np.testing.assert_allclose(m.sum(), counts.sum())
    assert list(p.skills) == skills(p, g)


def test_skill_evidence_accumulates_while_clusters_persist():
    rng = np.random.default_rng(14)
    counts = clique_counts((25, 25), per_edge=3.0)
    for x, y in zip(range(0, 3), range(25, 28), strict=True):  # 6 pooled transitions per call
        counts[x, y] = counts[y, x] = 1.0
    g = graph_from_counts(
        counts, np.concatenate([rng.normal(0.2, 0.02, (25, 2)), rng.normal(0.8, 0.02, (25, 2))])
    )
    p1 = ogahc(g, "random_walk", min_skill_count=10, min_cluster_size=20)
    (key,) = p1.evidence
    assert p1.evidence[key] == 6.0 and p1.skills == ()
    p2 = ogahc(g, "random_walk", previous=p1, min_skill_count=10, min_cluster_size=20)
    assert p2.inherited_evidence == p1.evidence and p2.evidence[key] == 12.0
    assert skills(p2, g) == [key, key[::-1]] and skills(p2, g, history=False) == []
    # the bridge is forgotten (IFIGE's exemplar FIFO): the evidence and the skills stay with their clusters
    g3 = graph_from_counts(clique_counts((25, 25), per_edge=3.0), g.nodes)
    p3 = ogahc(g3, "random_walk", previous=p2, min_skill_count=10, min_cluster_size=20)
    assert list(p3.skills) == [key, key[::-1]] and p3.evidence[key] == 12.0
    # a cluster that is no longer established takes its evidence and skills with it
    p4 = ogahc(g3, "random_walk", previous=p3, min_cluster_size=30)
    assert p4.established.size == 0 and p4.skills == () and p4.evidence == {}


# --------------------------------------------------------------------------------------------------- acceptance
# From the study (docs/ogahc.md): with this seed every call from 35 000 steps on gives the 4 valleys and 8 skills.
ACCEPT_SEED = 1
ACCEPT_STEPS = 40_000
STUDY_STEPS = 150_000  # the study's run length; its action sequence is drawn for this length


def random_exploration(seed: int, n_steps: int):
    """The study's walk of seed `seed` (drawn for STUDY_STEPS, so prefixes match it): scaled states (T + 1, 4),
    actions (T,) and the env."""
    from imrl_jax.envs.multivalley import MultiValley
    from imrl_jax.envs.random_walk import random_walk

    states, actions = random_walk([seed], max(n_steps, STUDY_STEPS))
    return states[0, : n_steps + 1], actions[0, :n_steps], MultiValley()


def test_multivalley_acceptance_four_valleys_eight_skills():
    from imrl_jax.envs.scaling import unscale
    from imrl_jax.graph.ifige import IFIGE

    states, actions, env = random_exploration(ACCEPT_SEED, ACCEPT_STEPS)
    graph = IFIGE(4, start_state=states[0])
    prev = None
    for t in range(5_000, ACCEPT_STEPS + 1, 5_000):  # §4.1.2: skill discovery every 5 000 steps
        graph.update(states[t - 5_000 : t], actions[t - 5_000 : t], states[t - 5_000 + 1 : t + 1])
        g = graph.transition_graph()
        prev = ogahc(g, "random_walk", previous=prev)
    valleys = np.asarray(env.valley_index(unscale(g.nodes, env.bounds)[:, :2]))
    est = prev.established.tolist()
    assert len(est) == 4
    owner = {}
    for c in est:
        v = valleys[prev.labels == c]
        owner[c] = int(np.bincount(v, minlength=4).argmax())
        assert np.mean(v == owner[c]) >= 0.85
    assert sorted(owner.values()) == [0, 1, 2, 3]
    sk = skills(prev, g)
    assert list(prev.skills) == sk
    adjacent = {(0, 1), (1, 0), (0, 2), (2, 0), (1, 3), (3, 1), (2, 3), (3, 2)}
    assert len(sk) == 8
    assert {(owner[a], owner[b]) for a, b in sk} == adjacent


# --------------------------------------------------------------------------------------------------- relaxations
def test_undo_splits_merges_established_clusters_the_graph_joins():
    rng = np.random.default_rng(7)
    g1 = two_cliques_graph(rng)
    p1 = ogahc(g1, "random_walk", min_cluster_size=20)
    g2 = graph_from_counts(clique_counts((50,)), g1.nodes)  # now one dense region
    kept = ogahc(g2, "random_walk", previous=p1, min_cluster_size=20)
    undone = ogahc(g2, "random_walk", previous=p1, min_cluster_size=20, undo_splits=True)
    assert kept.n_clusters == 2 and undone.n_clusters == 1
    # the merged cluster keeps an identity of the previous partition, and the dendrogram still rebuilds it
    assert int(undone.labels[0]) in set(p1.established.tolist())
    assert dendrogram_clusters(undone) == clusters_of(undone)
    assert undone.next_id == p1.next_id
    # a split the current graph still supports stays
    again = ogahc(g1, "random_walk", previous=p1, min_cluster_size=20, undo_splits=True)
    np.testing.assert_array_equal(again.labels, p1.labels)


def grid_strengths(n: int) -> dict:
    """Pair strengths 100 / d² between the cells of an n × n grid (d: the distance of the cell centres)."""
    cells = [(i, j) for j in range(n) for i in range(n)]
    return {(a, b): 100.0 / ((cells[a][0] - cells[b][0]) ** 2 + (cells[a][1] - cells[b][1]) ** 2)
            for a in range(len(cells)) for b in range(a + 1, len(cells))}


@pytest.mark.parametrize("n", [2, 3, 4])
def test_relative_neighbours_of_a_grid_are_its_edges(n):
    kept = relative_neighbours(grid_strengths(n))
    cells = [(i, j) for j in range(n) for i in range(n)]
    want = {(a, b) for a in range(n * n) for b in range(a + 1, n * n)
            if abs(cells[a][0] - cells[b][0]) + abs(cells[a][1] - cells[b][1]) == 1}
    assert set(kept) == want


def test_relative_neighbours_keeps_a_strong_diagonal_and_matches_reference():
    s = {(0, 1): 100.0, (0, 2): 80.0, (1, 3): 60.0, (2, 3): 50.0, (0, 3): 70.0, (1, 2): 5.0}
    # 0-3 (70) survives: no third cluster is joined to both 0 and 3 more strongly; it in turn removes 1-3 (60,
    # through 0: 100 and 70) and 2-3 (50, through 0: 80 and 70); 1-2 (5) goes through 0
    assert set(relative_neighbours(s)) == {(0, 1), (0, 2), (0, 3)}
    rng = np.random.default_rng(3)
    for _ in range(20):  # against the definition written as plain loops
        k = 5
        s = {(a, b): float(rng.integers(1, 50)) for a in range(k) for b in range(a + 1, k) if rng.random() < 0.7}
        got = relative_neighbours(s)

        def st(a, b, s=s):
            return s.get((min(a, b), max(a, b)), 0.0)

        want = {}
        for (a, b), v in s.items():
            blocked = False
            for c in range(k):
                if c not in (a, b) and st(a, c) > v and st(c, b) > v:
                    blocked = True
            if not blocked:
                want[(a, b)] = v
        assert got == want


def test_skills_prune_drops_a_weak_diagonal():
    sizes = (30, 30, 30, 30)  # valleys 0 1 / 2 3 of a 2 x 2 grid
    counts = clique_counts(sizes, per_edge=2.0)
    b = blocks_of(sizes)
    for (x, y), k in {(0, 1): 3, (0, 2): 3, (1, 3): 3, (2, 3): 3, (0, 3): 1}.items():
        for t in range(k):
            counts[b[x][t], b[y][t]] += 1.0
            counts[b[y][t], b[x][t]] += 1.0
    g = graph_from_counts(counts)
    p = ogahc(g, "random_walk", min_cluster_size=20, min_skill_count=1, skill_ratio=0.0, prune=False)
    assert p.n_clusters == 4
    own = {int(p.labels[b[v][0]]): v for v in range(4)}
    pairs = lambda sk: {(own[a], own[c]) for a, c in sk}  # noqa: E731
    assert (0, 3) in pairs(p.skills)  # the paper's reading: joined, so a skill
    pruned = skills(p, g, prune=True)
    assert pairs(pruned) == {(0, 1), (1, 0), (0, 2), (2, 0), (1, 3), (3, 1), (2, 3), (3, 2)}
    q = ogahc(g, "random_walk", min_cluster_size=20, min_skill_count=1, skill_ratio=0.0)  # pruning by default
    assert sorted(q.skills) == sorted(pruned)
    with pytest.raises(TypeError, match="prune"):
        ogahc(g, "random_walk", prune="yes")
    with pytest.raises(TypeError, match="undo_splits"):
        ogahc(g, "random_walk", undo_splits=1)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_relative_neighbours_by_distance_of_a_grid_are_its_edges(n):
    cells = [(i, j) for j in range(n) for i in range(n)]
    centres = {a: np.array(c, dtype=np.float64) + 0.01 * np.sin(a) for a, c in enumerate(cells)}  # jittered grid
    every = {(a, b): 1.0 for a in range(n * n) for b in range(a + 1, n * n)}
    want = {(a, b) for a, b in every if abs(cells[a][0] - cells[b][0]) + abs(cells[a][1] - cells[b][1]) == 1}
    assert set(relative_neighbours_by_distance(every, centres)) == want
    # a pair the evidence does not join stays out whatever the geometry
    assert (0, 1) not in relative_neighbours_by_distance({(0, 2): 1.0}, centres)


def test_relative_neighbours_by_distance_matches_reference():
    rng = np.random.default_rng(5)
    for _ in range(20):  # against the definition written as plain loops
        k = 6
        pts = rng.random((k, 3))
        centres = {a: pts[a] for a in range(k)}
        pairs = {(a, b): 1.0 for a in range(k) for b in range(a + 1, k) if rng.random() < 0.8}
        want = {}
        for (a, b), v in pairs.items():
            dab = math.dist(pts[a], pts[b])
            if all(max(math.dist(pts[a], pts[c]), math.dist(pts[c], pts[b])) >= dab
                   for c in range(k) if c not in (a, b)):
                want[(a, b)] = v
        assert relative_neighbours_by_distance(pairs, centres) == want


def test_skills_prune_by_centres_drops_a_strong_diagonal():
    # four clusters at the corners of a unit square; the diagonal 0-3 is crossed more often than the sides 1-3 and
    # 2-3 (as where the agent practised it), so the evidence keeps it and the centres drop it
    sizes = (30, 30, 30, 30)
    corners = {0: (0.0, 0.0), 1: (1.0, 0.0), 2: (0.0, 1.0), 3: (1.0, 1.0)}
    counts = clique_counts(sizes, per_edge=2.0)
    b = blocks_of(sizes)
    for (x, y), k in {(0, 1): 6, (0, 2): 6, (1, 3): 3, (2, 3): 3, (0, 3): 5}.items():
        for t in range(k):
            counts[b[x][t], b[y][t]] += 1.0
            counts[b[y][t], b[x][t]] += 1.0
    nodes = np.concatenate([np.array(corners[v]) + 0.05 * np.random.default_rng(v).random((30, 2))
                            for v in range(4)])
    g = graph_from_counts(counts, nodes)
    p = ogahc(g, "random_walk", min_cluster_size=20, min_skill_count=1, prune_by="centres")
    assert p.n_clusters == 4
    own = {int(p.labels[b[v][0]]): v for v in range(4)}
    pairs = lambda sk: {(own[a], own[c]) for a, c in sk}  # noqa: E731
    sides = {(0, 1), (1, 0), (0, 2), (2, 0), (1, 3), (3, 1), (2, 3), (3, 2)}
    assert pairs(p.skills) == sides
    by_evidence = pairs(skills(p, g, prune_by="evidence"))
    assert (0, 3) in by_evidence and (1, 3) not in by_evidence  # 0-3 (5) beats 1-3 (3) through 0 (6 and 5)
    centres = cluster_centres(p)
    assert np.allclose(centres[[c for c, v in own.items() if v == 3][0]], np.array(corners[3]) + 0.025, atol=0.02)
    with pytest.raises(ValueError, match="prune_by"):
        ogahc(g, "random_walk", prune_by="geometry")


def test_core_constraints_free_the_previous_boundary():
    # a chain 0-1-2-3-4-5 of nodes; the previous partition put 0-2 in cluster A and 3-5 in B (both established
    # at min_cluster_size 3): with core constraints nodes 2 and 3 (edges across A|B) hand on their identity but
    # no constraint, the others stay bound
    counts = np.zeros((6, 6))
    for i in range(5):
        counts[i, i + 1] = counts[i + 1, i] = 5.0
    nodes = np.stack([np.arange(6) * 0.1, np.zeros(6)], axis=1)
    g = graph_from_counts(counts, nodes)
    first = ogahc(g, "random_walk", psi=-0.9, min_cluster_size=3)  # nothing merges: singletons
    prev = dataclasses.replace(first, labels=np.array([7, 7, 7, 8, 8, 8]), established=np.array([7, 8]))
    prev = dataclasses.replace(prev, boundary=np.array([False, False, True, True, False, False]))
    bound = ogahc(g, "random_walk", previous=prev, min_cluster_size=3)
    assert bound.prelabels.tolist() == [7, 7, 7, 8, 8, 8]
    free = ogahc(g, "random_walk", previous=prev, min_cluster_size=3, core_constraints=True)
    assert free.prelabels.tolist() == [7, 7, -1, -1, 8, 8]
    # the partition records its own boundary: nodes with an edge to another cluster
    lab = free.labels
    for i in range(6):
        tot = sum(counts[i, j] + counts[j, i] for j in range(6))
        cross = sum(counts[i, j] + counts[j, i] for j in range(6) if lab[j] != lab[i])
        assert free.boundary[i] == (cross > 0 and cross >= BOUNDARY_SHARE * tot)
    assert free.boundary.any() and not free.boundary.all()


def test_keep_cores_starts_from_the_pre_partition_so_an_established_cluster_does_not_split():
    # first call: two cliques joined more densely, one cluster; the same nodes later joined by one edge only
    rng = np.random.default_rng(11)
    joined = clique_counts((25, 25))
    for i in range(25):
        joined[i, 25 + i] = joined[25 + i, i] = 6.0
    nodes = np.concatenate([rng.normal(0.2, 0.02, (25, 2)), rng.normal(0.3, 0.02, (25, 2))])
    p1 = ogahc(graph_from_counts(joined, nodes), "random_walk", min_cluster_size=20)
    assert p1.n_clusters == 1 and p1.established.size == 1
    g2 = two_cliques_graph(rng, nodes=nodes)
    split = ogahc(g2, "random_walk", previous=p1, min_cluster_size=20)
    kept = ogahc(g2, "random_walk", previous=p1, min_cluster_size=20, keep_cores=True)
    assert split.n_clusters == 2  # the paper's cannot-link alone lets the cluster split
    assert kept.n_clusters == 1 and int(kept.labels[0]) == int(p1.established[0])
    # the pre-merges are in the dendrogram (linkage NaN), which still rebuilds the partition
    assert np.isnan(kept.merge_linkage).sum() == 49
    assert dendrogram_clusters(kept) == clusters_of(kept)
    # nodes without a constraint label start as singletons: with no previous partition nothing changes
    np.testing.assert_array_equal(ogahc(g2, "random_walk", keep_cores=True).labels,
                                  ogahc(g2, "random_walk").labels)
    with pytest.raises(TypeError, match="keep_cores must be a bool"):
        ogahc(g2, "random_walk", keep_cores="yes")


def test_action_balanced_gives_every_action_of_a_node_the_same_share():
    """By hand: node 0 holds three exemplars of action 0 (to node 1) and one of action 1 (to node 2); balanced, each
    action carries half of the node's 4 exemplars. Node 1 (one action only) is unchanged; totals are kept."""
    from imrl_jax.graph.transition_graph import TransitionGraph, action_balanced

    nodes = np.zeros((3, 2))
    g = TransitionGraph.from_edges(nodes, src=[0, 0, 0, 0, 1, 1], dst=[1, 1, 1, 2, 0, 2], actions=[0, 0, 0, 1, 2, 2],
                                   n_actions=4)
    b = action_balanced(g)
    c = b.counts.toarray()
    np.testing.assert_allclose(c[0], [0.0, 2.0, 2.0])
    np.testing.assert_allclose(c[1], [1.0, 0.0, 1.0])
    np.testing.assert_allclose(c.sum(1), g.counts.toarray().sum(1))
    np.testing.assert_allclose(sum(a.toarray() for a in b.action_counts), c)
    np.testing.assert_allclose(b.action_counts[0].toarray()[0], [0.0, 2.0, 0.0])
    bad = TransitionGraph(nodes=nodes, counts=g.counts, action_counts=(g.action_counts[0],))
    with pytest.raises(ValueError, match="sum to the pooled counts"):
        action_balanced(bad)
