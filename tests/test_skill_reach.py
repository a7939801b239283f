"""The skill-reach diagnostic (imrl_jax.analysis.skill_reach) against a direct replay of the arm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.analysis import skill_reach
from imrl_jax.envs.octopus import TARGETS, OctopusArm
from imrl_jax.learn import es, es_online, linear, options


def _elongate_skill():
    """One skill 0 -> 1 whose policy is a constant elongation, a ≈ (1, 0, 0); cluster 1 lies far away, so every
    execution is interrupted after 10 steps in the rest cluster and the same skill is chosen again."""
    env = OctopusArm()
    obs, _ = env.reset(jax.random.PRNGKey(0), env.developmental_params())
    rest = np.asarray(obs, np.float64)
    nodes = np.stack([rest, rest + 1e3])
    table, slots = options.build(nodes, np.array([0, 1]), [(0, 1)], None, 8, 4)
    theta = np.zeros(linear.n_policy_params(env.obs_dim, env.action_dim), np.float32)
    theta[env.obs_dim] = 20.0  # the bias of action row 0: tanh(20) = 1 to float32 precision
    params = es.ESParams(mu=2, lam=3)
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    state = jax.vmap(lambda k: es_online.init(k, jnp.asarray(theta), params))(keys)
    children = jnp.broadcast_to(jnp.asarray(theta), state.children.shape)
    return env, table, slots[(0, 1)], state.replace(children=children)


def _first_hit(env, point, steps):
    """Steps until `point` is inside the arm under the held action (1, 0, 0), by plain stepping."""
    params = env.developmental_params()
    _, st = env.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(lambda s: env.step(jax.random.PRNGKey(0), s, jnp.asarray([1.0, 0.0, 0.0]), params)[1])
    for t in range(1, steps + 1):
        st = step(st)
        if bool(env.target_inside(st, jnp.asarray(point, jnp.float32))):
            return t
    return None


def test_reach_matches_a_direct_replay():
    env, table, slot, state = _elongate_skill()
    direct = _first_hit(env, TARGETS["A"], 30)
    assert direct is not None and direct <= 20  # docs/octopus.md: a = (1, 0, 0) reaches A at about step 10
    res = skill_reach.reach(table, state, {"A": TARGETS["A"], "far": (40.0, 40.0)}, depth=3, weights="current")
    steps, seq = res["A"]
    assert abs(steps - direct) <= 1  # batched float32 stepping may shift the first hit by a step
    assert seq == [slot] * (-(-steps // 10))  # interrupted every 10 steps, the same skill chosen again
    assert res["far"] is None
    assert res["executions"] == 3 and res["dead_ends"] == 0 and not res["truncated"]
    cov = skill_reach.coverage(table, {"A": TARGETS["A"], "rest": (5.5, 0.5)})
    assert cov["A"] == {"nodes": 0, "clusters": []}  # the rest arm does not reach A
    assert cov["rest"] == {"nodes": 1, "clusters": [0]}  # (5.5, 0.5) lies inside the rest arm


def test_reach_refuses_bad_arguments():
    env, table, _, state = _elongate_skill()
    with pytest.raises(ValueError, match="weights"):
        skill_reach.reach(table, state, {"A": TARGETS["A"]}, weights="mean")
    with pytest.raises(ValueError, match="depth"):
        skill_reach.reach(table, state, {"A": TARGETS["A"]}, depth=0)
