"""Check the skills of a development snapshot one by one: start the car at rest near the floor centre of the
skill's source valley, run the skill (ε-greedy on its learned values, no learning) until it leaves its source
cluster or a step cap, and report how long that took and whether it reached the target cluster.

    python experiments/studies/skill_check.py results/development/<run>/snapshot_150000.npz [--seeds 0 1 2] \
        [--trials 20]

With `--practice N` each skill instead runs N times in a row from rest *while learning* by the developmental rule
(one-step Q-learning on the pseudo-reward, lr 1; `--option-gamma` sets its discount, default the paper's 0.99), and
the success share and median steps are printed per sixth of the executions: does practice from rest make the skill
better or worse?

    python experiments/studies/skill_check.py <snapshot> --seeds 0 1 2 --practice 30 [--option-gamma 0.999]

With `--oracle N` it instead runs N episodes of every task under a hand-made task policy over the frozen skills:
at each choice it takes a skill toward the target valley (for a diagonal task, one toward a valley next to it),
and in the target valley a random one of the skills available there; no learning. Episodes start at rest in the
start floor and end as the tasks do (target floor, speed <= 0.03) or after 10^4 steps. A reference for what a
simple task policy over these skills achieves, not a bound: a learned task policy can do better (docs/tasks.md).

    python experiments/studies/skill_check.py <snapshot> --seeds 0 1 2 --oracle 20

A diagnostic for the task phase (docs/tasks.md): a skill that does not leave its valley from rest cannot help a task
that starts there.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from imrl_jax import files
from imrl_jax.agents import skills as S
from imrl_jax.agents.baselines import navigation_episode
from imrl_jax.agents.development import DevelopmentConfig
from imrl_jax.agents.skill_agent import TaskConfig
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac, options, qlearning


def run_skill(env, params, table, option_cmac, w, option, position, key, max_steps: int, epsilon: float,
              learn: bool = False, gamma: float = 0.99, option_config: options.OptionConfig | None = None,
              lr: float = 1.0):
    """One execution of skill `option` from rest at `position`: (steps, outcome code, weights).

    `option_cmac` / `w` hold this skill's coding alone (coding 0; `option` indexes the table). With `learn` the
    skill updates its values on the way by the developmental rule (pseudo-reward of `option_config`, rate lr)."""
    oc = option_config or options.OptionConfig()
    src = table.option_src[option]
    st = env.reset(key, params)[1].replace(position=position, velocity=jnp.zeros(2, jnp.float32))
    s = scale(jnp.concatenate([st.position, st.velocity]), env.bounds)

    def body(c):
        st, s, t, _, _, k, w = c
        k, k1 = jax.random.split(k)
        a = qlearning.epsilon_greedy(k1, cmac.q_values(option_cmac, w, s, 0), epsilon)
        obs, st, *_ = env.step(k1, st, a, params)
        s2 = scale(obs, env.bounds)
        cl = options.nearest_cluster(table, s2)
        out, ended = options.outcome_in_cluster(table, option, cl), cl != src
        if learn:
            r = options.pseudo_reward(out, oc.step_reward, oc.failure_reward)
            y = qlearning.one_step_target(r, cmac.q_values(option_cmac, w, s2, 0), ended, gamma)
            w = cmac.update(option_cmac, w, s, a, y, lr, 0)
        return st, s2, t + 1, ended, out, k, w

    init = (st, s, jnp.int32(0), jnp.asarray(False), jnp.int32(options.RUNNING), key, w)
    _, _, t, _, out, _, w = jax.lax.while_loop(lambda c: (~c[3]) & (c[2] < max_steps), body, init)
    return t, out, w


def practise(env, params, table, option_cmac, w, option, positions, keys, max_steps, epsilon, gamma, oc, lr):
    """Executions from rest at `positions` (N, 2) one after the other, learning throughout: (steps, outcomes) (N,)."""

    def one(w, x):
        t, out, w = run_skill(env, params, table, option_cmac, w, option, *x, max_steps, epsilon, True, gamma, oc,
                             lr)
        return w, (t, out)

    return jax.lax.scan(one, w, (positions, keys))[1]


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("snapshot")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="development seed indices in the snapshot")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=3_000)
    ap.add_argument("--epsilon", type=float, default=0.01)
    ap.add_argument("--practice", type=int, default=0, help="executions per skill while learning (0: no learning)")
    ap.add_argument("--option-gamma", type=float, default=None, help="discount while practising (default 0.99)")
    ap.add_argument("--oracle", type=int, default=0, help="episodes per task under the hand-made task policy")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.max_steps < 1 or args.practice < 0 or args.oracle < 0:
        ap.error("--trials and --max-steps must be positive, --practice and --oracle >= 0")
    if args.oracle and args.practice:
        ap.error("--oracle and --practice are separate modes")
    cfg = TaskConfig()
    dev_config = Path(args.snapshot).parent / files.CONFIG_FILE
    if dev_config.exists():  # the skills' CMAC layout as the development run had it (e.g. other resolutions)
        dev = DevelopmentConfig.from_dict(files.read_json(dev_config)["config"])
        cfg = dataclasses.replace(cfg, options=dataclasses.replace(cfg.options, resolutions=dev.options.resolutions,
                                                                   n_tilings=dev.options.n_tilings))
    try:  # the skills' discount, validated by the rule the agents use
        gamma = options.discount(cfg.options.replace(gamma=args.option_gamma), cfg.qlearning.gamma)
    except ValueError as e:
        ap.error(f"--option-gamma: {e}")
    snap = S.read_snapshot(args.snapshot)
    env = MultiValley(cfg.protocol.n_valleys)
    params = env.default_params
    rng = np.random.default_rng(0)

    def one_cmac(off, w, o):  # skill o's coding alone: the loops then carry one coding's weights, not all
        return cmac.CMACParams(off[o][None], cfg.options.resolutions, cfg.options.n_tilings), w[o][None]

    batch = jax.jit(jax.vmap(
        lambda table, off, w, o, pos, key: run_skill(
            env, params, table, *one_cmac(off, w, o), o, pos, key, args.max_steps, args.epsilon)[:2],
        in_axes=(None, None, None, None, 0, 0)))
    train = jax.jit(lambda table, off, w, o, pos, keys: practise(
        env, params, table, *one_cmac(off, w, o), o, pos, keys, args.max_steps, args.epsilon, gamma, cfg.options,
        cfg.qlearning.lr))
    oracle = jax.jit(jax.vmap(
        lambda table, full, w, voc, task, key: navigation_episode(env, params, table, full, w, voc, task, key,
                                                                  args.epsilon),
        in_axes=(None, None, None, None, 0, 0)))
    oracle_tally = []
    n = args.practice or args.trials
    blocks = [(b, min(b + max(n // 6, 1), n)) for b in range(0, n, max(n // 6, 1))]
    practised = []  # per skill: success per block
    tally = []  # per skill: (between two valleys, success rate, share not out of the source valley)
    for seed in tqdm(args.seeds, desc="seeds", unit="seed"):
        sk = S.stack_skills([S.skills_from_snapshot(snap, seed, cfg)])
        table = jax.tree.map(lambda x: x[0], sk.table)
        voc = S.cluster_valleys(env, table)
        valley_of = {c: int(v) for c, v in enumerate(voc) if v >= 0}
        tqdm.write(f"development seed {seed}: cluster -> valley {valley_of}")
        if args.oracle:
            full = cmac.CMACParams(jnp.asarray(sk.option_offsets[0]), cfg.options.resolutions, cfg.options.n_tilings)
            tasks = jnp.repeat(jnp.arange(env.n_tasks), args.oracle)
            keys = jax.random.split(jax.random.PRNGKey(seed), tasks.shape[0])
            t, ok, arr = (np.asarray(x).reshape(env.n_tasks, args.oracle)
                          for x in oracle(table, full, sk.option_w[0], jnp.asarray(voc), tasks, keys))
            oracle_tally.append((t, ok, arr))
            tqdm.write("  oracle, per task: mean steps (solved share; mean steps to enter the target valley) "
                       + " ".join(f"{int(env.tasks[i, 0])}->{int(env.tasks[i, 1])}:{t[i].mean():.0f}"
                                  f"({ok[i].mean():.2f};{arr[i].mean():.0f})" for i in range(env.n_tasks)))
            continue
        for o in np.flatnonzero(np.asarray(table.option_valid)):
            if o == options.EXPLORATION:
                continue
            src, dst = int(table.option_src[o]), int(table.option_dst[o])
            centre = np.asarray(env.valley_centre(valley_of[src]))
            pos = jnp.asarray(centre + rng.uniform(-0.3, 0.3, (n, 2)), jnp.float32)
            keys = jax.random.split(jax.random.PRNGKey(int(o)), n)
            if args.practice:
                t, out = (np.asarray(x) for x in train(table, sk.option_offsets[0], sk.option_w[0], int(o), pos,
                                                       keys))
                succ = [np.mean(out[a:b] == options.SUCCESS) for a, b in blocks]
                tqdm.write(f"  skill {o:2d} valley {valley_of[src]} -> {valley_of[dst]}, practised: success / "
                           "median steps per block " + "  ".join(f"{x:.2f}/{np.median(t[a:b]):.0f}"
                                                                 for x, (a, b) in zip(succ, blocks, strict=True)))
                if valley_of[src] != valley_of[dst]:
                    practised.append(succ)
                continue
            t, out = (np.asarray(x) for x in batch(table, sk.option_offsets[0], sk.option_w[0], int(o), pos, keys))
            tqdm.write(f"  skill {o:2d} valley {valley_of[src]} -> {valley_of[dst]}: median {np.median(t):5.0f} "
                       f"steps, success {np.mean(out == options.SUCCESS):.2f}, failure "
                       f"{np.mean(out == options.FAILURE):.2f}, not out after {args.max_steps}: "
                       f"{np.mean(t >= args.max_steps):.2f}")
            tally.append((valley_of[src] != valley_of[dst], np.mean(out == options.SUCCESS),
                          np.mean(t >= args.max_steps)))
    if oracle_tally:
        t, ok, arr = (np.stack([x[i] for x in oracle_tally]) for i in range(3))
        print(f"oracle over {len(oracle_tally)} seeds x {env.n_tasks} tasks x {args.oracle} episodes: mean "
              f"{t.mean():.0f} steps per episode (median {np.median(t):.0f}), solved {ok.mean():.2f}; target valley "
              f"entered after {arr.mean():.0f} steps on average (median {np.median(arr):.0f}; never in "
              f"{np.mean(arr >= params.max_steps_in_episode):.2f} of the episodes); mean steps per seed "
              + " ".join(f"{x:.0f}" for x in t.mean(axis=(1, 2))))
    if practised:
        print(f"practice (gamma {gamma}): mean success per block over {len(practised)} skills between two valleys: "
              + " ".join(f"{x:.2f}" for x in np.mean(practised, axis=0)))
    if tally:
        between, succ, stuck = (np.asarray(x) for x in zip(*tally, strict=True))
        print(f"summary: {len(tally)} skills ({between.sum()} between two valleys); success >= 0.75: "
              f"{np.sum(succ >= 0.75)} ({np.sum((succ >= 0.75) & between)} between valleys); not out in >= half "
              f"of the trials: {np.sum(stuck >= 0.5)}; mean success {succ.mean():.2f} "
              f"({succ[between].mean() if between.any() else float('nan'):.2f} between valleys)")


if __name__ == "__main__":
    main()
