"""Benchmark IFIGE and FIGE on uniform random exploration of the 2D multi-valley (scaled states).

Prints: IFIGE transitions/s per seed at about 50, 200 and 800 nodes; the time of a 150 000-step graph and node
counts after 50 000 and 150 000 steps (ζ = 0.3); two graphs updated side by side in two threads (as the
development agent runs its per-seed graphs); the vmapped throughput over several seeds; FIGE on 50 000
transitions with 300 nodes and 30 iterations.

    .venv/bin/python experiments/bench/bench_graph.py [--quick] [--single-thread]

`--single-thread` creates JAX's CPU backend with one intra-op thread (`imrl_jax.runtime.single_threaded_xla`):
about twice as fast for one graph on this 2-core CPU, slower for two graphs side by side.
"""

from __future__ import annotations

import argparse
import logging
import os
import time

import jax
import numpy as np

from imrl_jax.analysis.exploration import random_exploration
from imrl_jax.graph.fige import fige
from imrl_jax.graph.ifige import IFIGE, ifige_update_batch, init_state
from imrl_jax.runtime import single_threaded_xla


def throughput_at(data, target: int, zeta: float, n_timed: int, n_grow: int):
    """Grow a graph on `data` (n_grow steps, or until it has >= target nodes), then time the next n_timed
    transitions (compiled)."""
    s, a, sn = data
    g = IFIGE(4, zeta=zeta, start_state=s[0])
    pos = 0
    while g.n_nodes < target and pos < n_grow:
        g.update(s[pos : pos + 2000], a[pos : pos + 2000], sn[pos : pos + 2000])
        pos += 2000
    seg = slice(pos, pos + n_timed)
    saved = g.to_arrays()
    warm = IFIGE.from_arrays(saved)  # same bucket: compiles outside the timing
    warm.update(s[seg], a[seg], sn[seg])
    n0 = g.n_nodes
    rates = []
    for _ in range(3):  # fresh copies of the same graph; the machine's speed varies, so report the best and median
        copy = IFIGE.from_arrays(saved)
        t0 = time.perf_counter()
        copy.update(s[seg], a[seg], sn[seg])
        rates.append(n_timed / (time.perf_counter() - t0))
    if warm.state.capacity != copy.state.capacity:
        print("   (note: bucket grew during the timed run)")
    return n0, copy.n_nodes, copy.state.capacity, rates


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", nargs="+", default=["throughput", "run", "side", "vmap", "fige"],
                    choices=["throughput", "run", "side", "vmap", "fige"], help="which measurements to make")
    ap.add_argument("--single-thread", action="store_true", help="one XLA intra-op thread (see the docstring)")
    args = ap.parse_args(argv)
    if args.single_thread:
        single_threaded_xla()
    q = args.quick
    n_long = 20_000 if q else 150_000
    print(f"jax {jax.__version__}, devices {jax.devices()}, cpu count {os.cpu_count()}")

    t0 = time.perf_counter()
    data = random_exploration(n_long, args.seed)[:3]
    print(f"random exploration, {n_long} steps: {time.perf_counter() - t0:.1f} s")

    parts = set(args.parts)
    if "throughput" in parts:
        bench_throughput(data, q)
    if "run" in parts:
        bench_run(data, n_long)
    if "side" in parts:
        bench_side_by_side(q)
    if "vmap" in parts:
        bench_vmap(q)
    if "fige" in parts:
        bench_fige(data, q)


def bench_throughput(data, q):
    """Throughput against graph size (a larger ζ keeps the graph small: ~50 nodes at ζ = 0.6, ~800 at ζ = 0.2)."""
    print("\nIFIGE throughput per seed (compiled; continuing the exploration stream)")
    targets = [(50, 0.6), (200, 0.3)] + ([] if q else [(800, 0.2)])
    for target, zeta in targets:
        n0, n1, cap, rate = throughput_at(
            data, target, zeta, 1_000 if q else 5_000, n_grow=10_000 if q else 60_000
        )
        print(f"  ~{target:>4} nodes (zeta={zeta}): {n0}->{n1} nodes, bucket {cap}: {max(rate):,.0f} transitions/s "
              f"(best of 3; median {np.median(rate):,.0f})")


def bench_run(data, n_long):
    """A whole run, chunked like the agent does (5 000 steps), compile included and excluded."""
    print(f"\nIFIGE {n_long}-step graph, zeta=0.3, chunks of 5 000")
    s, a, sn = data
    g = IFIGE(4, start_state=s[0])
    t_total = time.perf_counter()
    for lo in range(0, n_long, 5000):
        t1 = time.perf_counter()
        g.update(s[lo : lo + 5000], a[lo : lo + 5000], sn[lo : lo + 5000])
        hi = lo + 5000
        if hi in (20_000, 50_000, 100_000, 150_000) or hi == n_long:
            print(f"  after {hi:>7} steps: {g.n_nodes} nodes (bucket {g.state.capacity}), "
                  f"last chunk {time.perf_counter() - t1:.2f} s")
    wall = time.perf_counter() - t_total
    # Rerun on a fresh graph now that every bucket is compiled: the steady-state cost of a run.
    g2 = IFIGE(4, start_state=s[0])
    t1 = time.perf_counter()
    for lo in range(0, n_long, 5000):
        g2.update(s[lo : lo + 5000], a[lo : lo + 5000], sn[lo : lo + 5000])
    warm_wall = time.perf_counter() - t1
    print(f"  total {wall:.1f} s with compilation, {warm_wall:.1f} s compiled ({n_long / warm_wall:,.0f} tr/s)")
    t1 = time.perf_counter()
    tg = g2.transition_graph()
    print(f"  transition_graph(): {time.perf_counter() - t1:.2f} s ({tg.n_nodes} nodes, {tg.counts.nnz} edges)")


def bench_side_by_side(q):
    """Two graphs of ~200 nodes (two exploration streams), updated one after the other and at once in two threads."""
    from concurrent.futures import ThreadPoolExecutor

    n_grow, n_timed = (6_000, 1_000) if q else (16_000, 5_000)
    streams = [random_exploration(n_grow + n_timed, 100 + k)[:3] for k in range(2)]
    graphs = []
    for s, a, sn in streams:
        g = IFIGE(4, start_state=s[0])
        g.update(s[:n_grow], a[:n_grow], sn[:n_grow])
        graphs.append(g)
    seg = slice(n_grow, n_grow + n_timed)
    for g, (s, a, sn) in zip(graphs, streams, strict=True):  # compile this bucket outside the timing
        IFIGE.from_arrays(g.to_arrays()).update(s[seg], a[seg], sn[seg])

    def run(g, k):
        s, a, sn = streams[k]
        g.update(s[seg], a[seg], sn[seg])

    copies = [IFIGE.from_arrays(g.to_arrays()) for g in graphs]  # fresh copies, made outside the timing
    t0 = time.perf_counter()
    run(copies[0], 0)
    run(copies[1], 1)
    one_by_one = time.perf_counter() - t0
    copies = [IFIGE.from_arrays(g.to_arrays()) for g in graphs]
    with ThreadPoolExecutor(2) as ex:
        t0 = time.perf_counter()
        list(ex.map(run, copies, range(2)))
        side = time.perf_counter() - t0
    print(f"\nIFIGE, two graphs ({graphs[0].n_nodes} and {graphs[1].n_nodes} nodes), {n_timed} transitions each")
    print(f"  one after the other: {n_timed / (one_by_one / 2):,.0f} transitions/s per graph")
    print(f"  side by side in two threads: {2 * n_timed / side:,.0f} transitions/s in all, "
          f"{n_timed / side:,.0f} per graph")


def bench_vmap(q):
    """ifige_update_batch over seeds (one capacity for all)."""
    n_seeds = 4 if q else 10
    n_steps = 2_000 if q else 10_000
    cap = 256
    print(f"\nifige_update_batch: {n_seeds} seeds x {n_steps} steps, capacity {cap}")
    chunks = [random_exploration(n_steps, 100 + k)[:3] for k in range(n_seeds)]
    st = jax.vmap(lambda x: init_state(x, cap, 25))(np.stack([c[0][0] for c in chunks]))
    stacked = [np.stack(x) for x in zip(*chunks, strict=True)]
    half = n_steps // 2
    first = ifige_update_batch(st, *(x[:, :half] for x in stacked))  # compile + first half
    jax.block_until_ready(first)
    t1 = time.perf_counter()
    out = ifige_update_batch(first, *(x[:, half:] for x in stacked))
    jax.block_until_ready(out)
    dt = time.perf_counter() - t1
    print(f"  nodes per seed {np.asarray(out.n_nodes).tolist()}; overflow {bool(np.any(out.overflow))}")
    print(f"  second half: {n_seeds * (n_steps - half) / dt:,.0f} transitions/s in all, "
          f"{(n_steps - half) / dt:,.0f} per seed")


def bench_fige(data, q):
    """Batch FIGE."""
    s, a, sn = data
    n_fige = 10_000 if q else 50_000
    n_nodes = 100 if q else 300
    print(f"\nFIGE: {n_fige} transitions, {n_nodes} nodes, 30 iterations")
    fa = (s[:n_fige], a[:n_fige], sn[:n_fige])
    for label in ("first call (compiles)", "second call"):
        t1 = time.perf_counter()
        fg = fige(*fa, n_nodes=n_nodes, n_iterations=30, key=jax.random.PRNGKey(0), n_actions=4)
        print(f"  {label}: {time.perf_counter() - t1:.2f} s ({fg.counts.nnz} edges)")


if __name__ == "__main__":
    main()
