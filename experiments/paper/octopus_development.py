"""The octopus developmental period (paper §4.2.2): 10 seeds × 50 000 steps of the intrinsically motivated skill
agent; prints skills, clusters and ES generations per seed and writes the results folder (run.json, summary.json,
metrics.npz, snapshot_<step>.npz for the task phase).

    .venv/bin/python experiments/paper/octopus_development.py [--seeds 0 1 ... 9] [--steps 50000]
        [--out results/octopus_development] [--quick] [--set skills.sigma_init=0.15 ...]

--quick: 2 seeds × 4 000 steps (discovery every 2 000) into results/octopus_development_quick.
Interrupted, the same command continues from --out/checkpoint.npz (written at most every 5 minutes) with the numbers
of an uninterrupted run; on a folder holding the run finished it reads and prints it.
"""

from __future__ import annotations

import argparse
import logging
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig  # noqa: E402
from imrl_jax.agents.octopus_development import run_octopus_development  # noqa: E402
from imrl_jax.config import with_overrides  # noqa: E402


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--out", default=None, help="results folder (default results/octopus_development[_quick])")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override an OctopusDevelopmentConfig value (dotted, repeatable), e.g. skills.sigma_init=1")
    args = ap.parse_args(argv)
    if args.quick:
        cfg = OctopusDevelopmentConfig(total_steps=4_000, chunk_steps=1_000, discovery_period=2_000,
                                       snapshot_steps=(4_000,))
        args.seeds = args.seeds[:2]
    else:
        cfg = OctopusDevelopmentConfig(total_steps=args.steps,
                                       snapshot_steps=tuple(s for s in (10_000, 30_000, 50_000) if s <= args.steps))
    cfg = with_overrides(cfg, args.set)
    out = args.out or ("results/octopus_development_quick" if args.quick else "results/octopus_development")
    res = run_octopus_development(cfg, args.seeds, out=out)
    print(f"{'seed':>4} {'nodes':>5} {'clusters':>8} {'established':>11} {'skills':>6} {'rest skills':>11}  "
          "ES generations per skill")
    for p in res["per_seed"]:
        print(f"{p['seed']:>4} {p['n_nodes']:>5} {p['n_clusters']:>8} {p['n_established']:>11} {p['n_skills']:>6} "
              f"{p['rest_skills']:>11}  {p['es_generations']}")
    ok3 = sum(p["n_skills"] >= 3 for p in res["per_seed"])
    rest = sum(p["rest_skills"] >= 1 for p in res["per_seed"])
    t = res["timings"]
    print(f"seeds with >= 3 skills: {ok3} of {len(res['per_seed'])}; with a skill from the rest region: {rest}; "
          f"device {res['device_steps_per_s']:.0f} agent-steps/s; total {t['total_s']:.0f} s (compile "
          f"{t['compile_s']:.0f} s, device {t['chunks_s']:.0f} s, IFIGE {t['ifige_s']:.0f} s in worker threads beside "
          f"the device of which {t['ifige_wait_s']:.0f} s waited for, OGAHC {t['ogahc_s']:.0f} s); wrote {out}")
    return res


if __name__ == "__main__":
    main()
