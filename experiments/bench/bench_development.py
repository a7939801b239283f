"""Benchmark the developmental period: agent steps/s of the jitted chunks (aggregated over seeds), the host-side
graph work (IFIGE per chunk, OGAHC per discovery) and the compile time, for each motivation.

    python experiments/bench/bench_development.py                   # 10 seeds x 30 000 steps, both motivations
    python experiments/bench/bench_development.py --seeds 10 100 --steps 20000 --motivations novelty
    python experiments/bench/bench_development.py --single-thread   # one XLA intra-op thread (imrl_jax.runtime)
    python experiments/bench/bench_development.py --processes 2     # seeds split over 2 single-threaded processes

Prints one line per (motivation, seeds): steps/s of the chunks (first chunk excluded: it compiles), IFIGE and
OGAHC seconds and transitions/s, and the whole wall time. With --processes P the seeds run in P processes side by
side, one per core (`runtime.development.develop(processes=P)`): chunk steps/s is the sum of the parts' rates, the
IFIGE and OGAHC seconds those of the slowest part, IFIGE tr/s all transitions over that, and the total includes
starting the processes.
"""

from __future__ import annotations

import argparse
import logging
import os

import jax

from imrl_jax.agents.development import DevelopmentConfig, chunk_rate
from imrl_jax.motivation.base import REGISTRY
from imrl_jax.runtime import single_threaded_xla
from imrl_jax.runtime.development import develop


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[10], help="numbers of seeds to time")
    ap.add_argument("--steps", type=int, default=30_000, help="developmental steps per run (multiple of 5 000)")
    ap.add_argument("--motivations", nargs="+", default=["novelty", "prediction_error"],
                    choices=list(REGISTRY))
    ap.add_argument("--single-thread", action="store_true", help="one XLA intra-op thread (imrl_jax.runtime)")
    ap.add_argument("--processes", type=int, default=1, help="split the seeds over this many processes, one per core")
    args = ap.parse_args(argv)
    if args.single_thread:
        single_threaded_xla()
    print(f"jax {jax.__version__}, devices {jax.devices()}, cpu count {os.cpu_count()}")
    header = (f"{'motivation':>17} {'seeds':>5} {'chunk steps/s':>13} {'compile s':>9} {'IFIGE s':>8} "
              f"{'IFIGE tr/s':>10} {'OGAHC s':>8} {'total s':>8} {'nodes':>6} {'skills':>6}")
    print(header)
    for m in args.motivations:
        for n in args.seeds:
            cfg = DevelopmentConfig(total_steps=args.steps, motivation=m, snapshot_steps=(), graph_steps=())
            res = develop(cfg, range(n), progress=False, processes=args.processes)
            t = res.timings
            rate = chunk_rate(res)
            print(f"{m:>17} {n:>5} {rate:>13,.0f} {t['compile_s']:>9.1f} {t['ifige_s']:>8.1f} "
                  f"{n * args.steps / t['ifige_s']:>10,.0f} {t['ogahc_s']:>8.1f} {t['total_s']:>8.1f} "
                  f"{res.metrics['n_nodes'][:, -1].mean():>6.0f} {res.metrics['n_skills'][:, -1].mean():>6.1f}",
                  flush=True)


if __name__ == "__main__":
    main()
