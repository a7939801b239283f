"""Benchmark the developmental chunk under each intrinsic motivation: agent steps/s and the motivation's memory.

    python experiments/bench/bench_motivations.py                     # 4 seeds, every registered motivation
    python experiments/bench/bench_motivations.py --seeds 8 --chunks 6 --single-thread
    python experiments/bench/bench_motivations.py --table empty       # exploration only (before any discovery)

The same `DevelopmentConfig` (defaults, 5 000-step chunks) for each motivation, the seeds vmapped in one process
(`DevelopmentAgent.run_chunk`, jit(vmap(lax.scan(agent_step)))), on one fixed skill table: by default the 2 × 2
multi-valley's nodes labelled by valley with its 8 adjacent skills (`analysis.fig7.synthetic_snapshot`), so that
skills run and learn; `--table empty` keeps only the exploration option. One chunk per motivation compiles, then
the timed chunks run in turns (novelty, prediction error, ..., novelty, ...), so that a load that changes while the
benchmark runs falls on every motivation alike. Prints per motivation the median agent steps/s over its chunks
(summed over seeds), its ratio to novelty's, and the bytes of the motivation's state per seed (its pytree's arrays).
No IFIGE or OGAHC runs (experiments/bench/bench_development.py times those).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--chunks", type=int, default=4, help="timed chunks per motivation (after one that compiles)")
    ap.add_argument("--motivations", nargs="+", default=None, help="default: every registered motivation")
    ap.add_argument("--table", choices=("skills", "empty"), default="skills",
                    help="skills: 8 adjacent skills on a synthetic valley partition; empty: exploration only")
    ap.add_argument("--single-thread", action="store_true", help="one XLA intra-op thread (imrl_jax.runtime)")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.chunks < 1:
        ap.error(f"--seeds and --chunks must be >= 1, got {args.seeds}, {args.chunks}")
    if args.single_thread:
        from imrl_jax.runtime import single_threaded_xla

        single_threaded_xla()

    import jax
    import numpy as np

    from imrl_jax.agents.development import DevelopmentAgent, DevelopmentConfig
    from imrl_jax.analysis.fig7 import synthetic_snapshot
    from imrl_jax.learn import options
    from imrl_jax.learn.options import SkillTable
    from imrl_jax.motivation.base import REGISTRY

    names = args.motivations or list(REGISTRY)
    unknown = sorted(set(names) - set(REGISTRY))
    if unknown:
        ap.error(f"unknown motivation(s) {unknown}; known: {sorted(REGISTRY)}")
    base = DevelopmentConfig(snapshot_steps=(), graph_steps=())
    if args.table == "skills":
        snap = synthetic_snapshot()
        pairs = [(int(a), int(b)) for a, b, v in zip(snap["table/option_src"][0], snap["table/option_dst"][0],
                                                      snap["table/option_valid"][0], strict=True) if v and a >= 0]
        table, _ = options.build(snap["table/nodes"][0], snap["table/node_cluster"][0], pairs, {},
                                 base.capacity_nodes, base.capacity_options)
    else:
        table = SkillTable.empty(base.capacity_nodes, base.capacity_options, 4)
    tables = options.stack([table] * args.seeds)

    print(f"jax {jax.__version__}, devices {jax.devices()}, cpu count {os.cpu_count()}, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; {args.seeds} seeds, chunks of {base.chunk_steps} steps, "
          f"table {args.table}{', one XLA thread' if args.single_thread else ''}")
    agents, carries, compile_s = {}, {}, {}
    for m in names:
        agents[m] = DevelopmentAgent(dataclasses.replace(base, motivation=m))
        carry = agents[m].init_batch(range(args.seeds))
        t0 = time.perf_counter()
        carry, _, sums = agents[m].run_chunk(carry, tables)
        jax.block_until_ready(sums)
        compile_s[m] = time.perf_counter() - t0
        carries[m] = carry
    times: dict[str, list[float]] = {m: [] for m in names}
    for _ in range(args.chunks):
        for m in names:
            t0 = time.perf_counter()
            carries[m], _, sums = agents[m].run_chunk(carries[m], tables)
            jax.block_until_ready(sums)
            times[m].append(time.perf_counter() - t0)
    steps = args.seeds * base.chunk_steps
    rate = {m: steps / float(np.median(times[m])) for m in names}
    ref = rate.get("novelty")
    print(f"{'motivation':>20} {'agent steps/s':>13} {'range':>17} {'vs novelty':>10} {'compile s':>9} "
          f"{'memory/seed':>12}")
    for m in names:
        lo, hi = steps / max(times[m]), steps / min(times[m])
        mem = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(carries[m].memory)) // args.seeds
        ratio = f"{rate[m] / ref:10.2f}" if ref else f"{'–':>10}"
        print(f"{m:>20} {rate[m]:>13,.0f} {lo:>8,.0f}-{hi:<8,.0f} {ratio} {compile_s[m]:>9.1f} "
              f"{mem / 1e6:>9.3f} MB", flush=True)


if __name__ == "__main__":
    main()
