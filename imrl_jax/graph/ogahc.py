"""Online graph-based agglomerative hierarchical clustering, OGAHC (paper §3.2.2; docs/ogahc.md).

Host-side numpy/scipy. `ogahc(graph, linkage, ...)` partitions the nodes of a `TransitionGraph` bottom-up: start
from singletons and repeatedly merge the admissible pair (joined by an edge, no cannot-link constraint violated) with
the smallest linkage while that linkage is ≤ ψ. Cluster-pair statistics (exemplar-transition counts, sums of hop
distances) are aggregated on merge by adding rows and columns, so a merge costs O(number of clusters).

Consistency across invocations (paper §3.2.2): with `previous`, every current node takes the identity of the cluster
of its nearest previous node (no label if that node is farther than ζ); labels from established clusters
(≥ `min_cluster_size` nodes) are cannot-link constraints, and each new cluster inherits the identity most of its
labelled nodes carry. `skills(partition, graph)` gives one skill prototype per ordered pair of established clusters
joined by an edge, in the same identities, so an option keeps its identity while its clusters persist. Options
(docs/ogahc.md): `core_constraints` takes constraints only from nodes inside a previous cluster; `prune_by` chooses
whether the relative-neighbour skill pruning compares evidence or cluster centres.

Linkage readings for "random_walk" (the normalisation is not in the paper; decisions and evidence in
docs/ogahc.md): l(A, B) = −½ [c(A→B) + c(B→A)], with the crossing probability c(A→B) read as
- "wilson" (default): Wilson upper confidence bound (z = 3) on k_AB / n_A, n_A = exemplar transitions leaving the
  nodes of A, k_AB those ending in B. Optimistic where counts are few ("dense local connectivity in the face of
  uncertainty").
- "count": the plain ratio k_AB / n_A.
- "node_mean": (1/|A|) Σ_{v∈A} Σ_{v'∈B} P(v'|v), node-averaged row-normalised weights.
"mean_shortest_path" (paper §4.2.2): l(A, B) = |A∪B|⁻² Σ_{v,v'∈A∪B} d_sp(v, v'), hop counts, edge directions
ignored, unreachable = ∞.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path
from scipy.spatial import cKDTree

from imrl_jax.graph.transition_graph import TransitionGraph

LINKAGES = ("random_walk", "mean_shortest_path")
READINGS = ("wilson", "count", "node_mean")
PRUNE_BY = ("evidence", "centres")  # what the relative-neighbour skill pruning compares (`skills`)

# Paper's ψ: §4.1.2 (multi-valley, random-walk crossing) and §4.2.2 (octopus, mean shortest path). Under our default
# "wilson" reading the paper's −0.075 gives the four valleys (docs/ogahc.md), so the defaults are the paper's values.
PAPER_PSI = {"random_walk": -0.075, "mean_shortest_path": 3.0}
DEFAULT_PSI = dict(PAPER_PSI)
DEFAULT_ZETA = 0.3  # §4.1.2: IFIGE split distance ζ = 0.3, reused as the relaxation threshold [D]
DEFAULT_MIN_CLUSTER_SIZE = 40  # [D] 40 rather than the first reading's 20: more robust (docs/ogahc.md study)
DEFAULT_Z = 3.0  # [D] docs/ogahc.md: Wilson bound with z = 3
# [D] skill rule (docs/ogahc.md): accumulated pooled exemplar transitions between two established clusters must be
# >= DEFAULT_MIN_SKILL_COUNT (and >= a skill_ratio x the strongest connection of either cluster, 0 by default), and
# the pair must be relative neighbours (DEFAULT_PRUNE: no third cluster joined to both more strongly). The paper's
# "connected" is min_count=1, ratio=0, no pruning; it makes diagonal skills in the multi-valley from IFIGE's
# v -> NN_{V∖{v}}(s') edges near the point where all four valleys meet. A ratio of 0.15 (the earlier default)
# dropped adjacent pairs the agent seldom crosses next to pairs it practises.
DEFAULT_MIN_SKILL_COUNT = 10
DEFAULT_SKILL_RATIO = 0.0
DEFAULT_PRUNE = True
# [D] (docs/ogahc.md) with core constraints, a node is on a cluster boundary when at least this share of its exemplar
# edges (in and out) join it to another cluster: 0.3 kept more seeds right at 50 000 and at 150 000 steps than any
# crossing edge (0)
BOUNDARY_SHARE = 0.3


@dataclasses.dataclass(frozen=True)
class Partition:
    """Result of one OGAHC invocation on a graph of `n` nodes.

    labels: (n,) int64 cluster identity of every node; identities persist across invocations.
    nodes: (n, dim) node positions the partition was computed on (for the next invocation's pre-partition).
    established: sorted int64 identities of the clusters with ≥ `min_cluster_size` nodes.
    merges: (m, 2) int64 dendrogram in scipy's convention: leaves are nodes 0..n-1, merge t creates id n + t.
    merge_linkage: (m,) linkage value of each merge (non-decreasing is not guaranteed: the linkages are not
        reducible). merge_size: (m,) size of the cluster each merge created.
    prelabels: (n,) identity handed on by the previous partition (constraint labels), -1 where none.
    next_id: the next fresh identity (identities are never reused).
    inherited_evidence: {(a, b): count} with a < b, the pooled exemplar transitions between established clusters a
        and b summed over the earlier invocations while both stayed established [D, see `skills`].
    evidence: the same including this invocation's graph (what the next invocation inherits).
    skills: this partition's skills (sorted (source, target) pairs), = `skills(partition, graph)` on its graph.
    min_skill_count, skill_ratio: the rule these skills were computed with (see `skills`).
    boundary: (n,) bool, the nodes with ≥ BOUNDARY_SHARE of their exemplar edges (in and out) to or from a node of
        another cluster (the nodes that hand on no constraint under `core_constraints`).
    """

    labels: np.ndarray
    nodes: np.ndarray
    established: np.ndarray
    merges: np.ndarray
    merge_linkage: np.ndarray
    merge_size: np.ndarray
    prelabels: np.ndarray
    next_id: int
    linkage: str
    psi: float
    min_cluster_size: int
    inherited_evidence: dict = dataclasses.field(default_factory=dict)
    evidence: dict = dataclasses.field(default_factory=dict)
    skills: tuple[tuple[int, int], ...] = ()
    min_skill_count: float = 1.0
    skill_ratio: float = 0.0
    prune: bool = False
    prune_by: str = "evidence"
    boundary: np.ndarray | None = None

    @property
    def n_nodes(self) -> int:
        return int(self.labels.shape[0])

    @property
    def cluster_ids(self) -> np.ndarray:
        return np.unique(self.labels)

    @property
    def n_clusters(self) -> int:
        return int(self.cluster_ids.shape[0])

    def sizes(self) -> dict[int, int]:
        ids, counts = np.unique(self.labels, return_counts=True)
        return {int(i): int(c) for i, c in zip(ids, counts, strict=True)}

    def is_established(self, identity: int) -> bool:
        return bool(np.isin(identity, self.established))


# --------------------------------------------------------------------------------------------------- helpers
def wilson_upper(k: np.ndarray, n: np.ndarray, z: float) -> np.ndarray:
    """Wilson score upper bound on a binomial proportion k / n with z standard deviations.

    n = 0 gives 1 for z > 0 (nothing observed: fully optimistic) and 0 for z = 0.
    """
    k = np.asarray(k, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    pos = n > 0
    safe_n = np.where(pos, n, 1.0)
    p = np.where(pos, k / safe_n, 0.0)
    if z == 0.0:
        return p
    z2n = z * z / safe_n
    centre = p + 0.5 * z2n
    half = z * np.sqrt(np.maximum(p * (1.0 - p), 0.0) / safe_n + 0.25 * z2n / safe_n)
    u = np.minimum((centre + half) / (1.0 + z2n), 1.0)
    return np.where(pos, u, 1.0)


def _check_graph(graph: TransitionGraph) -> None:
    if not isinstance(graph, TransitionGraph):
        raise TypeError(f"graph must be a TransitionGraph, got {type(graph).__name__}")
    nodes = np.asarray(graph.nodes)
    if nodes.ndim != 2:
        raise ValueError(f"graph.nodes must be (n, dim), got shape {nodes.shape}")
    if not np.all(np.isfinite(nodes)):
        raise ValueError("graph.nodes contains NaN or inf")
    n = nodes.shape[0]
    if graph.counts.shape != (n, n):
        raise ValueError(f"graph.counts has shape {graph.counts.shape}, expected ({n}, {n}) for {n} nodes")
    data = graph.counts.data if sp.issparse(graph.counts) else np.asarray(graph.counts)
    if data.size and (not np.all(np.isfinite(data)) or np.any(data < 0)):
        raise ValueError("graph.counts must be finite and non-negative")


def _check_psi(linkage: str, psi: float) -> float:
    psi = float(psi)
    if math.isnan(psi) or math.isinf(psi):
        raise ValueError(f"psi must be finite, got {psi}")
    if linkage == "random_walk" and not (-1.0 <= psi < 0.0):
        raise ValueError(
            f"psi for the random_walk linkage is a negated crossing probability and must lie in [-1, 0), got {psi}"
        )
    if linkage == "mean_shortest_path" and not psi > 0.0:
        raise ValueError(
            f"psi for the mean_shortest_path linkage is a mean hop count and must be > 0, got {psi}"
        )
    return psi


def _prelabel(graph: TransitionGraph, previous: Partition | None, zeta: float, core: bool = False):
    """Per current node: (inherited identity or -1, constraint label or -1). With `core`, a node whose nearest
    previous node lay on a cluster boundary inherits an identity but no constraint."""
    n = graph.n_nodes
    inherit = np.full(n, -1, dtype=np.int64)
    if previous is None or previous.n_nodes == 0 or n == 0:
        return inherit, inherit.copy()
    if not isinstance(previous, Partition):
        raise TypeError(f"previous must be a Partition or None, got {type(previous).__name__}")
    prev_nodes = np.asarray(previous.nodes, dtype=np.float64)
    if prev_nodes.ndim != 2 or prev_nodes.shape[1] != graph.dim:
        raise ValueError(
            f"previous partition has nodes of dimension {prev_nodes.shape[-1]}, the graph has dimension {graph.dim}"
        )
    if prev_nodes.shape[0] != previous.labels.shape[0]:
        raise ValueError("previous partition: nodes and labels differ in length")
    dist, idx = cKDTree(prev_nodes).query(np.asarray(graph.nodes, dtype=np.float64), k=1)
    near = dist <= zeta
    inherit[near] = previous.labels[idx[near]]
    constraint = np.where(np.isin(inherit, previous.established), inherit, -1)
    if core and previous.boundary is not None:
        constraint[near & previous.boundary[idx]] = -1
    return inherit, constraint


def _boundary(labels: np.ndarray, counts) -> np.ndarray:
    """(n,) bool: nodes with at least BOUNDARY_SHARE of their exemplar edges, in and out, to or from a node of
    another cluster."""
    coo = sp.coo_matrix(counts)
    cross = (labels[coo.row] != labels[coo.col]).astype(np.float64) * coo.data
    n = labels.shape[0]
    tot = np.bincount(coo.row, coo.data, n) + np.bincount(coo.col, coo.data, n)
    cr = np.bincount(coo.row, cross, n) + np.bincount(coo.col, cross, n)
    return (cr >= BOUNDARY_SHARE * tot) & (cr > 0)


# --------------------------------------------------------------------------------------------------- agglomeration
class _Agglomerator:
    """Greedy bottom-up merging with aggregated cluster-pair statistics and per-row best partners."""

    def __init__(
        self,
        counts: np.ndarray,
        labels: np.ndarray,
        linkage: str,
        reading: str,
        z: float,
        weights: np.ndarray | None,
        dist: np.ndarray | None,
    ):
        n = counts.shape[0]
        self.n = n
        self.linkage = linkage
        self.z = z
        self.reading = reading
        self.K = counts  # aggregated exemplar-transition counts A -> B (connectivity, count readings)
        self.W = weights if reading == "node_mean" else None  # aggregated Σ P(v'|v) for node_mean
        self.S = dist  # aggregated sums of hop distances (mean_shortest_path)
        self.out = counts.sum(axis=1)  # n_A: exemplar transitions leaving the nodes of A
        self.size = np.ones(n, dtype=np.float64)
        self.label = labels.copy()
        self.active = np.ones(n, dtype=bool)
        self.dendro = np.arange(n, dtype=np.int64)  # dendrogram id of each active cluster
        self.assign = np.arange(n, dtype=np.int64)  # node -> cluster index

    def rows(self, r: np.ndarray) -> np.ndarray:
        """(len(r), n) linkages of clusters r to all clusters; inf where the pair is not admissible."""
        k_out = self.K[r, :]
        k_in = self.K[:, r].T
        ok = self.active[None, :] & ((k_out + k_in) > 0)
        ok[np.arange(r.shape[0]), r] = False
        la = self.label[r][:, None]
        lb = self.label[None, :]
        ok &= (la < 0) | (lb < 0) | (la == lb)
        if self.linkage == "random_walk":
            if self.reading == "node_mean":
                c_ab = self.W[r, :] / self.size[r][:, None]
                c_ba = self.W[:, r].T / self.size[None, :]
            else:
                z = self.z if self.reading == "wilson" else 0.0
                c_ab = wilson_upper(k_out, self.out[r][:, None], z)
                c_ba = wilson_upper(k_in, self.out[None, :], z)
            link = -0.5 * (c_ab + c_ba)
        else:
            s_diag = np.diagonal(self.S)
            with np.errstate(invalid="ignore"):
                tot = s_diag[r][:, None] + s_diag[None, :] + 2.0 * self.S[r, :]
            link = tot / (self.size[r][:, None] + self.size[None, :]) ** 2
        return np.where(ok, link, np.inf)

    def run(self, psi: float, step: int = 0):
        """Merge while the smallest admissible linkage is ≤ ψ; `step` numbers the first new dendrogram id n + step
        (a second phase continues the first's numbering)."""
        n = self.n
        merges, merge_link, merge_size = [], [], []
        if n < 2 or self.active.sum() < 2:
            return merges, merge_link, merge_size
        idx = np.arange(n)
        block = self.rows(idx)
        best = block.min(axis=1)
        barg = block.argmin(axis=1)
        del block
        while True:
            i = int(np.argmin(best))
            val = float(best[i])
            if not val <= psi:
                break
            j = int(barg[i])
            if j < i:
                i, j = j, i  # keep the lower index: deterministic and independent of scan order
            self._merge(i, j)
            merges.append((int(self.dendro[i]), int(self.dendro[j])))
            merge_link.append(val)
            merge_size.append(int(self.size[i]))
            self.dendro[i] = n + step
            step += 1
            best[j] = np.inf
            row = self.rows(np.array([i]))[0]
            best[i] = row.min()
            barg[i] = row.argmin()
            # Rows that pointed at i or j must be rescanned; the others only compare with the new cluster i.
            stale = np.flatnonzero(self.active & ((barg == i) | (barg == j)))
            stale = stale[stale != i]
            improve = self.active & (row < best)
            improve[i] = False
            best[improve] = row[improve]
            barg[improve] = i
            if stale.size:
                blk = self.rows(stale)
                best[stale] = blk.min(axis=1)
                barg[stale] = blk.argmin(axis=1)
        return merges, merge_link, merge_size

    def premerge(self, labels: np.ndarray):
        """Merge the nodes of each label ≥ 0 into one cluster (the lowest node index keeps it), whatever their
        linkage; the dendrogram records these merges with linkage NaN."""
        merges, merge_link, merge_size = [], [], []
        step = 0
        for lab in np.unique(labels[labels >= 0]):
            nodes = np.flatnonzero(labels == lab)
            i = int(nodes[0])
            for j in nodes[1:]:
                self._merge(i, int(j))
                merges.append((int(self.dendro[i]), int(self.dendro[j])))
                merge_link.append(float("nan"))
                merge_size.append(int(self.size[i]))
                self.dendro[i] = self.n + step
                step += 1
        return merges, merge_link, merge_size

    def _merge(self, i: int, j: int) -> None:
        for m in (self.K, self.W, self.S):
            if m is not None:
                m[i, :] += m[j, :]
                m[:, i] += m[:, j]
                m[j, :] = 0.0
                m[:, j] = 0.0
        self.out[i] += self.out[j]
        self.size[i] += self.size[j]
        self.label[i] = max(self.label[i], self.label[j])
        self.active[j] = False
        self.assign[self.assign == j] = i


def _identities(assign: np.ndarray, inherit: np.ndarray, constraint: np.ndarray, next_id: int):
    """Give every final cluster an identity: the one most of its constraint-labelled nodes carry (else the one most
    of its inherited labels carry); when several claim one identity the largest cluster keeps it [D, docs/ogahc.md]."""
    clusters, members = np.unique(assign, return_inverse=True)
    sizes = np.bincount(members)
    claims = []  # (claimed identity, sizes, votes, cluster)
    for c in range(clusters.shape[0]):
        mask = members == c
        claim, votes = -1, 0
        for lab in (constraint[mask], inherit[mask]):
            lab = lab[lab >= 0]
            if lab.size:
                ids, cnt = np.unique(lab, return_counts=True)
                k = int(np.argmax(cnt))  # ties: the smaller identity
                claim, votes = int(ids[k]), int(cnt[k])
                break
        claims.append((claim, int(sizes[c]), votes, c))
    ident = np.full(clusters.shape[0], -1, dtype=np.int64)
    taken = set()
    # The largest claimant wins; then more votes; then the cluster with the lowest node index.
    for claim, _, _, c in sorted(claims, key=lambda t: (-t[1], -t[2], t[3])):
        if claim >= 0 and claim not in taken:
            ident[c] = claim
            taken.add(claim)
    for c in range(clusters.shape[0]):  # clusters ordered by their lowest node index
        if ident[c] < 0:
            ident[c] = next_id
            next_id += 1
    return ident[members], next_id


# --------------------------------------------------------------------------------------------------- public API
def ogahc(
    graph: TransitionGraph,
    linkage: str,
    psi: float | None = None,
    previous: Partition | None = None,
    zeta: float = DEFAULT_ZETA,
    *,
    reading: str = "wilson",
    z: float = DEFAULT_Z,
    min_cluster_size: int = DEFAULT_MIN_CLUSTER_SIZE,
    min_skill_count: float | None = None,
    skill_ratio: float | None = None,
    undo_splits: bool = False,
    prune: bool = DEFAULT_PRUNE,
    core_constraints: bool = False,
    prune_by: str = "evidence",
    keep_cores: bool = False,
) -> Partition:
    """Partition `graph`'s nodes so that no cluster's inner linkage exceeds ψ (greedy bottom-up).

    linkage: "random_walk" (multi-valley) or "mean_shortest_path" (octopus). psi=None: `DEFAULT_PSI[linkage]`.
    previous: the last Partition; its node positions give the pre-partition and cannot-link constraints.
    zeta: a node farther than ζ (scaled state units) from its nearest previous node gets no label.
    reading / z: random_walk crossing-probability reading ("wilson", "count", "node_mean") and the Wilson z.
    min_cluster_size: clusters with at least this many nodes are established (hand on labels, make skills).
    min_skill_count, skill_ratio, prune: the skill rule of `skills` (None = DEFAULT_MIN_SKILL_COUNT /
        DEFAULT_SKILL_RATIO); the evidence for a skill accumulates over invocations while both clusters stay
        established.
    undo_splits: after the constrained agglomeration, go on merging whole clusters without the cannot-link
        constraints while their linkage is ≤ ψ: a split made on an earlier, sparser graph that the current graph
        contradicts is undone (the larger cluster keeps its identity).
    keep_cores: the agglomeration starts from the pre-partition: the nodes that carry one established cluster's
        constraint label start as one cluster (must-link as well as cannot-link), so an established cluster's core
        never splits; the other nodes start as singletons.
    """
    if linkage not in LINKAGES:
        raise ValueError(f"unknown linkage {linkage!r}; choose one of {LINKAGES}")
    if reading not in READINGS:
        raise ValueError(f"unknown random_walk reading {reading!r}; choose one of {READINGS}")
    if prune_by not in PRUNE_BY:
        raise ValueError(f"unknown prune_by {prune_by!r}; choose one of {PRUNE_BY}")
    for name, flag in (("undo_splits", undo_splits), ("prune", prune), ("core_constraints", core_constraints),
                       ("keep_cores", keep_cores)):
        if not isinstance(flag, bool | np.bool_):
            raise TypeError(f"{name} must be a bool, got {flag!r}")
    z = float(z)
    if not (math.isfinite(z) and z >= 0.0):
        raise ValueError(f"z must be finite and >= 0, got {z}")
    zeta = float(zeta)
    if not (math.isfinite(zeta) and zeta > 0.0):
        raise ValueError(f"zeta must be finite and > 0, got {zeta}")
    if (
        isinstance(min_cluster_size, bool)
        or not isinstance(min_cluster_size, int | np.integer)
        or min_cluster_size < 1
    ):
        raise ValueError(f"min_cluster_size must be a positive integer, got {min_cluster_size!r}")
    psi = _check_psi(linkage, DEFAULT_PSI[linkage] if psi is None else psi)
    min_skill_count = DEFAULT_MIN_SKILL_COUNT if min_skill_count is None else min_skill_count
    skill_ratio = DEFAULT_SKILL_RATIO if skill_ratio is None else skill_ratio
    _check_skill_rule(min_skill_count, skill_ratio)
    _check_graph(graph)

    n = graph.n_nodes
    inherit, constraint = _prelabel(graph, previous, zeta, core_constraints)
    counts = np.asarray(sp.csr_matrix(graph.counts).toarray(), dtype=np.float64)
    weights = None
    dist = None
    if linkage == "random_walk" and reading == "node_mean":
        weights = np.asarray(graph.weights.toarray(), dtype=np.float64)
    if linkage == "mean_shortest_path":
        adj = sp.csr_matrix(graph.counts) if n else sp.csr_matrix((0, 0))
        dist = shortest_path(adj, directed=False, unweighted=True) if n else np.zeros((0, 0))
    agg = _Agglomerator(counts, constraint, linkage, reading, z, weights, dist)
    merges, merge_link, merge_size = agg.premerge(constraint) if keep_cores else ([], [], [])
    more = agg.run(psi, step=len(merges))
    merges, merge_link, merge_size = merges + more[0], merge_link + more[1], merge_size + more[2]
    if undo_splits and constraint.max(initial=-1) >= 0:
        agg.label[:] = -1
        more = agg.run(psi, step=len(merges))
        merges, merge_link, merge_size = merges + more[0], merge_link + more[1], merge_size + more[2]

    next_id = previous.next_id if previous is not None else 0
    labels, next_id = _identities(agg.assign, inherit, constraint, next_id)
    ids, cnt = np.unique(labels, return_counts=True)
    established = ids[cnt >= min_cluster_size].astype(np.int64)
    inherited = {}
    if previous is not None:
        est_set = set(established.tolist())
        inherited = {ab: c for ab, c in previous.evidence.items() if ab[0] in est_set and ab[1] in est_set}
    part = Partition(
        labels=labels,
        nodes=np.array(graph.nodes, dtype=np.float64),
        established=established,
        merges=np.asarray(merges, dtype=np.int64).reshape(-1, 2),
        merge_linkage=np.asarray(merge_link, dtype=np.float64),
        merge_size=np.asarray(merge_size, dtype=np.int64),
        prelabels=constraint,
        next_id=int(next_id),
        linkage=linkage,
        psi=psi,
        min_cluster_size=int(min_cluster_size),
        inherited_evidence=inherited,
        min_skill_count=float(min_skill_count),
        skill_ratio=float(skill_ratio),
        prune=bool(prune),
        prune_by=prune_by,
        boundary=_boundary(labels, graph.counts),
    )
    ev = _evidence(part, graph, history=True)
    return dataclasses.replace(part, evidence=ev, skills=tuple(skills(part, graph)))


def _check_skill_rule(min_count, ratio) -> None:
    if not (math.isfinite(float(min_count)) and float(min_count) > 0):
        raise ValueError(f"min_skill_count must be a positive number, got {min_count!r}")
    if not (math.isfinite(float(ratio)) and 0.0 <= float(ratio) <= 1.0):
        raise ValueError(f"skill_ratio must lie in [0, 1], got {ratio!r}")


def _evidence(partition: Partition, graph: TransitionGraph, history: bool) -> dict:
    """{(a, b): pooled exemplar transitions} for established a < b, plus the inherited evidence if `history`."""
    out = dict(partition.inherited_evidence) if history else {}
    est = np.asarray(partition.established)
    if est.size < 2:
        return out
    m = cluster_counts(partition, graph)
    pos = np.searchsorted(partition.cluster_ids, est)
    m = m[np.ix_(pos, pos)]
    m = m + m.T
    for i, j in zip(*np.nonzero(np.triu(m, 1)), strict=True):
        key = (int(est[i]), int(est[j]))
        out[key] = out.get(key, 0.0) + float(m[i, j])
    return out


def skills(
    partition: Partition,
    graph: TransitionGraph,
    min_count: float | None = None,
    ratio: float | None = None,
    history: bool = True,
    prune: bool | None = None,
    prune_by: str | None = None,
) -> list[tuple[int, int]]:
    """Skill prototypes (paper §3.2.2): (source, target) for each ordered pair of distinct established clusters that
    are joined: their pooled exemplar transitions (both directions; with `history`, summed over the invocations
    while both clusters stayed established) number at least `min_count` and at least `ratio` times the strongest
    connection of either cluster; with `prune`, a pair is then dropped when a third cluster is joined to both
    more strongly (`relative_neighbours`). None takes the partition's `min_skill_count` / `skill_ratio` / `prune`;
    min_count=1, ratio=0, history=False, prune=False is the paper's rule (any edge).

    Identities are those of `partition.labels`; the list is sorted.
    """
    _check_graph(graph)
    if partition.n_nodes != graph.n_nodes:
        raise ValueError(f"partition has {partition.n_nodes} nodes, the graph {graph.n_nodes}")
    min_count = partition.min_skill_count if min_count is None else min_count
    ratio = partition.skill_ratio if ratio is None else ratio
    _check_skill_rule(min_count, ratio)
    ev = _evidence(partition, graph, history)
    strongest: dict[int, float] = {}
    for (a, b), c in ev.items():
        strongest[a] = max(strongest.get(a, 0.0), c)
        strongest[b] = max(strongest.get(b, 0.0), c)
    kept = {(a, b): c for (a, b), c in ev.items()
            if c >= float(min_count) and c >= float(ratio) * max(strongest[a], strongest[b])}
    prune_by = partition.prune_by if prune_by is None else prune_by
    if prune_by not in PRUNE_BY:
        raise ValueError(f"unknown prune_by {prune_by!r}; choose one of {PRUNE_BY}")
    if partition.prune if prune is None else prune:
        if prune_by == "evidence":
            kept = relative_neighbours(kept)
        else:
            kept = relative_neighbours_by_distance(kept, cluster_centres(partition))
    return sorted([(a, b) for a, b in kept] + [(b, a) for a, b in kept])


def relative_neighbours(strength: dict) -> dict:
    """Keep a pair {a, b} unless some third cluster c is joined to both more strongly than a is to b
    (min(s(a, c), s(c, b)) > s(a, b)): the relative neighbourhood rule on the cluster graph [D]. Two regions that
    meet only where a common neighbour meets both (diagonal valleys at the point where four valleys touch, or two
    valleys seen joined across a third) are not adjacent; the pairs of a grid of regions are the grid's edges."""
    def s(a, b):
        return strength.get((min(a, b), max(a, b)), 0.0)

    ids = sorted({x for ab in strength for x in ab})
    return {(a, b): v for (a, b), v in strength.items()
            if not any(min(s(a, c), s(c, b)) > v for c in ids if c != a and c != b)}


def cluster_centres(partition: Partition) -> dict[int, np.ndarray]:
    """{identity: mean node position} of the established clusters (scaled state units)."""
    nodes = np.asarray(partition.nodes, dtype=np.float64)
    return {int(c): nodes[partition.labels == c].mean(axis=0) for c in np.asarray(partition.established)
            if np.any(partition.labels == c)}


def relative_neighbours_by_distance(pairs: dict, centres: dict) -> dict:
    """Keep a pair {a, b} unless some third cluster's centre c lies nearer to both centres than they lie to each
    other (max(d(a, c), d(c, b)) < d(a, b)): the relative neighbourhood graph of the cluster centres [D]. Unlike
    the evidence reading, it does not depend on how often the agent crossed between the clusters."""
    ids = sorted(centres)
    def d(a, b):
        return float(np.linalg.norm(centres[a] - centres[b]))

    return {(a, b): v for (a, b), v in pairs.items()
            if not any(max(d(a, c), d(c, b)) < d(a, b) for c in ids if c != a and c != b)}


def cluster_counts(partition: Partition, graph: TransitionGraph) -> np.ndarray:
    """(k, k) exemplar-transition counts between the clusters, rows/cols ordered as `partition.cluster_ids`."""
    if partition.n_nodes != graph.n_nodes:
        raise ValueError(f"partition has {partition.n_nodes} nodes, the graph {graph.n_nodes}")
    ids = partition.cluster_ids
    li = np.searchsorted(ids, partition.labels)
    coo = sp.coo_matrix(graph.counts)
    out = np.zeros((ids.size, ids.size))
    np.add.at(out, (li[coo.row], li[coo.col]), coo.data)
    return out


def node_cluster(partition: Partition, states: np.ndarray | None = None) -> np.ndarray:
    """Cluster identity of NN(s) for each state (k, dim); with `states=None` the identity of each partition node."""
    if states is None:
        return partition.labels.copy()
    states = np.asarray(states, dtype=np.float64)
    single = states.ndim == 1
    states = np.atleast_2d(states)
    if states.shape[-1] != partition.nodes.shape[1]:
        raise ValueError(
            f"states have dimension {states.shape[-1]}, the partition's nodes {partition.nodes.shape[1]}"
        )
    if partition.n_nodes == 0:
        raise ValueError("the partition has no nodes")
    _, idx = cKDTree(partition.nodes).query(states, k=1)
    out = partition.labels[idx]
    return out[0] if single else out
