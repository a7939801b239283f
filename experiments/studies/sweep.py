"""Run a grid of configs × seeds from one sweep file; interrupted sweeps resume where they stopped.

    python experiments/studies/sweep.py experiments/configs/sweep_example.toml --out results
    python experiments/studies/sweep.py experiments/configs/sweep_example.toml --executor ray --ray-address head:6379

Every config's seed groups go to the executor at once (`--executor local`, the default: one process per core;
`ray`: the workers of a Ray cluster), so the configs run side by side; results do not depend on the executor.
"""

from __future__ import annotations

import argparse
import logging

from imrl_jax.runtime import executor as EX
from imrl_jax.sweep import read_sweep, run_sweep


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", help="sweep file (.toml or .json)")
    ap.add_argument("--out", default="results", help="results root (default: results)")
    EX.add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        spec = read_sweep(args.sweep)
    except (OSError, ValueError) as e:
        ap.error(str(e))
    with EX.from_arguments(ap, args) as ex:
        folders = run_sweep(spec, args.out, executor=ex)
    for f in folders:
        print(f)


if __name__ == "__main__":
    main()
