"""Does skill discovery find the valleys? Clusters, purity and skills per seed (paper §4.1.2, Fig. 4).

Runs the developmental period (or uniform random exploration, `--source random`) and, at the end (and at each
`--at` step), reads every seed's graph and partition against the valley of each node: the established clusters,
their purity by valley, the skills as valley pairs, and whether the skill set is exactly the adjacent pairs of the
visited valleys (imrl_jax.analysis.discovery).

    python experiments/studies/discovery_check.py --seeds 0-19 --steps 150000 --motivation novelty \
        --at 50000 --out results/discovery/novelty
    python experiments/studies/discovery_check.py --seeds 0-4 --steps 300000 --n-valleys 3 --source random \
        --out results/discovery/random3

Writes DIR/discovery.npz (the last step; DIR/discovery_<step>.npz for each `--at` step) with, per seed k:
nodes/k (n, 4) the graph's nodes in the environment's raw units (x, y, vx, vy), labels/k (n,) cluster identity,
established/k the established identities, skills/k (m, 2) (source, target) identities, visited/k the valleys
entered; and DIR/discovery.json with the per-seed summaries and the shares over seeds. Development runs are
cached under --runs (the agent's own cache, keyed by config and seeds); `--replay RUN` re-clusters the graphs such a
run kept (`--keep-graphs`) under this config's OGAHC settings (a rule compared on the same graphs). `--set KEY=VALUE`
overrides a DevelopmentConfig field (dotted) for both sources (IFIGE and OGAHC settings apply to random exploration
too).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from imrl_jax import files
from imrl_jax.agents.development import DevelopmentConfig, discover
from imrl_jax.analysis.discovery import assess, node_valleys, summarise
from imrl_jax.config import with_overrides
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.random_walk import random_walk
from imrl_jax.envs.scaling import unscale
from imrl_jax.graph.ifige import IFIGE
from imrl_jax.graph.transition_graph import TransitionGraph
from imrl_jax.motivation.base import REGISTRY
from imrl_jax.runtime.cores import processes_for
from imrl_jax.runtime.development import run_or_load

log = logging.getLogger(__name__)


def parse_seeds(text: str) -> list[int]:
    """'0-19' or '0,3,5' or '7' -> a list of distinct seeds."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part[1:]:
            lo, hi = part.split("-", 1) if not part.startswith("-") else (part, part)
            out += list(range(int(lo), int(hi) + 1))
        elif part:
            out.append(int(part))
    if not out or len(set(out)) != len(out) or min(out) < 0:
        raise ValueError(f"--seeds must name distinct non-negative seeds, got {text!r}")
    return out


def random_records(cfg: DevelopmentConfig, seeds: list[int], steps: list[int]) -> dict[int, list[dict]]:
    """Uniform random exploration from rest in valley 0; IFIGE on every transition and OGAHC every period, each call
    constrained by the last (the developmental agent's discovery, `discover`). {step: [per-seed record]}."""
    env = MultiValley(cfg.n_valleys)
    period = cfg.ogahc.period
    states, actions = random_walk(seeds, cfg.total_steps, cfg.n_valleys)
    gscale = cfg.graph_scale_vector()
    out: dict[int, list[dict]] = {t: [] for t in steps}
    for k in tqdm(range(len(seeds)), desc="random exploration", unit="seed"):
        s, a = states[k], actions[k]
        if gscale is not None:  # the graph's coordinates (DevelopmentConfig.graph_scale)
            s = np.asarray(s) * gscale
        graph = IFIGE(4, cfg.ifige.alpha, cfg.ifige.zeta, cfg.ifige.n_exemplars, capacity=cfg.node_capacity,
                      n_actions=env.n_actions)
        part = None
        for t in range(period, cfg.total_steps + 1, period):
            graph.update(s[t - period:t], a[t - period:t], s[t - period + 1:t + 1])
            tg = graph.transition_graph()
            part, sk = discover(tg, part, cfg)
            if t in out:
                visited = np.unique(node_valleys(env, states[k][: t + 1]))
                out[t].append(_record(env, tg.nodes, part.labels, part.established, sk, visited, gscale))
    return out


def development_records(cfg: DevelopmentConfig, seeds: list[int], steps: list[int], runs: str,
                        processes: int | None, keep_graphs: bool = False) -> dict[int, list[dict]]:
    """The developmental agent's own graphs and partitions at `steps` (read from its snapshots). keep_graphs: the
    run also keeps the graph of every discovery call (`Results.graphs`, for replaying the clustering)."""
    env = MultiValley(cfg.n_valleys)
    graph_steps = tuple(range(cfg.ogahc.period, cfg.total_steps + 1, cfg.ogahc.period)) if keep_graphs else ()
    cfg = dataclasses.replace(cfg, snapshot_steps=tuple(sorted(set(steps))), graph_steps=graph_steps)
    res = run_or_load(cfg, seeds, root=runs, processes=processes or processes_for(len(seeds)))
    out: dict[int, list[dict]] = {}
    for t in steps:
        snap = files.load_snapshot(Path(res.folder) / f"snapshot_{t}.npz")
        recs = []
        for k in range(len(seeds)):
            graph = IFIGE.from_arrays({key.split("/", 2)[2]: snap[key] for key in snap
                                       if key.startswith(f"ifige/{k}/")})
            nodes = graph.transition_graph().nodes
            if "table/scale" in snap:  # graph coordinates back to the scaled state
                nodes = nodes / np.asarray(snap["table/scale"][k], np.float64)
            labels = np.asarray(snap[f"labels/{k}"])
            ids, cnt = np.unique(labels, return_counts=True)
            est = ids[cnt >= cfg.ogahc.min_cluster_size]
            sl = np.asarray(snap[f"slots/{k}"]).reshape(-1, 3)
            sk = [(int(a), int(b)) for a, b, _ in sl]
            recs.append(_record(env, nodes, labels, est, sk, np.unique(node_valleys(env, nodes))))
        out[t] = recs
    return out


def replay_records(cfg: DevelopmentConfig, folder: str, steps: list[int]) -> dict[int, list[dict]]:
    """The incremental OGAHC with `cfg`'s settings on the graphs a development run kept (`--keep-graphs`): the
    clusters and skills another rule would give on the same graphs, with the agent's behaviour held fixed."""
    env = MultiValley(cfg.n_valleys)
    arrays = files.read_npz(Path(folder) / files.METRICS_FILE)
    graphs: dict[int, dict[int, dict]] = {}
    for key in arrays:
        if key.startswith("graph/"):
            _, step, i, name = key.split("/")
            graphs.setdefault(int(i), {}).setdefault(int(step), {})[name] = arrays[key]
    missing = [t for t in steps if any(t not in seq for seq in graphs.values())] or ([] if graphs else steps)
    if missing:
        raise SystemExit(f"{folder}: no kept graphs at steps {missing} (run it with --keep-graphs)")
    out: dict[int, list[dict]] = {t: [] for t in steps}
    for i in tqdm(sorted(graphs), desc="replay", unit="seed"):
        part = None
        for t in sorted(graphs[i]):
            rec = graphs[i][t]
            n = rec["nodes"].shape[0]
            c = sp.csr_matrix((rec["edge_counts"].astype(np.float64), (rec["edges"][0], rec["edges"][1])),
                              shape=(n, n))
            # kept graphs hold the scaled state; OGAHC works in the graph's coordinates (nodes ⊙ scale)
            scale = rec.get("scale")
            nodes = rec["nodes"].astype(np.float64) * (1.0 if scale is None else scale.astype(np.float64))
            tg = TransitionGraph(nodes=nodes, counts=c, action_counts=(c,))
            if n < 2:
                continue
            part, sk = discover(tg, part, cfg)
            if t in out:
                out[t].append(_record(env, tg.nodes, part.labels, part.established, sk,
                                      np.unique(node_valleys(env, rec["nodes"])), scale))
    return out


def _record(env, nodes_graph, labels, established, skills, visited, scale=None) -> dict:
    """One seed's arrays; nodes_graph in the graph's coordinates (the scaled state ⊙ `scale`, or itself)."""
    nodes_scaled = nodes_graph if scale is None else np.asarray(nodes_graph) / np.asarray(scale, np.float64)
    return {
        "nodes": np.asarray(unscale(np.asarray(nodes_scaled, np.float64), env.bounds), np.float64),
        "labels": np.asarray(labels, np.int64),
        "established": np.asarray(established, np.int64).ravel(),
        "skills": np.asarray(sorted(skills), np.int64).reshape(-1, 2),
        "visited": np.asarray(visited, np.int64).ravel(),
        "valleys": node_valleys(env, nodes_scaled),
    }


def write(folder: Path, name: str, seeds: list[int], recs: list[dict], n_valleys: int, min_purity: float,
          min_cluster_size: int) -> dict:
    arrays = {}
    per_seed = []
    for k, (seed, r) in enumerate(zip(seeds, recs, strict=True)):
        for key in ("nodes", "labels", "established", "skills", "visited"):
            arrays[f"{key}/{k}"] = r[key]
        d = assess(r["labels"], r["established"], [tuple(x) for x in r["skills"]], r["valleys"], n_valleys,
                   visited=r["visited"].tolist(), min_purity=min_purity, min_cluster_size=min_cluster_size)
        per_seed.append({"seed": seed, **d})
    arrays["seeds"] = np.asarray(seeds, np.int64)
    files.write_npz(folder / f"{name}.npz", arrays)
    return {"per_seed": per_seed, **summarise(per_seed)}


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-19", help="seeds, e.g. 0-19 or 0,3,5 (default 0-19)")
    ap.add_argument("--steps", type=int, default=150_000, help="developmental steps (default 150 000)")
    ap.add_argument("--at", type=int, nargs="*", default=[], help="earlier steps to check as well")
    ap.add_argument("--motivation", default="novelty", choices=list(REGISTRY))
    ap.add_argument("--source", default="agent", choices=("agent", "random"),
                    help="the developmental agent (default) or uniform random exploration")
    ap.add_argument("--n-valleys", type=int, default=2, help="valleys per axis (default 2: the paper's 2 x 2)")
    ap.add_argument("--min-purity", type=float, default=0.9, help="purity an established cluster needs (0.9)")
    ap.add_argument("--out", required=True, help="folder for discovery.npz and discovery.json")
    ap.add_argument("--runs", default="results/development", help="where development runs are cached")
    ap.add_argument("--processes", type=int, default=None, help="processes for the agent (default: one per core)")
    ap.add_argument("--keep-graphs", action="store_true",
                    help="the agent's run keeps the graph of every discovery call (for replaying the clustering)")
    ap.add_argument("--replay", default=None, metavar="RUN",
                    help="re-cluster the graphs a development run folder kept (--keep-graphs) with this config's "
                         "OGAHC settings instead of running anything")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a DevelopmentConfig value (dotted, repeatable)")
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
        cfg = with_overrides(DevelopmentConfig.for_steps(args.steps, motivation=args.motivation,
                                                         n_valleys=args.n_valleys), args.set)
    except (TypeError, ValueError) as e:
        ap.error(str(e))
    steps = sorted({*args.at, args.steps})
    bad = [t for t in steps if t < 1 or t > args.steps or t % cfg.ogahc.period]
    if bad:
        ap.error(f"--at steps must be multiples of the discovery period {cfg.ogahc.period} within --steps, "
                 f"got {bad}")
    if not 0.0 < args.min_purity <= 1.0:
        ap.error(f"--min-purity must lie in (0, 1], got {args.min_purity}")
    out = Path(args.out)
    try:
        files.check_writable(out)
    except files.FileFormatError as e:
        raise SystemExit(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)

    if args.replay:
        records = replay_records(cfg, args.replay, steps)
        seeds = [int(x) for x in files.read_json(Path(args.replay) / files.CONFIG_FILE)["seeds"]]
    elif args.source == "random":
        records = random_records(cfg, seeds, steps)
    else:
        records = development_records(cfg, seeds, steps, args.runs, args.processes, args.keep_graphs)
    source = f"replay {args.replay}" if args.replay else args.source
    report = {"source": source, "motivation": args.motivation if args.source == "agent" else None,
              "n_valleys": args.n_valleys, "min_purity": args.min_purity, "overrides": args.set, "steps": {}}
    for t in steps:
        name = "discovery" if t == args.steps else f"discovery_{t}"
        rep = write(out, name, seeds, records[t], args.n_valleys, args.min_purity, cfg.ogahc.min_cluster_size)
        report["steps"][str(t)] = rep
        print(f"\n== step {t}: exact skill set with every valley found on {rep['exact_all_share']:.0%} of "
              f"{rep['n_seeds']} seeds (exact for the visited valleys on {rep['exact_share']:.0%}), clusters "
              f"right on {rep['clusters_ok_share']:.0%}, a non-adjacent skill on {rep['nonadjacent_seeds']}; causes "
              + ", ".join(f"{k} {v}" for k, v in rep["causes"].items()))
        for d in rep["per_seed"]:
            cl = " ".join(f"{c['valley']}:{c['size']}/{c['purity']:.2f}" for c in d["clusters"].values())
            print(f"seed {d['seed']:3d}  nodes {d['n_nodes']:4d}  clusters {d['n_clusters']:3d}  est {cl:<40s} "
                  f"skills {d['n_skills']:2d}  {d['cause']}"
                  f"{' missing ' + str(d['missing_skills']) if d['missing_skills'] else ''}"
                  f"{' NONADJ ' + str(d['nonadjacent_skills']) if d['nonadjacent_skills'] else ''}")
    files.write_json(out / "discovery.json", report)


if __name__ == "__main__":
    main()
