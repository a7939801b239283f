"""Does the flat baseline approach the optimum on a few tasks alone? (paper §4.1.3: the flat agent reaches the optimum
after about 5 000 episodes; Figure 7 compares every skill setting against it.)

Runs the flat Q-learner of Figure 7 on a subset of the 12 tasks (default: the ping-pong pair 0→1 and 1→0, so after a
success the next task starts where the car stands) for each reading given by `--variant NAME:KEY=VALUE,...` (FlatConfig
overrides, dotted), and prints mean steps per episode over episode blocks with 95 % bootstrap intervals over seeds,
beside the hand-made controller's estimate for the same tasks (imrl_jax.agents.baselines). Writes DIR/flat_check.json.

    python experiments/studies/flat_check.py --seeds 0-4 --episodes 3000 \
        --variant paper: --variant g999:qlearning.gamma=0.999 --variant init100:init_value=-100
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402

from imrl_jax import files  # noqa: E402
from imrl_jax.agents.baselines import estimate_optimal_steps  # noqa: E402
from imrl_jax.agents.flat import FlatConfig  # noqa: E402
from imrl_jax.agents.protocol import PhaseConfig  # noqa: E402
from imrl_jax.analysis.results import bootstrap_ci  # noqa: E402
from imrl_jax.config import with_overrides  # noqa: E402
from imrl_jax.runtime.tasks import run_flat  # noqa: E402

log = logging.getLogger("flat_check")


def parse_variant(text: str) -> tuple[str, list[str]]:
    name, sep, rest = text.partition(":")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--variant must look like NAME:KEY=VALUE,... (or NAME:), got {text!r}")
    return name, [p for p in rest.split(",") if p]


def parse_range(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def blocks_of(n_episodes: int) -> list[tuple[int, int]]:
    edges = [0, 100, 500, 1_000, 2_000, 3_000, 4_000, 5_000]
    edges = [e for e in edges if e < n_episodes] + [n_episodes]
    return list(zip(edges[:-1], edges[1:], strict=True))


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=parse_range, default=parse_range("0-4"))
    ap.add_argument("--episodes", type=int, default=3_000)
    ap.add_argument("--tasks", type=int, nargs="+", default=[0, 3], help="task indices (MultiValley.tasks rows)")
    ap.add_argument("--variant", type=parse_variant, action="append", default=None)
    ap.add_argument("--out", default="results/flat_check")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    variants = args.variant or [("paper", [])]
    out = Path(args.out)
    files.check_writable(out)
    base = FlatConfig(protocol=PhaseConfig(n_episodes=args.episodes, task_subset=tuple(args.tasks)))
    ref = estimate_optimal_steps()
    optimum = float(np.mean([ref["per_task"][t] for t in args.tasks]))
    rows = {}
    for name, pairs in variants:
        cfg = with_overrides(base, pairs)
        res = run_flat(cfg, args.seeds)
        spe = np.asarray(res.steps_per_episode, np.float64)  # (seeds, episodes); NaN: unfinished
        spe = np.where(np.isfinite(spe), spe, cfg.protocol.max_episode_steps)
        row = {"overrides": pairs, "solved": float(np.mean(res.solved)), "blocks": {}}
        for a, b in blocks_of(args.episodes):
            per_seed = spe[:, a:b].mean(1)
            lo, hi = bootstrap_ci(per_seed)
            row["blocks"][f"{a}-{b}"] = {"mean": float(per_seed.mean()), "ci95": [lo, hi]}
        rows[name] = row
        print(f"{name:12s} " + "  ".join(f"{k}: {v['mean']:6.0f} [{v['ci95'][0]:.0f}, {v['ci95'][1]:.0f}]"
                                         for k, v in row["blocks"].items()) + f"  solved {row['solved']:.2f}")
    print(f"hand-made controller on tasks {args.tasks}: {optimum:.0f} steps per episode")
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "flat_check.json", {"tasks": args.tasks, "seeds": args.seeds, "episodes": args.episodes,
                                               "optimum_estimate": optimum, "variants": rows,
                                               "run": files.run_info()})
    return rows


if __name__ == "__main__":
    main()
