"""What a skill repertoire can reach (paper §4.2.3, Fig. 9): every sequence of skills from the arm's rest state.

The greedy top level of the task phase can only produce sequences of skill executions (where a skill is available,
the exploration option is not: docs/octopus.md), and the arm is deterministic, so the targets that *some* policy
over the skills reaches within d invocations are found by executing every such sequence. A target no sequence
reaches cannot be reached by any learned top level; only the ES's perturbed children and the exploration option
get there during learning.

    res = reach(table, es_state, {"C": (11.5, 3.0)}, depth=4)     # one seed (unstacked table, stacked ES)
    res["C"]  -> (steps, [option, ...]) of the fastest sequence, or None
    coverage(table, {"C": ...})                                    # graph nodes whose arm covers each target

An execution runs the skill as the task phase does (a = tanh(W s + b) on the scaled state, to its natural end in
another cluster or its interruption after `interrupt_steps`); `weights` picks the ES's best parent ("best") or the
child it evaluates now ("current").
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.agents.octopus_config import OctopusSkillConfig
from imrl_jax.agents.octopus_development import skill_end
from imrl_jax.envs.octopus import EnvState, OctopusArm
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import es_online, linear, options
from imrl_jax.learn.options import SkillTable


def _executor(env: OctopusArm, params, skills: OctopusSkillConfig, n_targets: int):
    """jit(vmap) of one skill execution over a batch: (env_state, obs, theta (B, 297), option (B,)) →
    (env_state, obs, steps (B,), first hit step per target (B, n_targets) or −1, end cluster (B,))."""

    def one(table, env_state, obs, theta, option, points):
        def body(carry, t):
            st, ob, done, hits = carry
            a = linear.policy(theta, scale(ob, env.bounds))
            ob2, st2, *_ = env.step(jax.random.PRNGKey(0), st, a, params)  # the arm is deterministic
            ob2 = ob2.astype(jnp.float32)
            inside = jax.vmap(lambda p: env.target_inside(st2, p))(points)
            _, _, end, _ = skill_end(table, option, options.nearest_cluster(table, ob2), t + 1, 1.0, skills)
            hits = jnp.where(~done & inside & (hits < 0), t + 1, hits)
            st = jax.tree.map(lambda x, y: jnp.where(done, x, y), st, st2)
            ob = jnp.where(done, ob, ob2)
            return (st, ob, done | end, hits), ~done

        init = (env_state, obs, jnp.asarray(False), -jnp.ones((n_targets,), jnp.int32))
        (st, ob, _, hits), ran = jax.lax.scan(body, init, jnp.arange(skills.interrupt_steps))
        return st, ob, jnp.sum(ran.astype(jnp.int32)), hits, options.nearest_cluster(table, ob)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, None)))


def _bucket(n: int) -> int:
    """The next power of two >= n (at least 8)."""
    return max(8, 1 << (n - 1).bit_length())


def reach(table: SkillTable, es_state: es_online.OnlineESState, targets: Mapping[str, tuple[float, float]],
          depth: int = 4, weights: str = "best", skills: OctopusSkillConfig | None = None,
          max_frontier: int = 512) -> dict:
    """Breadth-first execution of every skill sequence of length ≤ depth from rest for one seed.

    Returns {target: (steps, [option slots]) of the fewest-step hit, or None} plus "executions" (how many skill
    executions ran), "dead_ends" (sequences that ended in a cluster without skills) and "truncated" (whether
    the frontier was cut at max_frontier, breadth first in slot order)."""
    if weights not in ("best", "current"):
        raise ValueError(f"weights must be 'best' or 'current', got {weights!r}")
    if depth < 1:
        raise ValueError(f"depth must be >= 1, got {depth}")
    skills = skills or OctopusSkillConfig()
    env = OctopusArm()
    params = env.developmental_params()
    names = list(targets)
    points = jnp.asarray(np.asarray([targets[t] for t in names], np.float32).reshape(-1, 2))
    run = _executor(env, params, skills, len(names))
    table = jax.tree.map(jnp.asarray, table)
    es_state = jax.tree.map(jnp.asarray, es_state)
    pick = es_online.best if weights == "best" else es_online.current
    thetas = jax.vmap(pick)(es_state)  # (O, 297)
    avail_of = jax.jit(lambda c: options.available_in_cluster(table, c))

    obs, st = env.reset(jax.random.PRNGKey(0), params)
    frontier = [(st, obs.astype(jnp.float32), int(options.nearest_cluster(table, obs.astype(jnp.float32))), 0, ())]
    found: dict[str, tuple[int, list[int]] | None] = {t: None for t in names}
    executions = dead_ends = 0
    truncated = False
    for _ in range(depth):
        jobs = []
        for item in frontier:
            avail = np.array(avail_of(jnp.asarray(item[2], jnp.int32)))
            avail[options.EXPLORATION] = False
            slots = np.nonzero(avail)[0]
            if not len(slots):
                dead_ends += 1
            jobs += [(item, int(o)) for o in slots]
        if not jobs:
            break
        if len(jobs) > max_frontier:
            jobs, truncated = jobs[:max_frontier], True
        padded = jobs + [jobs[-1]] * (_bucket(len(jobs)) - len(jobs))  # few batch shapes, few compiles
        states = jax.tree.map(lambda *x: jnp.stack(x), *[j[0][0] for j in padded])
        obs_b = jnp.stack([j[0][1] for j in padded])
        opts = jnp.asarray([o for _, o in padded], jnp.int32)
        st_b, ob_b, n_b, hit_b, cl_b = run(table, states, obs_b, thetas[opts], opts, points)
        executions += len(jobs)
        n_b, hit_b, cl_b = np.asarray(n_b), np.asarray(hit_b), np.asarray(cl_b)
        frontier = []
        for i, ((_, _, _, steps, seq), o) in enumerate(jobs):
            path = [*seq, o]
            for j, t in enumerate(names):
                if hit_b[i, j] >= 0 and (found[t] is None or steps + hit_b[i, j] < found[t][0]):
                    found[t] = (int(steps + hit_b[i, j]), path)
            frontier.append((jax.tree.map(lambda x, i=i: x[i], st_b), ob_b[i], int(cl_b[i]), steps + int(n_b[i]),
                             tuple(path)))
    return {**found, "executions": executions, "dead_ends": dead_ends, "truncated": truncated}


def coverage(table: SkillTable, targets: Mapping[str, tuple[float, float]]) -> dict[str, dict]:
    """For one seed's skill table (raw-unit nodes): per target, how many graph nodes hold an arm that covers the
    target and their clusters. {target: {"nodes": int, "clusters": [ids]}}."""
    env = OctopusArm()
    n = env.n_compartments
    nodes = np.asarray(table.nodes)[np.asarray(table.node_valid)]
    labels = np.asarray(table.node_cluster)[np.asarray(table.node_valid)]

    def inside(obs, point):
        per_node = obs[2:].reshape(2, n, 4)
        st = EnvState(theta=obs[0], omega=obs[1], pos=per_node[..., :2], vel=per_node[..., 2:],
                      time=jnp.zeros((), jnp.int32))
        return env.target_inside(st, point)

    f = jax.jit(jax.vmap(inside, in_axes=(0, None)))
    out = {}
    for t, p in targets.items():
        hit = np.asarray(f(jnp.asarray(nodes, jnp.float32), jnp.asarray(p, jnp.float32))) if len(nodes) else \
            np.zeros(0, bool)
        out[t] = {"nodes": int(hit.sum()), "clusters": sorted({int(c) for c in labels[hit]})}
    return out
