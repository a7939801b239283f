"""Speed of the octopus arm: environment steps per second for batches of arms, float32 and float64.

Each measurement runs `--steps` environment steps as one jitted `lax.scan` over a vmapped step (the way the agents
use it), after a compile-and-warm-up call; it prints wall-clock arm-steps/s and, because the shared machine is
loaded by other jobs, also arm-steps per CPU-second of this process. Anchor: the original Java simulator runs
about 400–550 steps/s on one thread (docs/octopus.md); target at 400 arms: ≥ 5 000 arm-steps/s in float32.

`--devices N` splits the batch over N XLA host devices (one thread each; set before JAX starts).
`--profile` also times one batched force evaluation with and without the repulsion term.

Usage: .venv/bin/python experiments/bench/bench_octopus.py [--quick] [--sizes 1 64 400 4096] [--devices 2]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")


def parse():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="sizes 1 and 64, few steps (smoke run)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 400, 4096])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    ap.add_argument(
        "--steps", type=int, default=None, help="environment steps per timed call (default by size)"
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per size (best is printed)")
    ap.add_argument("--devices", type=int, default=1, help="XLA host devices to split the batch over")
    ap.add_argument("--profile", action="store_true", help="also time one force evaluation at 400 arms")
    return ap.parse_args()


ARGS = parse() if __name__ == "__main__" else None
if ARGS is not None and ARGS.devices > 1:
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ARGS.devices}"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import imrl_jax.envs.octopus as octopus  # noqa: E402


def steps_for(b: int, quick: bool) -> int:
    if quick:
        return 4
    return {1: 200, 64: 40, 400: 20}.get(b, 4 if b >= 4096 else 20)


def bench_size(env, b, n_steps, repeats, devices):
    params = env.developmental_params()
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (n_steps, b, env.action_dim), minval=-1.0, maxval=1.0)
    vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def run(s, acts):
        def body(s, a):
            obs, s, *_ = vstep(keys, s, a, params)
            return s, obs[:, 0]

        return jax.lax.scan(body, s, acts)

    run = jax.jit(run)
    if devices > 1 and b % devices == 0:
        mesh = jax.sharding.Mesh(np.array(jax.devices()[:devices]), ("arms",))
        spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("arms"))
        state = jax.device_put(state, spec)
        actions = jax.device_put(
            actions, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "arms"))
        )
    t = time.perf_counter()
    out = run(state, actions)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t
    best_wall, best_cpu = 0.0, 0.0
    s = out[0]
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = run(s, actions)
        jax.block_until_ready(out)
        w, c = time.perf_counter() - w, time.process_time() - c
        best_wall = max(best_wall, n_steps * b / w)
        best_cpu = max(best_cpu, n_steps * b / max(c, 1e-9))
        s = out[0]
    finite = bool(jnp.all(jnp.isfinite(out[1])))
    return best_wall, best_cpu, compile_s, finite


def profile(env, b=400, n=50):
    """ms per batched force evaluation (the step is 100 of them), with and without the repulsion term."""
    params = env.developmental_params()
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    a = jax.random.uniform(jax.random.PRNGKey(1), (b, 3), minval=-1, maxval=1)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    for _ in range(3):
        state = step(keys, state, a, params)[1]
    y = jax.vmap(env.pack)(state).T
    act = jnp.moveaxis(jax.vmap(lambda x: env.muscle_activations(x)[0].T)(a), 0, -1).astype(y.dtype)
    phys = octopus._phys(params)

    def timed(f):
        f = jax.jit(f)
        jax.block_until_ready(f(y, act))
        best = 1e9
        for _ in range(5):
            t = time.process_time()
            for _ in range(n):
                o = f(y, act)
            jax.block_until_ready(o)
            best = min(best, (time.process_time() - t) / n)
        return best * 1e3

    full = timed(lambda y, a: env.derivative(y, a, phys))
    orig = octopus._repulsion
    octopus._repulsion = lambda x, y_, ph: (jnp.zeros_like(x), jnp.zeros_like(y_))
    try:
        no_rep = timed(lambda y, a: env.derivative(y, a, phys))
    finally:
        octopus._repulsion = orig
    t_step = timed(lambda y, a: env.integrate(y, a, phys, 25)) / 100
    share = 100 * (full - no_rep) / full
    print(
        f"  profile at {b} arms (CPU ms): force evaluation {full:.3f}, without repulsion {no_rep:.3f} "
        f"(repulsion {share:.0f} %); per force evaluation inside the RK4 step {t_step:.3f}"
    )


def main():
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = ARGS
    sizes = [1, 64] if args.quick else args.sizes
    print(f"jax {jax.__version__}, devices {jax.devices()}, load average {os.getloadavg()[0]:.1f} "
          f"(machine shared with other jobs: wall figures are pessimistic)")  # fmt: skip
    for dtype in args.dtypes:
        with jax.enable_x64(dtype == "float64"):
            env = octopus.OctopusArm(action_dim=3)
            for b in sizes:
                n = args.steps or steps_for(b, args.quick)
                wall, cpu, comp, finite = bench_size(
                    env, b, n, 1 if args.quick else args.repeats, args.devices
                )
                print(f"{dtype} arms={b:5d}: {wall:9.0f} arm-steps/s wall, {cpu:9.0f} per CPU-s, "
                      f"{wall / b:8.1f} batch-steps/s (compile+first {comp:.1f} s, {n} steps, finite={finite})",
                      flush=True)  # fmt: skip
            if args.profile and not args.quick:
                profile(env)
    return 0


if __name__ == "__main__":
    sys.exit(main())
