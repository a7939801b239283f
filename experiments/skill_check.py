"""Check the skills of a development snapshot one by one: start the car at rest near the floor centre of the
skill's source valley, run the skill (ε-greedy on its learned values, no learning) until it leaves its source
cluster or a step cap, and report how long that took and whether it reached the target cluster.

    python experiments/skill_check.py results/development/<run>/snapshot_150000.npz [--seeds 0 1 2] [--trials 20]

A diagnostic for the task phase (docs/tasks.md): a skill that does not leave its valley from rest cannot help a task
that starts there.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.agents import tasks as T
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac, options, qlearning


def run_skill(env, params, table, option_cmac, w, option, position, key, max_steps: int, epsilon: float):
    """One execution of skill `option` from rest at `position`: (steps, outcome code)."""
    src = table.option_src[option]
    st = env.reset(key, params)[1].replace(position=position, velocity=jnp.zeros(2, jnp.float32))
    s = scale(jnp.concatenate([st.position, st.velocity]), env.bounds)

    def body(c):
        st, s, t, _, _, k = c
        k, k1 = jax.random.split(k)
        a = qlearning.epsilon_greedy(k1, cmac.q_values(option_cmac, w, s, option), epsilon)
        obs, st, *_ = env.step(k1, st, a, params)
        s = scale(obs, env.bounds)
        cl = options.nearest_cluster(table, s)
        return st, s, t + 1, cl != src, options.outcome_in_cluster(table, option, cl), k

    init = (st, s, jnp.int32(0), jnp.asarray(False), jnp.int32(options.RUNNING), key)
    _, _, t, _, out, _ = jax.lax.while_loop(lambda c: (~c[3]) & (c[2] < max_steps), body, init)
    return t, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("snapshot")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="development seed indices in the snapshot")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=3_000)
    ap.add_argument("--epsilon", type=float, default=0.01)
    args = ap.parse_args(argv)
    if args.trials < 1 or args.max_steps < 1:
        ap.error("--trials and --max-steps must be positive")
    snap = T.read_snapshot(args.snapshot)
    cfg = T.TaskConfig()
    env = MultiValley(cfg.n_valleys)
    params = env.default_params
    low, high = env.bounds
    rng = np.random.default_rng(0)
    batch = jax.jit(jax.vmap(
        lambda table, off, w, o, pos, key: run_skill(
            env, params, table, cmac.CMACParams(off, cfg.options.resolutions, cfg.options.n_tilings), w, o, pos,
            key, args.max_steps, args.epsilon),
        in_axes=(None, None, None, None, 0, 0)))
    tally = []  # per skill: (between two valleys, success rate, share not out of the source valley)
    for seed in args.seeds:
        sk = T.stack_skills([T.skills_from_snapshot(snap, seed, cfg)])
        table = jax.tree.map(lambda x: x[0], sk.table)
        valid = np.asarray(table.node_valid)
        nodes = np.asarray(table.nodes)[valid]
        node_valley = np.asarray(env.valley_index(jnp.asarray(low[:2] + nodes[:, :2] * (high[:2] - low[:2]))))
        node_cluster = np.asarray(table.node_cluster)[valid]
        valley_of = {int(c): int(np.bincount(node_valley[node_cluster == c]).argmax()) for c in np.unique(node_cluster)}
        print(f"development seed {seed}: cluster -> valley {valley_of}")
        for o in np.flatnonzero(np.asarray(table.option_valid)):
            if o == options.EXPLORATION:
                continue
            src, dst = int(table.option_src[o]), int(table.option_dst[o])
            centre = np.asarray(env.valley_centre(valley_of[src]))
            pos = jnp.asarray(centre + rng.uniform(-0.3, 0.3, (args.trials, 2)), jnp.float32)
            keys = jax.random.split(jax.random.PRNGKey(int(o)), args.trials)
            t, out = (np.asarray(x) for x in batch(table, sk.option_offsets[0], sk.option_w[0], int(o), pos, keys))
            print(f"  skill {o:2d} valley {valley_of[src]} -> {valley_of[dst]}: median {np.median(t):5.0f} steps, "
                  f"success {np.mean(out == options.SUCCESS):.2f}, failure {np.mean(out == options.FAILURE):.2f}, "
                  f"not out after {args.max_steps}: {np.mean(t >= args.max_steps):.2f}", flush=True)
            tally.append((valley_of[src] != valley_of[dst], np.mean(out == options.SUCCESS),
                          np.mean(t >= args.max_steps)))
    if tally:
        between, succ, stuck = (np.asarray(x) for x in zip(*tally, strict=True))
        print(f"summary: {len(tally)} skills ({between.sum()} between two valleys); success >= 0.75: "
              f"{np.sum(succ >= 0.75)} ({np.sum((succ >= 0.75) & between)} between valleys); not out in >= half "
              f"of the trials: {np.sum(stuck >= 0.5)}; mean success {succ.mean():.2f} "
              f"({succ[between].mean() if between.any() else float('nan'):.2f} between valleys)")


if __name__ == "__main__":
    main()
