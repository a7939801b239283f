"""Run a grid of configs × seeds from one sweep file; interrupted sweeps resume where they stopped.

    python experiments/sweep.py experiments/configs/sweep_example.toml --out results
"""

from __future__ import annotations

import argparse

from imrl_jax.sweep import read_sweep, run_sweep


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", help="sweep file (.toml or .json)")
    ap.add_argument("--out", default="results", help="results root (default: results)")
    args = ap.parse_args(argv)
    folders = run_sweep(read_sweep(args.sweep), args.out)
    for f in folders:
        print(f)


if __name__ == "__main__":
    main()
