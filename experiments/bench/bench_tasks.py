"""Where a step of the task-phase skill agent goes (issue TASKS, Figure 7's speed): prints its figures.

    .venv/bin/python experiments/bench/bench_tasks.py [--snapshot PATH] [--lanes 1 3 10 20] [--steps 20000]
        [--shortcuts] [--option-slots 15]

Run it pinned to one core (`taskset -c 0 ...`), as Figure 7's processes run. With the settings of the whole
Figure 7 in docs/tasks.md (discount 0.999 for every task-phase learner, a fresh start after a timeout) on the skills
of a cached development snapshot (default: the first `snapshot_100000.npz` under --runs, else the synthetic
snapshot of `fig7_tasks.py --bench`, `imrl_jax.analysis.fig7.synthetic_snapshot`):

1. the whole chunk (`TaskAgent.run_chunk(..., donate=True)`, as `run_lanes` calls it; compile excluded) per step
   and per lane-step for each lane count;
2. the parts of a step alone, for 10 lanes, each in a `lax.scan` of --steps steps on inputs drawn beforehand:
   the nearest-node search over every node on the frozen layout (and the older search by index, on the table),
   the batch search on states near their anchors (its local branch on most steps), one skill value lookup, a lookup
   and an update, the skill's two lookups and its update (as a step runs them), the domain step with the scaled
   observation, one top-level lookup; a block's uniform variates, all drawn step-major and the head drawn
   step-minor as the chunk draws them;
3. with --shortcuts, two exact shortcuts of the nearest-node search, measured on the states of a real run
   (docs/tasks.md): how often a lane (and every lane of the batch of 10) may skip the search because
   s' is within a safe radius of the last nearest node; and what share of the nodes lie on a cluster boundary of
   the 4-D Delaunay triangulation (only those can decide the nearest cluster).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.agents import skills as S
from imrl_jax.agents.protocol import PhaseConfig
from imrl_jax.agents.skill_agent import SkillAgent, TaskConfig
from imrl_jax.analysis.fig7 import synthetic_snapshot
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac, options
from imrl_jax.learn.options import OptionConfig
from imrl_jax.learn.qlearning import QLearningConfig
from imrl_jax.runtime import variates as V
from imrl_jax.runtime.lanes import chunk_for


def parse():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--snapshot", default=None, help="a development snapshot_<step>.npz (default: see docstring)")
    ap.add_argument("--runs", default="results/development", help="where development runs are cached")
    ap.add_argument("--lanes", type=int, nargs="+", default=[1, 3, 10, 20])
    ap.add_argument("--steps", type=int, default=20_000, help="steps per timed call")
    ap.add_argument("--warmup-chunks", type=int, default=3, help="chunks run before the timed one")
    ap.add_argument("--shortcuts", action="store_true", help="also measure the two nearest-search shortcuts")
    ap.add_argument("--option-slots", type=int, default=0,
                    help="option capacity of the batch (0: what the lanes use; the lane pool gives every batch the "
                         "whole Figure 7's, 15)")
    return ap.parse_args()


def load_snapshot(args) -> tuple[dict, str]:
    if args.snapshot:
        return S.read_snapshot(args.snapshot), args.snapshot
    for p in sorted(Path(args.runs).glob("*/snapshot_100000.npz")):
        return S.read_snapshot(p), str(p)
    return synthetic_snapshot(), "synthetic (400 nodes, 8 skills)"


def setup(snap: dict, lanes: int, steps: int, option_slots: int = 0):
    phase = PhaseConfig(n_episodes=1_000_000, chunk_steps=steps, max_total_steps=steps, timeout_reset=True)
    cfg = TaskConfig(protocol=phase, qlearning=QLearningConfig(gamma=0.999), options=OptionConfig(gamma=0.999))
    n_dev = int(snap["option_w"].shape[0])
    parts = [S.skills_from_snapshot(snap, i % n_dev, cfg) for i in range(lanes)]
    cap = S.skills_capacity(parts)
    skills = S.stack_skills(parts, capacity=cap._replace(options=max(cap.options, option_slots)))
    agent = SkillAgent(cfg, int(skills.option_w.shape[1]))
    st = jax.vmap(agent.init)(jax.random.split(jax.random.PRNGKey(0), lanes), skills)
    return agent, skills, st


def best_of(f, repeats: int = 3) -> float:
    jax.block_until_ready(f())
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f())
        best = min(best, time.perf_counter() - t)
    return best


def whole_chunk(snap, args) -> None:
    print(f"1. the whole chunk (compile excluded){f', {args.option_slots} option slots' if args.option_slots else ''}:")
    for lanes in args.lanes:
        agent, skills, st = setup(snap, lanes, args.steps, args.option_slots)
        st = jax.tree.map(jnp.copy, st)  # a buffer per leaf: the chunks donate their input, as in run_lanes
        for _ in range(args.warmup_chunks):  # past the first episodes, where every lane chooses often
            st = chunk_for(agent)(st, skills, donate=True)
        jax.block_until_ready(st)
        t = time.perf_counter()
        jax.block_until_ready(chunk_for(agent)(st, skills, donate=True))
        dt = (time.perf_counter() - t) / args.steps
        print(f"   {lanes:3d} lanes: {dt * 1e6:7.2f} us per step, {lanes / dt:9.0f} lane-steps/s", flush=True)


def parts(snap, args) -> None:
    lanes, steps = 10, args.steps
    agent, skills, st = setup(snap, lanes, steps)
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    xs = (jax.random.uniform(k[0], (steps, lanes, agent.env.obs_dim)),  # states in [0, 1]^d
          jax.random.randint(k[1], (steps, lanes), 1, agent.n_options),  # a skill slot
          jax.random.randint(k[2], (steps, lanes), 0, agent.env.n_actions),  # an action
          jax.random.randint(k[3], (steps, lanes), 0, agent.env.n_tasks))  # a task
    oc = jax.vmap(agent.option_cmac)(skills)
    lookup = jax.vmap(cmac.q_values)

    def two_lookups_update(w, x):
        s, o, a = x[:3]
        q = lookup(oc, w, s, o)
        q_next = lookup(oc, w, 1.0 - s, o)
        return jax.vmap(lambda p, w, s, a, o, q, y: cmac.update(p, w, s, a, y, 1.0, o, q=q[a]))(
            oc, w, s, a, o, q, q_next.max(axis=-1)), None

    def lookup_update(w, x):
        s, o, a = x[:3]
        q = lookup(oc, w, s, o)
        return jax.vmap(lambda p, w, s, a, o, q: cmac.update(p, w, s, a, -1.0, 1.0, o, q=q[a]))(
            oc, w, s, a, o, q), None

    def env_step(es, x):
        obs, es, _, terminated, truncated, _ = jax.vmap(agent.env.step, in_axes=(None, 0, 0, None))(
            None, es, x[2], agent.params)
        return es, (scale(obs, agent.bounds), terminated | truncated)

    # States a little off random valid nodes (their anchors): the batch search's local branch on most steps.
    valid = np.asarray(skills.table.node_valid)
    rng = np.random.default_rng(3)
    anchors = np.stack([rng.choice(np.flatnonzero(v), steps) for v in valid], 1).astype(np.int32)  # (steps, lanes)
    near_s = np.asarray(skills.table.nodes)[np.arange(lanes)[None], anchors]
    near_s = jnp.asarray(near_s + rng.normal(0, 0.005, near_s.shape), jnp.float32)
    xs = (*xs, near_s, jnp.asarray(anchors))
    inside = jax.jit(jax.vmap(jax.vmap(lambda f, a, s: options.near_inside(f, options.near_row(f, a), s)),
                              in_axes=(None, 0, 0)))(skills.nodes, jnp.asarray(anchors), near_s)
    # The read-only parts return their values as scan outputs, so that nothing but the part itself is timed.
    cases = [
        ("nearest-node search, every node", None,
         lambda c, x: (c, jax.vmap(options.nearest_cluster_frozen)(skills.nodes, x[0]))),
        (f"batch search near the anchors ({float(jnp.mean(jnp.all(inside, 1))):.0%} of steps local)", None,
         lambda c, x: (c, agent.search_batch(skills.nodes, x[4], x[5])[0])),
        ("nearest-node search, by index (the table)", None,
         lambda c, x: (c, jax.vmap(options.nearest_cluster)(skills.table, x[0]))),
        ("skill value lookup", None, lambda c, x: (c, lookup(oc, st.option_w, x[0], x[1]))),
        ("skill lookup + update", st.option_w, lookup_update),
        ("skill: two lookups + update", st.option_w, two_lookups_update),
        ("domain step + scaled observation", st.env_state, env_step),
        ("top-level value lookup", None, lambda c, x: (c, lookup(st.top_cmac, st.top_w, x[0], x[3]))),
    ]
    print(f"2. parts of a step alone, {lanes} lanes ({agent.n_options} skill slots, "
          f"{skills.table.nodes.shape[1]} node slots):")
    for name, carry, body in cases:
        f = jax.jit(lambda c, xs, body=body: jax.lax.scan(body, c, xs))
        dt = best_of(lambda f=f, carry=carry: f(carry, xs)) / steps
        print(f"   {name:44s} {dt * 1e6:6.2f} us per step", flush=True)
    # A block's variates: every one drawn step-major, and the head the chunk draws, step-minor (which XLA's CPU
    # code vectorises) and moved to the loop's order (`tasks.scan_in_blocks`), per step of the block.
    block, n, head = V.variate_block(steps), agent.n_uniforms, 2 + agent.env.n_actions + 1
    counts = (jnp.arange(block, dtype=jnp.uint32)[None, :] * n + jnp.arange(head, dtype=jnp.uint32)[:, None])
    draws = [(f"variates: all {n} drawn step-major", jax.jit(jax.vmap(lambda k: jax.random.uniform(k, (block, n))))),
             (f"variates: the first {head} step-minor (the chunk)",
              jax.jit(lambda ks: jnp.moveaxis(jax.vmap(V.uniform_at, in_axes=(0, None))(ks, counts), 2, 0)))]
    for name, f in draws:
        dt = best_of(lambda f=f: f(st.key)) / block
        print(f"   {name:44s} {dt * 1e6:6.2f} us per step", flush=True)


def shortcuts(snap, args) -> None:
    from scipy.spatial import Delaunay

    lanes, steps = 10, args.steps
    agent, skills, st = setup(snap, lanes, steps)
    for _ in range(args.warmup_chunks):
        st = chunk_for(agent)(st, skills)
    us = jax.random.uniform(jax.random.PRNGKey(2), (steps, lanes, agent.n_uniforms))

    def body(st, u):
        st = jax.vmap(agent.agent_step)(st, skills, u)
        return st, st.s

    states = np.asarray(jax.jit(lambda st, us: jax.lax.scan(body, st, us)[1])(st, us))  # (steps, lanes, d)
    passes, boundary = np.zeros((steps, lanes), bool), []
    for lane in range(lanes):
        valid = np.asarray(skills.table.node_valid[lane])
        nodes = np.asarray(skills.table.nodes[lane])[valid].astype(np.float64)
        cluster = np.asarray(skills.table.node_cluster[lane])[valid]
        dist = np.sqrt(((nodes[:, None] - nodes[None]) ** 2).sum(-1))
        # s' is nearest to a node of cluster(a) if |s' - a| < r(a) / 2, r(a) = distance from a to the nearest node of
        # another cluster (triangle inequality); 0.49 leaves room for float rounding.
        radius = 0.49 * np.where(cluster[:, None] != cluster[None], dist, np.inf).min(axis=1)
        anchor = -1
        for t in range(steps):
            s = states[t, lane]
            if anchor >= 0 and np.sqrt(((s - nodes[anchor]) ** 2).sum()) < radius[anchor]:
                passes[t, lane] = True
            else:
                anchor = int(((nodes - s) ** 2).sum(axis=1).argmin())
        indptr, neighbours = Delaunay(nodes).vertex_neighbor_vertices
        boundary.append(np.mean([np.any(cluster[neighbours[indptr[i]:indptr[i + 1]]] != cluster[i])
                                 for i in range(len(nodes))]))
    print(f"3. nearest-search shortcuts on {steps} steps of {lanes} lanes:")
    print(f"   safe radius: a lane may skip the search on {passes.mean():.1%} of its steps, every lane of the batch "
          f"on {passes.all(axis=1).mean():.1%}")
    print(f"   Delaunay cluster boundary: {np.mean(boundary):.0%} of the nodes (per lane "
          f"{', '.join(f'{b:.2f}' for b in boundary)})")


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = parse()
    snap, name = load_snapshot(args)
    print(f"skills of {name}; {jax.devices()[0].platform}, {args.steps} steps per timed call")
    whole_chunk(snap, args)
    parts(snap, args)
    if args.shortcuts:
        shortcuts(snap, args)


if __name__ == "__main__":
    main()
