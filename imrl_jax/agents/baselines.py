"""Reference lines and diagnostics of the task phase (not agents that learn): the hand-made controller behind
Figure 7's optimum estimate, and a hand-made task policy over frozen skills that shows what a skill set allows.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac, options, qlearning
from imrl_jax.learn.options import SkillTable


# ----------------------------------------------------------------------------------------------- optimum estimate
def pumping_action(env: MultiValley, state: EnvState, brake_speed) -> jax.Array:
    """A hand-made controller for the current task (the reference line of Fig. 7). The dynamics are separable per
    axis and every action pushes both axes, so each axis is controlled on its own: an axis whose valley differs
    from the target's pumps energy (push along the velocity, toward the target when at rest) until it crosses;
    an axis already in the target valley brakes (push against the velocity) while its speed exceeds
    `brake_speed`, else pushes toward the target centre."""
    target = jnp.asarray(env.tasks)[state.task, 1]
    centre = env.valley_centre(target)
    p, v = state.position, state.velocity
    here = env.valley_index(p)
    n = env.n_valleys
    axis_here = jnp.stack([here % n, here // n])
    axis_target = jnp.stack([target % n, target // n])
    toward = jnp.sign(centre - p)
    pump = jnp.where(v != 0, jnp.sign(v), toward)
    settle = jnp.where(jnp.abs(v) > brake_speed, -jnp.sign(v), toward)
    push = jnp.where(axis_here != axis_target, pump, settle)
    push = jnp.where(push == 0, 1.0, push)
    # ACTIONS rows: bit 0 = east (+x), bit 1 = south (−y).
    return ((push[0] > 0).astype(jnp.int32) + 2 * (push[1] < 0).astype(jnp.int32)).astype(jnp.int32)


def controller_steps(env: MultiValley, key: jax.Array, task, brake_speed, max_steps: int = 10_000) -> jax.Array:
    """Steps the controller needs for `task` from a random rest start in its floor: () int32 (max_steps if it
    never succeeds)."""
    params = EnvParams(max_steps_in_episode=max_steps)
    _, state = env.reset(key, params, task)

    def body(carry):
        st, _, n = carry
        _, st, _, term, _, _ = env.step(key, st, pumping_action(env, st, brake_speed), params)
        return st, term, n + 1

    def cond(carry):
        return ~carry[1] & (carry[2] < max_steps)

    _, _, n = jax.lax.while_loop(cond, body, (state, jnp.asarray(False), jnp.zeros((), jnp.int32)))
    return n


def estimate_optimal_steps(
    n_valleys: int = 2, n_starts: int = 200, brake_speeds: Sequence[float] = (0.0, 0.005, 0.01, 0.02, 0.03),
    seed: int = 0,
) -> dict[str, Any]:
    """Mean steps per task of the best hand-made controller (`pumping_action`, best `brake_speed` per task) over
    `n_starts` random rest starts in the start floor, as the protocol's episodes mostly start there. An upper bound
    on the optimum. Returns {"per_task": (T,), "mean": float, "brake_speed": (T,)}."""
    env = MultiValley(n_valleys)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_starts)
    f = jax.jit(jax.vmap(jax.vmap(jax.vmap(lambda k, t, b: controller_steps(env, k, t, b),
                                           in_axes=(0, None, None)), in_axes=(None, 0, None)),
                         in_axes=(None, None, 0)))
    steps = np.asarray(f(keys, jnp.arange(env.n_tasks), jnp.asarray(brake_speeds, jnp.float32)))  # (B, T, n)
    mean = steps.mean(axis=-1)  # (B, T)
    best = mean.argmin(axis=0)
    per_task = mean[best, np.arange(env.n_tasks)]
    return {"per_task": per_task, "mean": float(per_task.mean()),
            "brake_speed": np.asarray(brake_speeds)[best], "all": mean}

# ----------------------------------------------------------------------------------------------- navigation
def navigation_choice(env: MultiValley, table: SkillTable, valley_of_cluster: jax.Array, cluster: jax.Array,
                      target: jax.Array, u: jax.Array) -> jax.Array:
    """The hand-made task policy's choice in `cluster` for target valley `target`: () int32 option slot.

    Outside the target valley, an available skill whose target valley is fewest grid steps from `target` (for a
    diagonal task, either neighbour); in the target valley, any available skill; ties at random from `u` (O,)
    uniforms. EXPLORATION (slot 0) when no skill is available there (the caller then acts at random)."""
    n = env.n_valleys
    ncl = valley_of_cluster.shape[0]
    if ncl == 0:
        raise ValueError("valley_of_cluster is empty: the skill table has no clustered nodes (cluster_valleys)")
    dst = jnp.where(table.option_valid, valley_of_cluster[jnp.clip(table.option_dst, 0, ncl - 1)], -1)
    hops = jnp.abs(dst % n - target % n) + jnp.abs(dst // n - target // n)
    here = valley_of_cluster[jnp.clip(cluster, 0, ncl - 1)]
    avail = options.available_in_cluster(table, cluster).at[options.EXPLORATION].set(False)
    score = jnp.where(here == target, 0, hops) + 0.5 * u
    pick = jnp.argmin(jnp.where(avail, score, jnp.inf)).astype(jnp.int32)
    return jnp.where(jnp.any(avail), pick, jnp.int32(options.EXPLORATION))


def navigation_episode(env: MultiValley, params: EnvParams, skills_table: SkillTable, option_cmac: cmac.CMACParams,
                       option_w: jax.Array, valley_of_cluster: jax.Array, task, key: jax.Array,
                       epsilon: float = 0.01) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One episode of `task` from rest in its start floor under `navigation_choice` over frozen skills (ε-greedy on
    their values, no learning; a choice ends when its skill leaves its source cluster; random actions where no skill
    is available): (steps, solved, steps until the car first entered the target valley at any speed; the cap if
    never). A diagnostic of what the skills allow a simple task policy (docs/tasks.md), not part of Fig. 7."""
    table = skills_table
    target = jnp.asarray(env.tasks)[task, 1]
    _, st = env.reset(key, params, task)
    s = scale(env.get_obs(st), env.bounds)
    cap = params.max_steps_in_episode

    def body(c):
        st, s, opt, t, _, k, arrived = c
        arrived = jnp.where((arrived < 0) & (env.valley_index(st.position) == target), t, arrived)
        k, k_u, k_a = jax.random.split(k, 3)
        u = jax.random.uniform(k_u, (table.option_valid.shape[0] + env.n_actions + 2,))
        cl = options.nearest_cluster(table, s)
        need = (opt == options.EXPLORATION) | (cl != table.option_src[opt])
        opt = jnp.where(need, navigation_choice(env, table, valley_of_cluster, cl, target,
                                                u[: table.option_valid.shape[0]]), opt)
        a_skill = qlearning.epsilon_greedy_u(u[-(env.n_actions + 2):-1], cmac.q_values(option_cmac, option_w, s, opt),
                                             epsilon)
        a = jnp.where(opt == options.EXPLORATION, qlearning.uniform_int(u[-1], env.n_actions), a_skill)
        obs, st, _, terminated, truncated, _ = env.step(k_a, st, a, params)
        return st, scale(obs, env.bounds), opt, t + 1, terminated | truncated, k, arrived

    init = (st, s, jnp.int32(options.EXPLORATION), jnp.int32(0), jnp.asarray(False), key, jnp.int32(-1))
    _, _, _, t, _, _, arrived = jax.lax.while_loop(lambda c: ~c[4], body, init)
    solved = t < cap
    return t, solved, jnp.where(arrived < 0, jnp.where(solved, t, cap), arrived)
