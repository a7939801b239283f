"""The octopus skill agent: skill outcomes and pseudo-returns, a tiny developmental period, the task phase."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax import files
from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig, OctopusSkillConfig, OctopusTaskConfig
from imrl_jax.agents.octopus_development import run_octopus_development, skill_end
from imrl_jax.graph.ifige import IFIGEConfig
from imrl_jax.learn import options
from imrl_jax.motivation.novelty import NoveltyConfig

SK = OctopusSkillConfig()


def _table():
    """Two nodes: cluster 0 at x = 0, cluster 1 at x = 10, cluster 2 at x = -10 (1-D states); skill 1: 0 -> 1."""
    table, _ = options.build(np.array([[0.0], [10.0], [-10.0]]), np.array([0, 1, 2]), [(0, 1)], None, 4, 4)
    return table


@pytest.mark.parametrize("cluster_next,steps,want", [
    (1, 3, (options.SUCCESS, -1.0, True, False)),  # leaves into the target cluster: success, −1
    (2, 3, (options.FAILURE, -100.0, True, False)),  # leaves elsewhere: failure, −100 replacing the −1
    (0, 9, (options.RUNNING, -1.0, False, False)),  # still in the source cluster
    (0, 10, (options.RUNNING, -1.0, True, True)),  # interrupted after 10 steps, no failure
])
def test_skill_outcome_pseudo_reward_and_interruption(cluster_next, steps, want):
    out = skill_end(_table(), jnp.int32(1), jnp.int32(cluster_next), jnp.int32(steps), jnp.float32(0.5), SK)
    assert (int(out[0]), float(out[1]), bool(out[2]), bool(out[3])) == want


def test_exploration_option_ends_with_probability_beta_and_earns_nothing():
    t = _table()
    for u, ends in ((0.05, True), (0.5, False)):
        out = skill_end(t, jnp.int32(0), jnp.int32(2), jnp.int32(50), jnp.float32(u), SK)
        assert (int(out[0]), float(out[1]), bool(out[2]), bool(out[3])) == (options.RUNNING, 0.0, ends, False)


def test_fitness_is_the_pseudo_return_of_one_execution():
    """Three steps in the source cluster, then a failure: −1 −1 −1 −100 = −103; ten steps: interrupted at −10."""
    t = _table()
    ret = 0.0
    for k, c in enumerate([0, 0, 0, 2], start=1):
        _, r, ended, _ = skill_end(t, jnp.int32(1), jnp.int32(c), jnp.int32(k), jnp.float32(0.5), SK)
        ret += float(r)
    assert ret == -103.0 and bool(ended)
    ret = sum(float(skill_end(t, jnp.int32(1), jnp.int32(0), jnp.int32(k), jnp.float32(0.5), SK)[1])
              for k in range(1, 11))
    assert ret == -10.0


TINY = OctopusDevelopmentConfig(
    total_steps=600, chunk_steps=300, discovery_period=300, snapshot_steps=(600,), min_cluster_size=3,
    capacity_nodes=256, capacity_options=8, skills=OctopusSkillConfig(mu=2, lam=3, n_evals=2),
    novelty=NoveltyConfig(b=1.0, capacity=64), ifige=IFIGEConfig(alpha=0.25, zeta=1.5),
)


def test_a_tiny_development_and_task_lanes_on_its_snapshot(tmp_path):
    """One tiny developmental period (two chunks, two seeds), then its snapshot's task lanes: one test, so that the
    development runs once whichever test process runs it."""
    out = tmp_path / "octopus_dev"
    res = run_octopus_development(TINY, [0, 1], out=out, progress=False)
    _check_skill_table(res, out)
    _check_task_lanes_batch_equals_single_lanes(out)
    _check_greedy_rollout_from_rest(out)


def _check_skill_table(res, out):
    """The tiny development builds a skill table."""
    assert [p["seed"] for p in res["per_seed"]] == [0, 1]
    assert max(p["n_skills"] for p in res["per_seed"]) >= 1
    snap = files.load_snapshot(out / "snapshot_600.npz")
    assert snap.n_seeds == 2 and str(snap["domain"]) == "octopus"
    valid = snap["table/option_valid"]
    assert valid.shape == (2, 8) and valid[:, 0].all()
    for i, p in enumerate(res["per_seed"]):
        assert valid[i, 1:].sum() == p["n_skills"]
        assert snap["table/node_valid"][i].sum() == p["n_nodes"]
        # skills go between clusters that hold nodes
        src, dst = snap["table/option_src"][i][valid[i]][1:], snap["table/option_dst"][i][valid[i]][1:]
        held = set(snap["table/node_cluster"][i][snap["table/node_valid"][i]].tolist())
        assert set(src.tolist()) <= held and set(dst.tolist()) <= held
    assert snap["option_w"].shape == (2, 8, 297)
    assert (out / "summary.json").exists() and files.read_identity(out)["kind"] == "octopus_development"


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="chunk_steps"):
        OctopusDevelopmentConfig(chunk_steps=3_000)
    with pytest.raises(ValueError, match="interrupt_steps"):
        OctopusSkillConfig(interrupt_steps=0)
    with pytest.raises(ValueError, match="targets"):
        OctopusTaskConfig(targets=("D",))
    with pytest.raises(TypeError):
        dataclasses.replace(TINY, skills=1)
    assert OctopusDevelopmentConfig.from_dict(TINY.to_dict()) == TINY


def _lanes(out, n_episodes=3, max_steps=15, chunk=40):
    from imrl_jax.agents.octopus_skill_agent import OctopusSkillAgent, lane_parts

    parts = lane_parts(out / "snapshot_600.npz")
    agent = OctopusSkillAgent(OctopusTaskConfig(n_episodes=n_episodes, max_steps=max_steps, chunk_steps=chunk),
                              TINY.skills)
    return agent, parts


def _check_task_lanes_batch_equals_single_lanes(out):
    """Two different lanes in one batch against each lane alone (a batch of two copies: the same program)."""
    agent, parts = _lanes(out)
    spec = [(parts[0], "A", 5), (parts[1], "C", 6)]
    lanes, tables = agent.init_lanes([p for p, _, _ in spec], [t for _, t, _ in spec], [s for _, _, s in spec])
    batch = agent.run(lanes, tables)
    assert np.all(np.asarray(batch.episodes) == 3)
    for i, (p, t, s) in enumerate(spec):
        one, tab = agent.init_lanes([p, p], [t, t], [s, s])
        one = agent.run(one, tab)
        np.testing.assert_array_equal(np.asarray(one.lengths[0]), np.asarray(batch.lengths[i]))
        np.testing.assert_array_equal(np.asarray(one.skill_calls[0]), np.asarray(batch.skill_calls[i]))
        np.testing.assert_allclose(np.asarray(one.returns[0]), np.asarray(batch.returns[i]), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(one.top_w[0]), np.asarray(batch.top_w[i]), rtol=1e-5, atol=1e-7)
        assert int(one.es.evaluations[0].sum()) == int(batch.es.evaluations[i].sum())
    # returns: −0.01 per step, +100 instead on the step that reaches the target
    r, n = np.asarray(batch.returns), np.asarray(batch.lengths)
    miss = r < 0
    np.testing.assert_allclose(r[miss], -0.01 * n[miss], rtol=1e-4)
    assert np.all(n[miss] == 15)
    np.testing.assert_allclose(r[~miss], 100 - 0.01 * (n[~miss] - 1), rtol=1e-4)


def _check_greedy_rollout_from_rest(out):
    """The batched greedy rollout from rest: shapes, an invocation at the first step, and a lane's route does not
    depend on the lane beside it in the batch."""
    agent, parts = _lanes(out)
    pair, pair_t = agent.init_lanes([parts[0], parts[1]], ["A", "C"], [0, 1])
    same, same_t = agent.init_lanes([parts[0], parts[0]], ["A", "A"], [0, 0])
    b_states, b_opts, b_hits, b_new = agent.rollout(pair, pair_t, max_steps=12)
    s_states, s_opts, _, s_new = agent.rollout(same, same_t, max_steps=12)
    assert b_states.pos.shape == (13, 2, 2, 12, 2) and b_opts.shape == b_hits.shape == (12, 2)
    assert np.all((b_opts >= 0) & (b_opts < 8)) and bool(b_new[0].all())
    np.testing.assert_array_equal(b_opts[:, 0], s_opts[:, 0])
    np.testing.assert_array_equal(b_new[:, 0], s_new[:, 0])
    np.testing.assert_allclose(np.asarray(b_states.pos[:, 0]), np.asarray(s_states.pos[:, 0]), atol=1e-5)


def test_skill_weights_are_the_current_child_or_the_best_parent():
    """Learning skills run the child under evaluation; frozen skills (and the greedy rollout) the best parent, or
    the current child while no generation is done."""
    from imrl_jax.agents.octopus_development import skill_weights
    from imrl_jax.learn import es, es_online

    p = es.ESParams(mu=2, lam=3)
    st = jax.vmap(lambda k: es_online.init(k, jnp.zeros(5), p))(jax.random.split(jax.random.PRNGKey(0), 2))
    st = st.replace(child=jnp.array([1, 2]))
    parents = st.es.parents.at[1, 0].set(jnp.arange(5.0))
    st = st.replace(es=st.es.replace(generation=jnp.array([0, 1]), parents=parents))
    children = np.asarray(st.children)
    for o in (0, 1):
        np.testing.assert_array_equal(np.asarray(skill_weights(st, o)), children[o, [1, 2][o]])
    np.testing.assert_array_equal(np.asarray(skill_weights(st, 0, best=True)), children[0, 1])  # no generation yet
    np.testing.assert_array_equal(np.asarray(skill_weights(st, 1, best=True)), np.arange(5.0))
    # a slot whose children are all evaluated (child == λ) runs its last child until the generation advances
    st = st.replace(child=jnp.array([3, 3]))
    np.testing.assert_array_equal(np.asarray(skill_weights(st, 0)), children[0, 2])


def test_flat_episode_returns_of_constant_policies():
    """a = tanh(bias) ≈ (1, 0, 0) held (elongate) reaches A at step 10; a = 0 does not reach C in 15 steps."""
    from imrl_jax.agents.octopus_flat import OctopusFlatConfig, episode_returns
    from imrl_jax.envs.octopus import TARGETS, OctopusArm

    env = OctopusArm()
    th = np.zeros((2, 3, 99), np.float32)
    th[0, 0, 98] = 20.0  # bias of a1
    targets = jnp.asarray([TARGETS["A"], TARGETS["C"]], jnp.float32)
    ret, n = jax.jit(lambda t, g: episode_returns(env, t, g, 15))(jnp.asarray(th.reshape(2, -1)), targets)
    assert list(np.asarray(n)) == [10, 15]
    np.testing.assert_allclose(np.asarray(ret), [100 - 0.01 * 9, -0.01 * 15], rtol=1e-5)
    with pytest.raises(ValueError, match="multiple of lam"):
        OctopusFlatConfig(n_episodes=50)
