"""Speed and memory of the learning core (issue LEARN): prints its figures.

    .venv/bin/python experiments/bench/bench_learn.py [--quick] [--seeds 16] [--steps 2000] [--cpu-devices 1]
        [--single-thread] [--processes 1]

Per-step cost, inside `lax.scan` under `jit(vmap)` over seeds, of
  - novelty reward + insert at capacity 2 500 in 4-D (memory full, so every insert runs the eviction rule; also
    half full, and the exact-candidate variant),
  - prediction-error reward + insert (same settings),
  - a CMAC step of an option: q_values(s), q_values(s'), update (option tables 32 × 10 × (7,7,5,5) × 4 actions),
and the device memory per seed of the multi-valley agent's arrays (built with the real constructors).
The memories are filled with random states (the cost does not depend on the values); the option of each step is
drawn at random among the 32 slots, beforehand, with the states and keys (only the component itself is timed).

--processes P runs P copies side by side, each pinned to a core of its own with one XLA thread and seeds/P of the
seeds (how the experiments use a multi-core CPU: the local executor of `imrl_jax.runtime.executor`), and prints each
figure summed over the copies (they run the same sequence at the same time, so each copy's timing includes the
other's load).
"""

from __future__ import annotations

import argparse
import logging
import os
import time


def parse():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small step count, for a smoke run")
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--steps", type=int, default=2000, help="scan length per timed call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cpu-devices", type=int, default=1, help="shard the seed axis over this many CPU devices")
    ap.add_argument("--single-thread", action="store_true", help="one XLA intra-op thread (imrl_jax.runtime)")
    ap.add_argument("--processes", type=int, default=1, help="copies side by side, one per core (see docstring)")
    return ap.parse_args()


def run_copies(args) -> None:
    """--processes: run this script P times at once, each pinned to one core with seeds/P seeds; sum the figures."""
    import re
    import subprocess
    import sys

    from imrl_jax.runtime import cpu_cores

    cores = cpu_cores()
    if args.processes > len(cores) or args.seeds % args.processes:
        raise SystemExit(f"--processes {args.processes}: needs that many cores (have {len(cores)}) and must divide "
                         f"--seeds {args.seeds}")
    argv, skip = [], False  # this command line without --processes, with seeds/P seeds
    for a in sys.argv[1:]:
        if skip or a.startswith("--processes="):
            skip = False
            continue
        if a == "--processes":
            skip = True
            continue
        argv.append(a)
    argv += ["--seeds", str(args.seeds // args.processes)]
    procs = [subprocess.Popen([sys.executable, __file__, *argv], stdout=subprocess.PIPE, text=True,
                              preexec_fn=lambda c=c: os.sched_setaffinity(0, {c}))
             for c in cores[:args.processes]]
    outs = [p.communicate()[0] for p in procs]
    if any(p.returncode for p in procs):
        raise SystemExit("a copy failed:\n" + "\n".join(outs))
    print(f"{args.processes} copies side by side, each pinned to one core with {args.seeds // args.processes} seeds")
    print(outs[0].splitlines()[0])
    line = re.compile(r"^(.*?)\s+([\d,]+) queries/s")
    rows = [[m.groups() for m in map(line.match, o.splitlines()) if m] for o in outs]
    for parts in zip(*rows, strict=True):
        total = sum(float(r.replace(",", "")) for _, r in parts)
        each = " + ".join(f"{float(r.replace(',', '')):,.0f}" for _, r in parts)
        print(f"{parts[0][0]:<58s} {total:>12,.0f} queries/s  (= {each})")
    print("\n".join(outs[0].splitlines()[len(rows[0]) + 1:]))


ARGS = parse()
if ARGS.processes > 1:
    run_copies(ARGS)
    raise SystemExit(0)
os.environ.setdefault("JAX_PLATFORMS", "cpu")
import jax  # noqa: E402

if ARGS.cpu_devices > 1:
    jax.config.update("jax_num_cpu_devices", ARGS.cpu_devices)
if ARGS.single_thread:
    from imrl_jax.runtime import single_threaded_xla

    single_threaded_xla()
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from imrl_jax.learn import cmac, options  # noqa: E402
from imrl_jax.motivation import novelty, prediction_error  # noqa: E402

N_OPTIONS, CAPACITY, DIM, N_ACTIONS = 32, 2500, 4, 4


def seed_sharding():
    mesh = jax.make_mesh((ARGS.cpu_devices,), ("seed",), axis_types=(jax.sharding.AxisType.Auto,))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))


def shard(tree):
    """Place the leading (seed) axis across the CPU devices when more than one is requested."""
    if ARGS.cpu_devices <= 1:
        return tree
    return jax.device_put(tree, seed_sharding())


def timed(name, step_fn, carry, n_seeds, steps):
    """Run `steps` scan steps of step_fn(carry, (option, state, key)) -> (carry, r) vmapped over seeds; print
    queries/s aggregated. The options, states and keys are drawn beforehand (in the agent they come from the
    rest of the step), so the figure is the cost of the component alone; r is a scan output so that XLA keeps
    the reward computation without the benchmark writing into the state."""
    rng = np.random.default_rng(0)
    xs = (jnp.asarray(rng.integers(0, N_OPTIONS, (steps, n_seeds)), jnp.int32),
          jnp.asarray(rng.random((steps, n_seeds, DIM)), jnp.float32),
          jax.random.split(jax.random.key(1), (steps, n_seeds)))

    def run(carry, xs):
        def body(c, x):
            if ARGS.cpu_devices > 1:
                x = jax.lax.with_sharding_constraint(x, seed_sharding())
            c, r = jax.vmap(step_fn)(c, x)
            return c, jnp.sum(r)

        carry, rs = jax.lax.scan(body, carry, xs)
        return carry, rs.sum()

    run = jax.jit(run, donate_argnums=0)
    carry, _ = run(carry, xs)  # compile + warm up
    jax.block_until_ready(carry)
    best = np.inf
    for _ in range(ARGS.repeats):
        t0 = time.perf_counter()
        carry, r = run(carry, xs)
        jax.block_until_ready((carry, r))
        best = min(best, time.perf_counter() - t0)
    rate = steps * n_seeds / best
    print(f"{name:<58s} {rate:>12,.0f} queries/s  ({best / steps * 1e6:8.1f} us per batched step)")
    return rate


def full_novelty(n_seeds, fill):
    mem = novelty.init(N_OPTIONS, CAPACITY, DIM)
    rng = np.random.default_rng(0)
    n = int(fill * CAPACITY)
    states = rng.random((n_seeds, N_OPTIONS, DIM, CAPACITY), dtype=np.float32)
    nn = np.where(np.arange(CAPACITY) < n, rng.random((n_seeds, N_OPTIONS, CAPACITY)) * 1e-3, np.inf)
    nn_idx = rng.integers(0, max(n, 1), (n_seeds, N_OPTIONS, CAPACITY)).astype(np.int32)
    batched = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_seeds, *a.shape)), mem)
    return batched.replace(states=jnp.asarray(states), count=jnp.full((n_seeds, N_OPTIONS), n, jnp.int32),
                           nn_d2=jnp.asarray(nn, jnp.float32), nn_idx=jnp.asarray(nn_idx))


def full_pe(n_seeds, fill):
    model = prediction_error.init(N_OPTIONS, CAPACITY, DIM)
    rng = np.random.default_rng(0)
    n = int(fill * CAPACITY)
    batched = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_seeds, *a.shape)), model)
    return batched.replace(
        starts=jnp.asarray(rng.random((n_seeds, N_OPTIONS, DIM, CAPACITY), dtype=np.float32)),
        deltas=jnp.asarray(rng.normal(0, 0.01, (n_seeds, N_OPTIONS, DIM, CAPACITY)).astype(np.float32)),
        stamp=jnp.asarray(rng.permutation(CAPACITY)[None, None].repeat(n_seeds, 0).repeat(N_OPTIONS, 1)
                          .astype(np.int32)),
        count=jnp.full((n_seeds, N_OPTIONS), n, jnp.int32),
        clock=jnp.full((n_seeds, N_OPTIONS), CAPACITY, jnp.int32),
    )


def novelty_step(exact, separate=False):
    def step(mem, x):
        o, s, key = x
        if separate:
            r = novelty.reward(mem, o, s)
            mem = novelty.insert(mem, o, s, key, exact=exact)
        else:
            r, mem = novelty.observe(mem, o, s, key, exact=exact)
        return mem, r

    return step


def pe_step(model, x, separate=False):
    o, s, _ = x
    s2 = s + 0.01
    if separate:
        r = prediction_error.reward(model, o, s, s2)
        model = prediction_error.insert(model, o, s, s2, None)
    else:
        r, model = prediction_error.observe(model, o, s, s2)
    return model, r


def cmac_setup(n_seeds):
    keys = jax.random.split(jax.random.key(0), n_seeds)
    params = jax.vmap(lambda k: cmac.make(k, (7, 7, 5, 5), 10, n_codings=N_OPTIONS))(keys)
    weights = jax.vmap(lambda p: cmac.init_weights(p, N_ACTIONS, -100.0))(params)
    return params, weights


def cmac_step(carry, x):
    params, weights = carry
    o, s, _ = x
    s2 = jnp.clip(s + 0.01, 0, 1)
    q = cmac.q_values(params, weights, s, o)
    a = jnp.argmax(q)
    y = -1.0 + 0.99 * jnp.max(cmac.q_values(params, weights, s2, o))
    return (params, cmac.update(params, weights, s, a, y, 1.0, o)), y


def nbytes(tree):
    return sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(tree))


def memory_report():
    """Bytes per seed of the multi-valley agent's device arrays, from the real constructors (eval_shape)."""
    key = jax.random.key(0)
    opt_p = jax.eval_shape(lambda: cmac.make(key, (7, 7, 5, 5), 10, n_codings=N_OPTIONS))
    opt_w = jax.eval_shape(lambda: cmac.init_weights(cmac.make(key, (7, 7, 5, 5), 10, N_OPTIONS), 4, -100.0))
    top_p = jax.eval_shape(lambda: cmac.make(key, (5, 5, 3, 3), 10, n_codings=1))
    top_w = jax.eval_shape(lambda: cmac.init_weights(cmac.make(key, (5, 5, 3, 3), 10, 1), N_OPTIONS, 0.0))
    nov = jax.eval_shape(lambda: novelty.init(N_OPTIONS, CAPACITY, DIM))
    pe = jax.eval_shape(lambda: prediction_error.init(N_OPTIONS, CAPACITY, DIM))
    table = jax.eval_shape(lambda: options.SkillTable.empty(512, N_OPTIONS, DIM))
    one = cmac.make(key, (7, 7, 5, 5), 10)
    rows = [
        ("option CMACs: 32 x 10 tilings x 2304 tiles x 4 actions", nbytes(opt_p) + nbytes(opt_w)),
        ("top-level CMAC: 10 tilings x 576 tiles x 32 options", nbytes(top_p) + nbytes(top_w)),
        ("skill table (512 nodes, 32 options)", nbytes(table)),
    ]
    print(f"\nper coding (7,7,5,5): {one.tiles_per_tiling} tiles x 10 tilings x 4 actions x 4 B = "
          f"{cmac.nbytes_per_coding(one, 4) / 1024:.1f} KiB")
    base = sum(b for _, b in rows)
    for name, b in rows:
        print(f"  {name:<58s} {b / 1e6:8.3f} MB")
    for name, mem in (("novelty memories 32 x 2500 x 4 (+ NN cache)", nov),
                      ("prediction-error models 32 x 2500 x 4 x 2 (+ stamps)", pe)):
        b = nbytes(mem)
        print(f"  {name:<58s} {b / 1e6:8.3f} MB")
        print(f"  {'  => total per seed with this motivation':<58s} {(base + b) / 1e6:8.3f} MB "
              f"({(base + b) / 2**20:.2f} MiB); 1000 seeds: {(base + b) * 1000 / 2**30:.1f} GiB")


def main():
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    n_seeds = ARGS.seeds
    steps = 200 if ARGS.quick else ARGS.steps
    if ARGS.quick:
        ARGS.repeats = 1
    print(f"jax {jax.__version__}, devices {jax.devices()}, {n_seeds} seeds, {steps} steps per scan, "
          f"capacity {CAPACITY}, dim {DIM}, {N_OPTIONS} option slots")
    timed("novelty observe (reward+insert), memory full", novelty_step(False),
          shard(full_novelty(n_seeds, 1.0)), n_seeds, steps)
    timed("novelty reward; insert (separate calls), memory full", novelty_step(False, True),
          shard(full_novelty(n_seeds, 1.0)), n_seeds, steps)
    timed("novelty observe, memory half full", novelty_step(False),
          shard(full_novelty(n_seeds, 0.5)), n_seeds, steps)
    timed("novelty observe, memory full, exact=True", novelty_step(True),
          shard(full_novelty(n_seeds, 1.0)), n_seeds, max(steps // 4, 10))
    timed("prediction-error observe (reward+insert), model full", pe_step, shard(full_pe(n_seeds, 1.0)),
          n_seeds, steps)
    timed("prediction-error reward; insert (separate calls), model full", lambda m, x: pe_step(m, x, True),
          shard(full_pe(n_seeds, 1.0)), n_seeds, max(steps // 4, 10))
    timed("prediction-error observe, model half full", pe_step, shard(full_pe(n_seeds, 0.5)), n_seeds,
          steps)
    timed("CMAC option step: q(s), q(s'), update", cmac_step, shard(cmac_setup(n_seeds)), n_seeds, steps)
    memory_report()


if __name__ == "__main__":
    main()
