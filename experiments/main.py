"""The main job: a short developmental period on the 2D multi-valley with the novelty motivation.

Default: 4 seeds × 60 000 steps (a few minutes on 2 CPU cores). Writes to results/main/:
    domain.png         the domain (paper Fig. 3)
    graphs.png         the agent's transition graphs (Isomap embedding), coloured by valley and by cluster
    success.png        skill success ratio over the developmental period (paper Fig. 5, one motivation)
    explore.png        share of option choices that explore (paper Fig. 6)
    run/               config.json, metrics.npz and agent snapshots (for the task phase)

    python experiments/main.py [--seeds 4] [--steps 60000] [--motivation novelty] [--out results/main]
        [--executor local|ray] [--ray-address HOST:PORT] [--processes N]
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from imrl_jax import files  # noqa: E402
from imrl_jax.agents.development import DevelopmentConfig, chunk_rate  # noqa: E402
from imrl_jax.analysis import figures  # noqa: E402
from imrl_jax.envs.multivalley import MultiValley  # noqa: E402
from imrl_jax.motivation.base import REGISTRY  # noqa: E402
from imrl_jax.runtime import executor as EX  # noqa: E402
from imrl_jax.runtime.development import develop  # noqa: E402


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=60_000)
    ap.add_argument("--motivation", default="novelty", choices=list(REGISTRY))
    ap.add_argument("--out", default="results/main")
    EX.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.steps < 1 or (args.processes is not None and args.processes < 1):
        ap.error(f"--seeds, --steps and --processes must be >= 1, got {args.seeds}, {args.steps}, {args.processes}")
    steps = args.steps
    try:
        cfg = DevelopmentConfig(
            total_steps=steps,
            motivation=args.motivation,
            snapshot_steps=tuple(s for s in (10_000, 30_000, 50_000, steps) if s <= steps),
            graph_steps=tuple(sorted({s for s in (20_000, steps // 2, steps) if 0 < s <= steps and s % 5_000 == 0})),
        )
    except (TypeError, ValueError) as e:
        ap.error(f"--steps: {e}")
    out = Path(args.out)
    try:  # before any work: a file in its place or a folder that cannot be written stops here
        files.check_writable(out)
    except files.FileFormatError as e:
        raise SystemExit(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)

    env = MultiValley()
    plt.imsave(out / "domain.png", env.render(size=(5, 5)))

    print(f"developmental period: {args.seeds} seeds × {steps} steps, motivation {args.motivation}")
    with EX.from_arguments(ap, args) as ex:  # an unknown backend or unreachable Ray address stops here
        res = develop(cfg, seeds=range(args.seeds), out=out / "run", executor=ex)
        processes = min(ex.workers, args.seeds)

    figures.plot_success({args.motivation: res}, out / "success.png")
    figures.plot_explore({args.motivation: res}, out / "explore.png")
    figures.plot_agent_graphs(res, out / "graphs.png")

    s = figures.success_summary(res)
    t = res.timings
    print(f"\nskills per seed at the end: {res.metrics['n_skills'][:, -1].tolist()} (the paper's domain: 8)")
    print(f"graph nodes per seed: {res.metrics['n_nodes'][:, -1].tolist()}")
    paper = figures.PAPER_SUCCESS_AT_1E5.get(args.motivation)
    print(f"skill success ratio: first {s['initial']:.2f}, last {s['final']:.2f}"
          + (f" (paper: ~0.25 at first, ~{paper} after 1e5 steps)" if paper is not None else
             " (the paper did not run this motivation)"))
    print(f"time: {t['total_s']:.1f} s total in {processes} process(es); jitted chunks {t['chunks_s']:.1f} s "
          f"({chunk_rate(res):,.0f} agent steps/s over {args.seeds} seeds, after compile "
          f"{t['compile_s']:.1f} s), IFIGE {t['ifige_s']:.1f} s, OGAHC {t['ogahc_s']:.1f} s")
    print(f"wrote {', '.join(str(out / f) for f in ('domain.png', 'graphs.png', 'success.png', 'explore.png'))}")


if __name__ == "__main__":
    main()
