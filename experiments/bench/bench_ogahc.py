"""Benchmark: OGAHC on transition-graph-like graphs of 200, 500 and 1 000 nodes (target: < 1 s at 500 nodes).

Synthetic graphs shaped like IFIGE's: nodes uniform in [0, 1]^4, each node holds 25 exemplar transitions whose
edges go to one of its 8 nearest nodes (so every row sums to 25 and the graph is locally dense). Timed: one call
without history and one call with the previous partition (constraints), for both linkages, and for the random walk
with the multi-valley agent's settings (core constraints, skills pruned by cluster centres).

    .venv/bin/python experiments/bench/bench_ogahc.py [--quick] [--repeats 3]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from imrl_jax.graph.ogahc import ogahc
from imrl_jax.graph.transition_graph import TransitionGraph


def synthetic_graph(
    n: int, seed: int = 0, n_exemplars: int = 25, k: int = 8, dim: int = 4
) -> TransitionGraph:
    rng = np.random.default_rng(seed)
    nodes = rng.random((n, dim))
    _, nn = cKDTree(nodes).query(nodes, k=k + 1)
    src = np.repeat(np.arange(n), n_exemplars)
    dst = nn[src, rng.integers(1, k + 1, src.size)]
    c = sp.csr_matrix((np.ones(src.size), (src, dst)), shape=(n, n))
    return TransitionGraph(nodes=nodes, counts=c, action_counts=(c,))


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    sizes = [200] if args.quick else [200, 500, 1000]
    repeats = 1 if args.quick else args.repeats
    print(f"{'nodes':>6} {'linkage':>19} {'clusters':>8} {'first call s':>12} {'with previous s':>15}")
    for n in sizes:
        g = synthetic_graph(n)
        agent = {"core_constraints": True, "prune_by": "centres"}  # OGAHCConfig's multi-valley settings
        for name, linkage, kw in (("random_walk", "random_walk", {}), ("mean_shortest_path", "mean_shortest_path", {}),
                                  ("random_walk agent", "random_walk", agent)):
            p = ogahc(g, linkage, **kw)
            t1 = best_of(lambda g=g, linkage=linkage, kw=kw: ogahc(g, linkage, **kw), repeats)
            t2 = best_of(lambda g=g, linkage=linkage, kw=kw, p=p: ogahc(g, linkage, previous=p, **kw), repeats)
            print(f"{n:>6} {name:>19} {p.n_clusters:>8} {t1:>12.3f} {t2:>15.3f}", flush=True)


if __name__ == "__main__":
    main()
