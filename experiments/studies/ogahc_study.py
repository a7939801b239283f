"""Evidence study for the OGAHC random-walk linkage reading (docs/ogahc.md).

Uniform random exploration of the 2×2 multi-valley domain from rest at the centre of valley 0, IFIGE on the scaled
states (α = 0.25, ζ = 0.3, n_v = 25), OGAHC every 5 000 steps with constraints carried from call to call (the
paper's procedure, §4.1.2) for every reading × ψ, and also one call on the final graph without history. For each
seed and exploration length it reports the clusters, their valley purity and the skills.

    .venv/bin/python experiments/studies/ogahc_study.py          # 5 seeds × 150 000 steps, writes the table
    .venv/bin/python experiments/studies/ogahc_study.py --quick  # 2 seeds × 30 000 steps (smoke run)

Graph snapshots are cached under --cache (one npz per seed and step), so readings can be added cheaply.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections import Counter

import numpy as np
from tqdm import tqdm

from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.random_walk import random_walk
from imrl_jax.envs.scaling import unscale
from imrl_jax.graph.ifige import IFIGE
from imrl_jax.graph.ogahc import cluster_counts, ogahc, skills
from imrl_jax.graph.transition_graph import TransitionGraph

PERIOD = 5_000  # §4.1.2: skill discovery every 5 000 steps

# (name, reading, z, psi, min_cluster_size): the readings of the random-walk linkage (docs/ogahc.md) and the
# establishment size
CONFIGS = (
    [("node-mean", "node_mean", 0.0, psi, 20) for psi in (-0.1, -0.075, -0.05)]
    + [("count z=0", "count", 0.0, psi, 20) for psi in (-0.1, -0.075, -0.05)]
    + [("wilson z=3", "wilson", 3.0, psi, m) for m in (20, 30, 40) for psi in (-0.1, -0.075, -0.05)]
)
# skill rules compared: (name, min_count, ratio, history); "default" = the module's defaults
SKILL_RULES = (("default", None, None, True), ("paper", 1, 0.0, False), ("count10", 10, 0.0, True))
ADJACENT = {(0, 1), (1, 0), (0, 2), (2, 0), (1, 3), (3, 1), (2, 3), (3, 2)}


def node_valleys(nodes: np.ndarray) -> np.ndarray:
    env = MultiValley()
    return np.asarray(env.valley_index(unscale(nodes, env.bounds)[:, :2]))


def collect(seed: int, n_steps: int, cache: str) -> list[str]:
    """IFIGE snapshots every PERIOD steps for one seed (cached)."""
    os.makedirs(cache, exist_ok=True)
    paths = [os.path.join(cache, f"seed{seed}_step{t}.npz") for t in range(PERIOD, n_steps + 1, PERIOD)]
    if all(os.path.exists(p) for p in paths):
        return paths
    states, actions = random_walk([seed], n_steps)
    s, a = states[0], actions[0]
    graph = IFIGE(4, start_state=s[0])
    for t, path in zip(range(PERIOD, n_steps + 1, PERIOD), paths, strict=True):
        lo = t - PERIOD
        graph.update(s[lo:t], a[lo:t], s[lo + 1 : t + 1])
        if os.path.exists(path):
            continue
        tg = graph.transition_graph()
        coo = tg.counts.tocoo()
        tmp = path + ".tmp.npz"
        np.savez(
            tmp,
            nodes=tg.nodes,
            row=coo.row,
            col=coo.col,
            data=coo.data,
            visited=np.unique(
                np.asarray(MultiValley().valley_index(unscale(s[: t + 1], MultiValley().bounds)[:, :2]))
            ),
        )
        os.replace(tmp, path)
    return paths


def load_graph(path: str) -> tuple[TransitionGraph, np.ndarray]:
    import scipy.sparse as sp

    z = np.load(path, allow_pickle=False)
    n = z["nodes"].shape[0]
    c = sp.csr_matrix((z["data"], (z["row"], z["col"])), shape=(n, n))
    return TransitionGraph(nodes=z["nodes"], counts=c, action_counts=(c,)), z["visited"]


def assess(partition, graph) -> dict:
    """Clusters, established clusters, their purity and valleys, skills (and diagonal ones) per skill rule."""
    valleys = node_valleys(graph.nodes)
    est = partition.established.tolist()
    purity, owner = [], {}
    for c in est:
        v = valleys[partition.labels == c]
        val, num = Counter(v.tolist()).most_common(1)[0]
        owner[c] = val
        purity.append(num / v.size)
    clusters_ok = len(est) == 4 and len(set(owner.values())) == 4 and min(purity) >= 0.85
    out = dict(
        n_clusters=partition.n_clusters,
        n_est=len(est),
        purity=min(purity) if purity else float("nan"),
        clusters_ok=clusters_ok,
    )
    for name, k, ratio, history in SKILL_RULES:
        sk = skills(partition, graph, min_count=k, ratio=ratio, history=history)
        diag = sum(1 for a, b in sk if (owner[a], owner[b]) not in ADJACENT)
        out[f"skills_{name}"] = len(sk)
        out[f"ok_{name}"] = clusters_ok and len(sk) == 8 and diag == 0
    # pooled exemplar-transition counts between established clusters, split by valley adjacency
    m = cluster_counts(partition, graph)
    pos = np.searchsorted(partition.cluster_ids, est)
    m = m[np.ix_(pos, pos)]
    m = m + m.T
    adj, diag = [], []
    for a in range(len(est)):
        for b in range(a + 1, len(est)):
            pair = (owner[est[a]], owner[est[b]])
            if pair[0] != pair[1]:
                (adj if pair in ADJACENT else diag).append(float(m[a, b]))
    out["adj_counts"], out["diag_counts"] = adj, diag
    return out


def main():
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=150_000)
    ap.add_argument("--lengths", type=str, default="50000,100000,150000")
    ap.add_argument("--cache", type=str, default="results/ogahc_study/graphs")
    ap.add_argument("--out", type=str, default="results/ogahc_study/table.md")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", type=str, default="", help="run configs whose 'name psi m' contains this")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.steps, args.lengths = 2, 30_000, "15000,30000"
    lengths = [int(x) for x in args.lengths.split(",")]
    os.makedirs(args.cache, exist_ok=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)

    seeds = list(range(args.seeds))
    snaps = {}
    for seed in tqdm(seeds, desc="graphs", unit="seed"):
        snaps[seed] = collect(seed, args.steps, args.cache)

    picked = [c for c in CONFIGS if not args.only or args.only in f"{c[0]} {c[3]} {c[4]}"]
    if not picked:
        raise SystemExit(f"--only {args.only!r} matches no setting; settings read like "
                         f"{CONFIGS[0][0]!r} {CONFIGS[0][3]} {CONFIGS[0][4]}")
    rows = []
    for name, reading, z, psi, mcs in tqdm(picked, desc="settings", unit="setting"):
        for mode in ("incremental", "one call"):
            per_len = {t: [] for t in lengths}
            first_ok = []  # per seed: first step from which every later call is right (incremental)
            for seed in seeds:
                prev, since = None, None
                for path in snaps[seed]:
                    t = int(path.rsplit("step", 1)[1].split(".")[0])
                    if mode == "one call" and t not in lengths:
                        continue
                    g, visited = load_graph(path)
                    p = ogahc(
                        g,
                        "random_walk",
                        psi=psi,
                        previous=prev if mode == "incremental" else None,
                        reading=reading,
                        z=z,
                        min_cluster_size=mcs,
                    )
                    prev = p
                    r = assess(p, g)
                    since = (since or t) if r["ok_default"] else None
                    if t in lengths:
                        r["visited"], r["nodes"] = len(visited), g.n_nodes
                        per_len[t].append(r)
                first_ok.append(since)
            rows.append((name, psi, mcs, mode, per_len, first_ok))
            summary = "; ".join(
                f"{t // 1000}k: ok {sum(r['ok_default'] for r in rs)}/{len(rs)}" for t, rs in per_len.items()
            )
            tqdm.write(f"{name:11s} psi={psi:+.3f} m={mcs} {mode:11s} {summary} stable-from {first_ok}")

    with open(args.out, "w") as f:
        f.write(
            f"Seeds {seeds}; exploration lengths {lengths}; OGAHC every {PERIOD} steps with constraints carried "
            "(incremental) or one call on that graph without history.\n\n"
        )
        f.write(
            "Cell: `a/b/c` = seeds (of all) with exactly 4 established clusters on 4 distinct valleys, purity >= "
            "0.85, 8 skills and no diagonal skill, under the skill rules default (accumulated evidence >= 10 and >= "
            "0.15 x strongest) / paper (any edge now) / count10 (accumulated >= 10); `[..]` established clusters "
            "per seed; `p` the lowest purity over seeds; `n` the most clusters incl. unestablished fragments.\n\n"
        )
        f.write(
            "| reading | ψ | m | mode | "
            + " | ".join(f"{t // 1000}k steps" for t in lengths)
            + " | stable from (incr.) |\n"
        )
        f.write("|---|---|---|---|" + "---|" * len(lengths) + "---|\n")
        for name, psi, mcs, mode, per_len, first_ok in rows:
            cells = []
            for t in lengths:
                rs = per_len[t]
                oks = "/".join(str(sum(r[f"ok_{name}"] for r in rs)) for name, *_ in SKILL_RULES)
                est = ",".join(str(r["n_est"]) for r in rs)
                pur = min(r["purity"] for r in rs)
                cells.append(f"{oks} of {len(rs)} [{est}] p {pur:.2f} n {max(r['n_clusters'] for r in rs)}")
            stable = (
                ",".join("-" if x is None else f"{x // 1000}k" for x in first_ok)
                if mode == "incremental"
                else ""
            )
            f.write(f"| {name} | {psi} | {mcs} | {mode} | " + " | ".join(cells) + f" | {stable} |\n")
        ref = rows[0][4]
        f.write(
            "\nNodes per seed: "
            + "; ".join(f"{t // 1000}k: " + ",".join(str(r["nodes"]) for r in ref[t]) for t in lengths)
            + "\n"
        )
        f.write(
            "Valleys visited per seed: "
            + "; ".join(f"{t // 1000}k: " + ",".join(str(r["visited"]) for r in ref[t]) for t in lengths)
            + "\n"
        )
        for name, psi, mcs, mode, per_len, _ in rows:
            if (name, mode) == ("wilson z=3", "incremental"):
                for t in lengths:
                    adj = [c for r in per_len[t] for c in r["adj_counts"]]
                    diag = [c for r in per_len[t] for c in r["diag_counts"]]
                    f.write(
                        f"Pooled exemplar transitions between established clusters ({name}, ψ {psi}, m {mcs}, "
                        f"{t // 1000}k): adjacent valleys min {min(adj, default=float('nan')):.0f} "
                        f"(zero in {sum(c == 0 for c in adj)} pairs), diagonal max "
                        f"{max(diag, default=float('nan')):.0f}\n"
                    )
    print(open(args.out).read())


if __name__ == "__main__":
    main()
