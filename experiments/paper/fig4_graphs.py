"""Figure 4 of the paper: IFIGE transition graphs of the 2D multi-valley after 20 000, 30 000 and 50 000 steps.

By default the graphs are the developmental agent's own (novelty, the run that Figure 5 uses: 10 seeds x 150 000
steps, loaded from results/development/ when it is there, else run), drawn for one seed and coloured by valley and
by OGAHC cluster. `--source random` grows them instead from uniform random exploration (one continuing run from
rest at the centre of valley 0). Nodes are embedded in 2-D with Isomap on graph shortest-path distances.

    .venv/bin/python experiments/paper/fig4_graphs.py [--seed 0] [--out results/fig4]
    .venv/bin/python experiments/paper/fig4_graphs.py --source agent --seeds 4 --dev-steps 60000
    .venv/bin/python experiments/paper/fig4_graphs.py --source random [--steps 20000 30000 50000]
"""

from __future__ import annotations

import argparse
import logging
import os
import time

import numpy as np
from tqdm import tqdm

from imrl_jax.analysis.exploration import node_valleys, random_exploration
from imrl_jax.graph.ifige import IFIGE
from imrl_jax.motivation.base import REGISTRY


def check_out(out: str) -> None:
    """Stop at once where --out cannot be written (a file in its place, no permission), before any work."""
    from imrl_jax import files

    try:
        files.check_writable(out)
    except files.FileFormatError as e:
        raise SystemExit(str(e)) from None


def from_agent(args) -> None:
    """Fig. 4 from the developmental agent's graphs (kept at 20 000, 30 000 and 50 000 steps)."""
    from imrl_jax.agents.development import DevelopmentConfig
    from imrl_jax.analysis.figures import plot_agent_graphs
    from imrl_jax.runtime.cores import processes_for
    from imrl_jax.runtime.development import run_or_load

    if not 0 <= args.seed < args.seeds:
        raise SystemExit(f"--seed {args.seed} is not among the {args.seeds} seeds of the run")
    check_out(args.out)
    try:
        cfg = DevelopmentConfig.for_steps(args.dev_steps, motivation=args.motivation)
    except (TypeError, ValueError) as e:
        raise SystemExit(f"--dev-steps: {e}") from None
    res = run_or_load(cfg, range(args.seeds), root=args.runs,
                      processes=args.processes or processes_for(args.seeds))
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"fig4_agent_{args.motivation}_seed{args.seed}.png")
    plot_agent_graphs(res, path, seed_index=args.seed)
    for step in sorted(res.graphs):
        rec = res.graphs[step][args.seed]
        print(f"{step:>7} steps: {rec['nodes'].shape[0]} nodes, {len(set(rec['labels'].tolist()))} clusters")
    print("wrote", path)


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, nargs="+", default=[20_000, 30_000, 50_000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/fig4")
    ap.add_argument("--source", choices=["agent", "random"], default="agent", help="whose exploration grows the graph")
    ap.add_argument("--motivation", choices=list(REGISTRY), default="novelty")
    ap.add_argument("--seeds", type=int, default=10, help="seeds of the development run (agent source)")
    ap.add_argument("--dev-steps", type=int, default=150_000, help="length of the development run (agent source)")
    ap.add_argument("--runs", default="results/development", help="where development runs are cached")
    ap.add_argument("--processes", type=int, default=None,
                    help="split each development run's seeds over this many processes (default: one per CPU core)")
    args = ap.parse_args(argv)
    if any(s <= 0 for s in args.steps):
        ap.error("--steps must be positive")
    if args.seed < 0 or args.seeds < 1 or args.dev_steps < 1 or (args.processes is not None and args.processes < 1):
        ap.error(f"--seed must be >= 0 and --seeds, --dev-steps, --processes >= 1, got {args.seed}, {args.seeds}, "
                 f"{args.dev_steps}, {args.processes}")
    check_out(args.out)
    if args.source == "agent":
        return from_agent(args)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from imrl_jax.agents.development import DevelopmentConfig
    from imrl_jax.analysis.plots import plot_transition_graph

    steps = sorted(args.steps)
    s, a, sn, env = random_exploration(steps[-1], args.seed)
    w = DevelopmentConfig().graph_scale_vector()  # the agent's graph coordinates (docs/ogahc.md)
    w = np.ones(4, np.float32) if w is None else w
    s, sn = s * w, sn * w
    graph = IFIGE(dim=4, start_state=s[0])
    os.makedirs(args.out, exist_ok=True)
    fig, axes = plt.subplots(1, len(steps), figsize=(5 * len(steps), 5))
    axes = np.atleast_1d(axes)
    done = 0
    for ax, n in tqdm(list(zip(axes, steps, strict=True)), desc="graph steps", unit="graph"):
        t0 = time.perf_counter()
        graph.update(s[done:n], a[done:n], sn[done:n])
        done = n
        tg = graph.transition_graph()
        labels = node_valleys(env, tg.nodes / w)
        plot_transition_graph(tg, labels, ax=ax, label_name="valley")
        ax.set_title(f"{n} steps: {tg.n_nodes} nodes")
        tqdm.write(f"{n:>7} steps: {tg.n_nodes} nodes, {int(tg.counts.nnz)} edges "
                   f"({time.perf_counter() - t0:.1f} s)")
    fig.tight_layout()
    path = os.path.join(args.out, f"fig4_graphs_seed{args.seed}.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print("wrote", path)


if __name__ == "__main__":
    main()
