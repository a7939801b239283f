"""Why some task-phase lanes solve every task and others do not: the energy the skills leave across their way.

A skill from valley a to a neighbour b pumps energy along one axis (the one a and b differ in). A task into valley v
is solved only when the car is in v's floor with ‖v‖ ≤ 0.03, i.e. with *both* axes' energy low
(`MultiValley.axis_energy`: 0 at rest at a valley centre, 2g/3 = 2.67·10⁻³ on a ridge, at most ~1.4·10⁻³ for a
stop in the floor). Nothing in a skill's pseudo-reward asks it to damp the motion across its own axis, except that
crossing the side ridge fails it; so how much cross-axis energy a lane's skills leave is a matter of what they
happened to learn.

This script runs the task phase of a development snapshot for --episodes episodes (the whole Figure 7's settings
of docs/tasks.md unless --task-set says otherwise), logs the next --log-steps steps of every lane, and prints per
lane the share of solved episodes over the last third of the run beside the mean cross-axis energy while its skills
run (per skill, and over all; `imrl_jax.analysis.skill_energy.cross_axis_energy`), and the correlation of the two
over the lanes (docs/tasks.md).

    python experiments/studies/skill_energy.py results/development/<run>/snapshot_100000.npz [--episodes 1500]
"""

from __future__ import annotations

import argparse
import logging
import time

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.agents import skills as S
from imrl_jax.agents.protocol import records_to_arrays
from imrl_jax.agents.skill_agent import SkillAgent, TaskConfig
from imrl_jax.analysis.skill_energy import cross_axis_energy
from imrl_jax.config import with_overrides
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.runtime.lanes import chunk_for, run_lanes

# The whole Figure 7's settings (docs/tasks.md): discount 0.999 for every task-phase learner, a fresh start after a
# timeout.
SETTINGS = ("options.gamma=0.999", "qlearning.gamma=0.999", "protocol.timeout_reset=true")


def run_and_log(snapshot: str, seeds: list[int], episodes: int, log_steps: int, overrides: list[str]):
    """Task phase for `episodes` episodes, then `log_steps` more steps logged: (record arrays, log dict, skills)."""
    cfg = with_overrides(TaskConfig(), [*overrides, f"protocol.n_episodes={episodes}"])
    snap = S.read_snapshot(snapshot)
    skills = S.stack_skills([S.skills_from_snapshot(snap, i, cfg, snapshot) for i in seeds], cfg.protocol.n_valleys)
    agent = SkillAgent(cfg, int(skills.option_w.shape[1]))
    carry = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in seeds]), skills)
    p = cfg.protocol
    carry, _, _ = run_lanes(chunk_for(agent), carry, skills, episodes, p.chunk_steps, p.step_cap, True, "skill_energy")
    record = records_to_arrays(carry.record)

    def log(st, sk):
        key, k = jax.random.split(st.key)
        us = jax.random.uniform(k, (log_steps, agent.n_uniforms))

        def body(c, u):  # the state a step starts from, and the choice that acted in that step
            n = agent.step(c, sk, u)
            return n, (c.env_state.position, c.env_state.velocity, n.choice)

        return jax.lax.scan(body, st.replace(key=key), us)[1]

    pos, vel, choice = (np.asarray(x) for x in jax.device_get(jax.jit(jax.vmap(log))(carry, skills)))
    return record, {"pos": pos, "vel": vel, "choice": choice}, skills


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("snapshot")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="development seed indices")
    ap.add_argument("--episodes", type=int, default=1_500)
    ap.add_argument("--log-steps", type=int, default=100_000)
    ap.add_argument("--task-set", action="append", default=None, metavar="KEY=VALUE",
                    help=f"TaskConfig override (repeatable); default {' '.join(SETTINGS)}")
    args = ap.parse_args(argv)
    if args.episodes < 3 or args.log_steps < 1:
        ap.error("--episodes must be >= 3 and --log-steps >= 1")
    t0 = time.perf_counter()
    (lengths, _, solved), log, skills = run_and_log(args.snapshot, args.seeds, args.episodes, args.log_steps,
                                                    list(SETTINGS if args.task_set is None else args.task_set))
    env = MultiValley(2)
    last = slice(args.episodes - args.episodes // 3, args.episodes)
    xs, ys = [], []
    for k, seed in enumerate(args.seeds):
        table = jax.tree.map(lambda x, k=k: np.asarray(x[k]), skills.table)
        per, mean = cross_axis_energy(env, table, log["pos"][k], log["vel"][k], log["choice"][k])
        share = float(np.mean(solved[k, last]))
        xs.append(mean)
        ys.append(share)
        print(f"seed {seed}: solved {share:.2f} of the last {args.episodes // 3} episodes "
              f"({np.nanmean(lengths[k, last]):.0f} steps each); cross-axis energy under the skills "
              f"{mean * 1e3:.2f}e-3: " + " ".join(f"{a}>{b} {e * 1e3:.2f}" for (a, b), e in sorted(per.items())))
    ok = np.isfinite(xs)
    r = np.corrcoef(np.asarray(xs)[ok], np.asarray(ys)[ok])[0, 1] if ok.sum() > 2 else float("nan")
    print(f"correlation over {int(ok.sum())} lanes of cross-axis energy and solved share: r = {r:.2f} "
          f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
