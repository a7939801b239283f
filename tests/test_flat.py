"""The "No skills" baseline: learning on an easy task, the Q-learning update, vmap consistency, bad input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import flat_config, replace

from imrl_jax.agents.flat import FlatAgent
from imrl_jax.envs.multivalley import EnvParams
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac
from imrl_jax.learn.qlearning import QLearningConfig
from imrl_jax.runtime import lanes as L
from imrl_jax.runtime.tasks import run_flat
from imrl_jax.runtime.variates import chunk_variates

# An easy pair of tasks, (0, 1) and (1, 0): reach the neighbouring valley at any speed (a mountain-car crossing);
# the learner keeps the paper's CMAC, ε, γ and lr.
EASY = flat_config(
    n_episodes=60, chunk_steps=5_000, task_subset=(0, 3),
    env=EnvParams(goal_speed=1.0, floor_half_width=math.pi / 3, max_steps_in_episode=3_000),
)


def test_flat_agent_improves_on_an_easy_task():
    res = run_flat(EASY, seeds=[0], progress=False)
    x = res.steps_per_episode[0]
    assert np.all(np.isfinite(x))
    assert set(np.unique(res.tasks).tolist()) <= {0, 3}
    first, last = x[:10].mean(), x[-10:].mean()
    assert last < 0.5 * first, (first, last)


def test_flat_agent_with_traces_improves_on_an_easy_task():
    res = run_flat(replace(EASY, trace_lambda=0.9), seeds=[0], progress=False)
    x = res.steps_per_episode[0]
    assert np.all(np.isfinite(x))
    first, last = x[:10].mean(), x[-10:].mean()
    assert last < 0.5 * first, (first, last)


def test_trace_step_spreads_the_correction_over_the_recent_pairs():
    cfg = flat_config(n_episodes=2, chunk_steps=10, trace_lambda=0.9)
    agent = FlatAgent(cfg)
    st = agent.init(jax.random.PRNGKey(3))
    lg = 0.9 * cfg.qlearning.gamma
    assert st.trace.e.shape == (next(k for k in range(1, 1000) if lg**k < 0.1),)  # pairs with (λγ)^k >= 0.1
    step = jax.jit(agent.step)
    states = [st]
    for _ in range(6):
        states.append(step(states[-1]))
    last, prev = states[-1], states[-2]
    np.testing.assert_allclose(np.asarray(last.trace.e[:6]), lg ** np.arange(6), rtol=1e-5)
    assert float(last.trace.e[6]) == 0.0
    # The newest pair's value moves to its target exactly (lr 1); an older pair moves too, by less.
    task = int(prev.env_state.task)
    a0 = int(last.trace.action[0])
    q_new = float(cmac.q_values(last.w_cmac, last.w, prev.s, task)[a0])
    q_next = np.asarray(cmac.q_values(last.w_cmac, prev.w, last.s, task))
    assert q_new == pytest.approx(-1.0 + cfg.qlearning.gamma * q_next.max(), abs=1e-4)
    assert not np.array_equal(np.asarray(last.w), np.asarray(prev.w))


def test_after_a_timeout_reset_the_flat_agent_continues_from_the_reset_state():
    cfg = flat_config(n_episodes=2, chunk_steps=10, timeout_reset=True, env=EnvParams(max_steps_in_episode=3))
    agent = FlatAgent(cfg)
    step = jax.jit(agent.step)
    st = agent.init(jax.random.PRNGKey(2))
    for _ in range(3):
        st = step(st)
    assert int(st.record.count) == 1 and not bool(st.record.solved[0])
    np.testing.assert_array_equal(np.asarray(st.env_state.velocity), 0.0)
    start = int(agent.env.tasks[int(st.env_state.task), 0])
    assert bool(agent.env.in_floor(st.env_state.position, start))
    np.testing.assert_allclose(np.asarray(st.s), np.asarray(scale(agent.env.get_obs(st.env_state), agent.bounds)))


def test_one_step_is_the_q_learning_update():
    cfg = flat_config(n_episodes=2, chunk_steps=10)
    agent = FlatAgent(cfg)
    st = agent.init(jax.random.PRNGKey(3))
    new = jax.jit(agent.step)(st)
    task = int(st.env_state.task)
    # Replay the step by hand: the action is the one whose value changed.
    q_before = np.asarray(cmac.q_values(st.w_cmac, st.w, st.s, task))
    q_after = np.asarray(cmac.q_values(st.w_cmac, new.w, st.s, task))
    changed = np.flatnonzero(~np.isclose(q_before, q_after))
    assert len(changed) == 1
    a = int(changed[0])
    # Init 0 everywhere, a non-terminal step: target −1 + γ·0, reached exactly with lr 1.
    assert q_after[a] == pytest.approx(-1.0, abs=1e-5)
    _, st2, *_ = agent.env.step(None, st.env_state, jnp.asarray(a), agent.params)
    np.testing.assert_allclose(np.asarray(new.env_state.position), np.asarray(st2.position))
    # Only the current task's coding changed.
    other = np.delete(np.arange(agent.env.n_tasks), task)
    np.testing.assert_array_equal(np.asarray(new.w)[other], np.asarray(st.w)[other])


@pytest.mark.parametrize("terminal", [False, True])
def test_timeout_terminal_drops_the_bootstrap_at_a_timeout(terminal):
    """Values from −100 and a 3-step episode cap: a bootstrapped target is −1 + γ·(−100) = −100, the initial value,
    so nothing changes; with timeout_terminal the step that times out reaches r = −1 (lr 1 reaches the target)."""
    cfg = flat_config(n_episodes=2, chunk_steps=10, timeout_terminal=terminal, init_value=-100.0,
                      env=EnvParams(max_steps_in_episode=3), qlearning=QLearningConfig(gamma=0.99),
                      timeout_reset=False)
    agent = FlatAgent(cfg)
    step = jax.jit(agent.step)
    st = step(step(agent.init(jax.random.PRNGKey(3))))
    task = int(st.env_state.task)
    new = step(st)
    assert int(st.record.count) == 0 and int(new.record.count) == 1  # the third step timed out
    q_before = np.asarray(cmac.q_values(st.w_cmac, st.w, st.s, task))
    q_after = np.asarray(cmac.q_values(st.w_cmac, new.w, st.s, task))
    np.testing.assert_allclose(q_before, -100.0, atol=1e-3)
    changed = np.flatnonzero(~np.isclose(q_before, q_after, atol=1e-3))
    if terminal:
        assert len(changed) == 1 and q_after[changed[0]] == pytest.approx(-1.0, abs=1e-4)
    else:
        assert len(changed) == 0


def test_vmap_gives_the_numbers_of_a_single_lane():
    cfg = flat_config(n_episodes=3, chunk_steps=500, env=EnvParams(max_steps_in_episode=500))
    both = run_flat(cfg, seeds=[4, 5], progress=False)
    alone = run_flat(cfg, seeds=[5], progress=False)
    np.testing.assert_array_equal(both.steps_per_episode[1], alone.steps_per_episode[0])
    np.testing.assert_array_equal(both.tasks[1], alone.tasks[0])


def test_finished_lanes_leave_the_batch_and_the_rest_give_the_same_numbers():
    cfg = replace(EASY, n_episodes=4, chunk_steps=250)  # episodes of uneven length
    three = run_flat(cfg, seeds=[4, 5, 6], progress=False)
    # Some lane finished chunks before the last one, and ran no further (fewer lane-steps than 3 full lanes).
    assert three.timings["lane_steps"] < 3 * three.total_steps
    for k, seed in enumerate([4, 5, 6]):
        alone = run_flat(cfg, seeds=[seed], progress=False)
        np.testing.assert_array_equal(three.steps_per_episode[k], alone.steps_per_episode[0])
        np.testing.assert_array_equal(three.solved[k], alone.solved[0])


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="resolutions"):
        flat_config(resolutions=(7, 7, 5))
    with pytest.raises(ValueError, match="chunk_steps"):
        flat_config(chunk_steps=0)
    with pytest.raises(ValueError, match="n_valleys"):
        flat_config(n_valleys=1)
    with pytest.raises(TypeError, match="env"):
        flat_config(env={"goal_speed": 0.03})
    with pytest.raises(ValueError, match="lambda"):
        flat_config(trace_lambda=1.2)
    with pytest.raises(ValueError, match="trace_min"):
        flat_config(trace_lambda=0.9, trace_min=0.0)
    with pytest.raises(ValueError, match="distinct"):
        run_flat(flat_config(n_episodes=1), seeds=[1, 1], progress=False)


@pytest.mark.parametrize("over", [{}, {"timeout_reset": True, "trace_lambda": 0.9}])
def test_a_chunk_of_a_batch_equals_stepping_each_lane_by_hand(over):
    # The chunk runs the protocol only on steps where some lane's episode ended; stepping each lane alone with
    # `agent_step` (which always runs it) from the chunk's own variates must give the same state, bit for bit.
    cfg = flat_config(n_episodes=50, chunk_steps=300, env=EnvParams(max_steps_in_episode=60), **over)
    agent = FlatAgent(cfg)
    st0 = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in range(3)]))
    # Episodes that end on different steps in different lanes.
    st0 = st0.replace(env_state=st0.env_state.replace(time=jnp.asarray([0, 17, 41], jnp.int32)))
    batch = L.chunk_for(agent)(st0)
    step = jax.jit(agent.step)
    for lane in range(3):
        st = jax.tree.map(lambda x, i=lane: x[i], st0)
        key, us = chunk_variates(st.key, cfg.protocol.chunk_steps, agent.n_uniforms)
        st = st.replace(key=key)
        for u in us:
            st = step(st, u)
        for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(jax.tree.map(lambda x, i=lane: x[i], batch)),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(st.record.count) >= 4  # the protocol ran
