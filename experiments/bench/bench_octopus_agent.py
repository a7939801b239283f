"""Speed of the octopus skill agent against the bare arm, as ratios measured in one run (paper §4.2).

Three jitted `lax.scan`s over the same number of arms (`--seeds`), each timed after a compile-and-warm-up call:
the bare arm step under random held actions, the developmental agent's step (`OctopusDevelopment.batch_step`:
option choice, policy, arm, skill table, online ES, novelty, top level) and the task phase's lane step
(`OctopusSkillAgent`, one lane per seed, where built). Prints steps/s per arm and the ratios to the bare arm; on a
CPU shared with other jobs only the ratios of one run mean much. Novelty searches only the stored states of the
running option's memory, so the development is timed with memories `--fill` full (default 1.0, the steady state;
a whole development run reports its mean fill per seed as `novelty_fill` in summary.json).

Usage: .venv/bin/python experiments/bench/bench_octopus_agent.py [--seeds 10] [--steps 200] [--repeats 3]
    [--fill 1.0 0.5]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig  # noqa: E402
from imrl_jax.agents.octopus_development import OctopusDevelopment  # noqa: E402
from imrl_jax.learn import options  # noqa: E402


def best_rate(fn, args, n_items: int, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile and warm up
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return n_items / best


def bare_arm(env, n: int, steps: int):
    params = env.developmental_params()
    _, st = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(jax.random.PRNGKey(0), n))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, n, 3), minval=-1.0, maxval=1.0)

    @jax.jit
    def run(st, actions):
        def body(s, a):
            obs, s, _, _, _, _ = jax.vmap(env.step, in_axes=(None, 0, 0, None))(jax.random.PRNGKey(0), s, a, params)
            return s, obs[:, 0]
        return jax.lax.scan(body, st, actions)[1]

    return run, (st, actions)


def dev_agent(n: int, steps: int, n_nodes: int = 150, fill: float = 1.0):
    """The developmental step with a table of `n_nodes` random nodes in 5 clusters and 8 skills per seed, every
    option's novelty memory holding `fill` × its capacity states (random, around the rest state): the step searches
    only the stored states, so an empty memory (a fresh run) would time a step of the first few hundred only."""
    cfg = OctopusDevelopmentConfig(total_steps=steps, chunk_steps=steps, discovery_period=steps, snapshot_steps=())
    agent = OctopusDevelopment(cfg)
    rng = np.random.default_rng(0)
    obs0, _ = agent.env.reset(jax.random.PRNGKey(0), agent.params)
    nodes = np.asarray(obs0)[None] + rng.normal(0, 1.0, (n_nodes, agent.dim))
    labels = rng.integers(0, 5, n_nodes)
    skills = [(a, b) for a in range(5) for b in range(5) if a != b][:8]
    table, _ = options.build(nodes, labels, skills, None, cfg.capacity_nodes, cfg.capacity_options)
    tables = options.stack([table] * n)
    carry = agent.init_batch(range(n))
    mem = carry.memory
    stored = int(round(fill * mem.capacity))
    states = np.asarray(obs0)[None, None, :, None] + rng.normal(0, 1.0, mem.states.shape[1:]).astype(np.float32)
    carry = carry.replace(memory=mem.replace(
        states=jnp.broadcast_to(jnp.asarray(states, jnp.float32), mem.states.shape),
        count=jnp.full_like(mem.count, stored), nn_d2=jnp.ones_like(mem.nn_d2), nn_idx=jnp.zeros_like(mem.nn_idx)))

    @jax.jit
    def run(carry, tables):
        return jax.lax.scan(lambda c, _: agent.batch_step(c, tables), carry, None, length=steps)[1].option

    return run, (carry, tables)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fill", type=float, nargs="+", default=[1.0],
                    help="novelty memory fill(s) to time the development at (1.0: full memories, the long-run case)")
    args = ap.parse_args(argv)
    n, steps = args.seeds, args.steps
    agent = OctopusDevelopment(OctopusDevelopmentConfig())
    rates = {"arm": best_rate(*bare_arm(agent.env, n, steps), n * steps, args.repeats)}
    for f in args.fill:
        rates[f"development (memories {f:.0%} full)"] = best_rate(*dev_agent(n, steps, fill=f), n * steps,
                                                                   args.repeats)
    try:
        from imrl_jax.agents.octopus_skill_agent import bench_lanes
    except ImportError:
        bench_lanes = None
    if bench_lanes is not None:
        rates["task lanes"] = best_rate(*bench_lanes(n, steps), n * steps, args.repeats)
    print(f"{n} arms, {steps} steps per call, best of {args.repeats} (CPU shared with other jobs)")
    for k, v in rates.items():
        print(f"  {k:36s} {v:8.0f} arm-steps/s   {v / rates['arm']:5.2f} x the bare arm")
    return rates


if __name__ == "__main__":
    main()
