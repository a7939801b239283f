"""How well a discovered skill set matches the multi-valley's valleys (paper §4.1.2, Fig. 4).

The paper's agent finds each valley as one cluster and one skill per ordered pair of adjacent valleys (8 on the
2 × 2 domain). `assess` reads one seed's partition against the valley of every graph node and says whether that
holds: every visited valley is exactly one established cluster of purity ≥ a threshold, and the skills are exactly
the ordered pairs of adjacent visited valleys. Host-side numpy.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np

from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.scaling import unscale

CAUSES = ("exact", "unexplored", "split", "mixed", "skills")


def adjacent_pairs(n_valleys: int, valleys: Sequence[int] | None = None) -> set[tuple[int, int]]:
    """Ordered pairs (a, b) of valleys of the n × n grid that share a saddle (one grid step apart), optionally
    restricted to `valleys`. Valley index i + n·j as `MultiValley.valley_index`."""
    keep = None if valleys is None else {int(v) for v in valleys}
    out = set()
    for a in range(n_valleys * n_valleys):
        ia, ja = a % n_valleys, a // n_valleys
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            i, j = ia + di, ja + dj
            if 0 <= i < n_valleys and 0 <= j < n_valleys:
                b = i + n_valleys * j
                if keep is None or (a in keep and b in keep):
                    out.add((a, b))
    return out


def node_valleys(env: MultiValley, nodes_scaled: np.ndarray) -> np.ndarray:
    """(n,) valley index of each node given in [0, 1]-scaled state units (n, 4)."""
    raw = np.asarray(unscale(np.asarray(nodes_scaled, np.float64), env.bounds))
    return np.asarray(env.valley_index(raw[:, :2]), np.int64)


def assess(
    labels: np.ndarray,
    established: np.ndarray,
    skills: Sequence[tuple[int, int]],
    valleys: np.ndarray,
    n_valleys: int,
    visited: Sequence[int] | None = None,
    min_purity: float = 0.9,
    min_cluster_size: int | None = None,
) -> dict:
    """One seed's discovery against the valleys.

    labels (n,) cluster identity per node; established: identities of the established clusters; skills: (source,
    target) identities; valleys (n,) valley index per node; visited: the valleys the agent entered (default: those
    holding a node). Returns a JSON-ready dict: clusters {identity: {size, valley, purity}} for the established
    ones, skills as valley pairs, the non-adjacent ones, the adjacent pairs missing, and `exact` — every visited
    valley is one established cluster of purity ≥ min_purity and the skills are exactly the adjacent pairs."""
    labels = np.asarray(labels)
    valleys = np.asarray(valleys)
    if labels.shape != valleys.shape:
        raise ValueError(f"labels {labels.shape} and valleys {valleys.shape} must have one entry per node")
    visited = sorted({int(v) for v in (np.unique(valleys) if visited is None else visited)})
    clusters, owner = {}, {}
    for c in sorted(int(x) for x in np.asarray(established).ravel()):
        v = valleys[labels == c]
        if v.size == 0:
            continue
        val, num = Counter(v.tolist()).most_common(1)[0]
        owner[c] = int(val)
        clusters[c] = {"size": int(v.size), "valley": int(val), "purity": float(num / v.size)}
    pairs = [(owner.get(int(a), -1), owner.get(int(b), -1)) for a, b in skills]
    adjacent = adjacent_pairs(n_valleys, visited)
    found = set(pairs)
    owners = [clusters[c]["valley"] for c in clusters]
    one_each = sorted(owners) == visited  # one established cluster per visited valley, none elsewhere
    pure = all(c["purity"] >= min_purity for c in clusters.values())
    all_adjacent = adjacent_pairs(n_valleys)
    nonadjacent = sorted({p for p in pairs if p not in all_adjacent})
    exact = bool(one_each and pure and len(pairs) == len(found) and found == adjacent)
    per_valley = np.bincount(valleys[valleys >= 0], minlength=n_valleys * n_valleys) if valleys.size else []
    if exact:
        cause = "exact"
    elif min_cluster_size is not None and any(per_valley[v] < min_cluster_size for v in visited):
        cause = "unexplored"
    elif len(owners) != len(set(owners)):
        cause = "split"
    elif not (one_each and pure):
        cause = "mixed"
    else:
        cause = "skills"
    return {
        "n_nodes": int(labels.size),
        "n_clusters": int(np.unique(labels).size),
        "n_established": len(clusters),
        "clusters": {str(c): d for c, d in clusters.items()},
        "min_purity": min((c["purity"] for c in clusters.values()), default=float("nan")),
        "visited": visited,
        "n_skills": len(pairs),
        "skills": sorted([list(p) for p in pairs]),
        "nonadjacent_skills": [list(p) for p in nonadjacent],
        "missing_skills": sorted([list(p) for p in adjacent - found]),
        "nodes_per_valley": [int(x) for x in per_valley],
        "clusters_ok": bool(one_each and pure),
        "exact": exact,
        "cause": cause,
    }


def summarise(per_seed: Sequence[dict]) -> dict:
    """Shares over seeds: exact skill sets, clusters right, any non-adjacent skill."""
    n = len(per_seed)
    if n == 0:
        raise ValueError("no seeds to summarise")
    return {
        "n_seeds": n,
        "exact_share": sum(d["exact"] for d in per_seed) / n,
        # exact with every valley of the layout visited (the paper's four clusters and eight skills on 2 x 2)
        "exact_all_share": sum(d["exact"] and len(d["visited"]) == len(d["nodes_per_valley"]) for d in per_seed) / n,
        "clusters_ok_share": sum(d["clusters_ok"] for d in per_seed) / n,
        "nonadjacent_seeds": sum(bool(d["nonadjacent_skills"]) for d in per_seed),
        "skills_per_seed": [d["n_skills"] for d in per_seed],
        "established_per_seed": [d["n_established"] for d in per_seed],
        "causes": {c: sum(d.get("cause") == c for d in per_seed) for c in CAUSES},
    }
