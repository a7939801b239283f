"""Agent-steps per second of the developmental chunk for 10, 100 and 1 000 seeds, the seed axis sharded over every
device there is (`agents.development.seed_sharding`: a one-axis mesh; one device: no sharding).

    python experiments/bench/bench_sharding.py                       # whatever devices exist
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python experiments/bench/bench_sharding.py   # 2 CPU devices
    python experiments/bench/bench_sharding.py --seeds 10 100 1000 --chunk-steps 1000 --capacity-options 8

One chunk compiles, the next `--chunks` are timed (the jitted vmapped step only: no graph updates, no discovery; the
skill table stays empty). A seed's state is ~14 MB at the default 48 option slots, so `--capacity-options` (default
8, ~3.6 MB) keeps 1 000 seeds within a small machine's memory; the steps cost about the same with no skills.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

from imrl_jax.agents.development import DevelopmentAgent, DevelopmentConfig, seed_sharding
from imrl_jax.learn import options
from imrl_jax.learn.options import SkillTable


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[10, 100, 1000])
    ap.add_argument("--chunk-steps", type=int, default=1000)
    ap.add_argument("--chunks", type=int, default=2, help="timed chunks after the compiling one")
    ap.add_argument("--capacity-options", type=int, default=8)
    args = ap.parse_args(argv)
    if min(args.seeds) < 1 or args.chunk_steps < 1 or args.chunks < 1 or args.capacity_options < 2:
        ap.error("--seeds, --chunk-steps and --chunks must be >= 1, --capacity-options >= 2")
    devices = jax.devices()
    print(f"devices: {len(devices)} x {devices[0].platform} ({devices[0].device_kind}); jax {jax.__version__}")
    cfg = dataclasses.replace(DevelopmentConfig(), chunk_steps=args.chunk_steps, total_steps=args.chunk_steps,
                              capacity_options=args.capacity_options, snapshot_steps=(), graph_steps=())
    agent = DevelopmentAgent(cfg)
    for n in args.seeds:
        shard = seed_sharding(n)
        carry = shard(agent.init_batch(list(range(n))))
        tables = shard(options.stack([SkillTable.empty(cfg.capacity_nodes, cfg.capacity_options, agent.dim)] * n))
        mb = sum(x.nbytes for x in jax.tree.leaves(carry)) / 1e6 / n
        spread = len({d for x in jax.tree.leaves(carry) for d in x.devices()})
        t = time.perf_counter()
        carry, _, sums = agent.run_chunk(carry, tables)
        jax.block_until_ready(sums)
        compile_s = time.perf_counter() - t
        times = []
        for _ in range(args.chunks):
            t = time.perf_counter()
            carry, _, sums = agent.run_chunk(carry, tables)
            jax.block_until_ready(sums)
            times.append(time.perf_counter() - t)
        rate = n * args.chunk_steps / float(np.median(times))
        print(f"  {n:5d} seeds on {spread} device(s): {rate:12,.0f} agent-steps/s  (chunk of {args.chunk_steps} "
              f"steps {np.median(times):.2f} s median of {args.chunks}; first chunk with compile {compile_s:.1f} s; "
              f"{mb:.1f} MB state per seed)", flush=True)
        del carry, tables, sums


if __name__ == "__main__":
    main()
