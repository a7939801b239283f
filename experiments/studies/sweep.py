"""Run a grid of configs × seeds from one sweep file; interrupted sweeps resume where they stopped.

    python experiments/studies/sweep.py experiments/configs/sweep_example.toml --out results
"""

from __future__ import annotations

import argparse
import logging

from imrl_jax.runtime.cores import processes_for
from imrl_jax.sweep import default_experiments, read_sweep, run_sweep


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", help="sweep file (.toml or .json)")
    ap.add_argument("--out", default="results", help="results root (default: results)")
    ap.add_argument("--processes", type=int, default=None,
                    help="split each config's seeds over this many processes (default: one per CPU core)")
    args = ap.parse_args(argv)
    spec = read_sweep(args.sweep)
    processes = args.processes or processes_for(len(spec["seeds"]))
    folders = run_sweep(spec, args.out, experiments=default_experiments(processes))
    for f in folders:
        print(f)


if __name__ == "__main__":
    main()
