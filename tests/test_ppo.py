"""The PPO baseline: GAE and the policy helpers against plain references, the continuing protocol as PPO sees it,
the merge of a seed's lanes, and that it learns an easy variant of a task within a small budget."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.agents import ppo
from imrl_jax.agents.protocol import EpisodeRecord, PhaseConfig
from imrl_jax.envs.gymnax_view import MultiValleyGymnax
from imrl_jax.envs.multivalley import MultiValley


def test_gae_matches_a_python_loop():
    rng = np.random.default_rng(0)
    t_len, n, gamma, lam = 7, 3, 0.9, 0.8
    r = rng.normal(size=(t_len, n)).astype(np.float32)
    v = rng.normal(size=(t_len, n)).astype(np.float32)
    d = np.zeros((t_len, n), np.float32)
    d[2, 0] = d[5, 1] = d[6, 2] = 1.0  # episode ends inside the rollout and at its last step
    last = rng.normal(size=n).astype(np.float32)
    adv_ref = np.zeros((t_len, n))
    for j in range(n):
        a = 0.0
        for t in reversed(range(t_len)):
            nv = last[j] if t == t_len - 1 else v[t + 1, j]
            delta = r[t, j] + gamma * nv * (1 - d[t, j]) - v[t, j]
            a = delta + gamma * lam * (1 - d[t, j]) * a
            adv_ref[t, j] = a
    adv, targets = ppo.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, lam)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(targets, adv_ref + v, rtol=1e-5, atol=1e-6)
    # λ = 1 without ends: the discounted return bootstrapped on the last value, minus V
    adv1, _ = ppo.gae(jnp.asarray(r), jnp.asarray(v), jnp.zeros_like(d), jnp.asarray(last), gamma, 1.0)
    ret = last * gamma**t_len + sum(gamma**k * r[k] for k in range(t_len))
    np.testing.assert_allclose(adv1[0], ret - v[0], rtol=1e-5, atol=1e-5)


def test_log_prob_and_entropy_match_numpy():
    logits = np.array([[0.1, -1.0, 2.0, 0.3], [0.0, 0.0, 0.0, 0.0]], np.float32)
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    a = np.array([2, 1])
    np.testing.assert_allclose(ppo.log_prob(jnp.asarray(logits), jnp.asarray(a)), np.log(p[[0, 1], a]), rtol=1e-6)
    np.testing.assert_allclose(ppo.entropy(jnp.asarray(logits)), -(p * np.log(p)).sum(-1), rtol=1e-6)
    assert float(ppo.entropy(jnp.zeros(4))) == pytest.approx(np.log(4))


def test_config_checks_name_the_field():
    c = ppo.PPOConfig()
    assert c.batch_size == 16 * 128 and c.to_dict()["gamma"] == 0.99
    for kw, msg in [({"lr": 0.0}, "PPOConfig.lr"), ({"gamma": 1.5}, "PPOConfig.gamma"),
                    ({"n_envs": 0}, "PPOConfig.n_envs"), ({"n_minibatches": 3}, "PPOConfig.n_minibatches"),
                    ({"activation": "gelu"}, "PPOConfig.activation")]:
        with pytest.raises((ValueError, TypeError), match=msg):
            ppo.PPOConfig(**kw)
    with pytest.raises(TypeError, match="PhaseConfig"):
        ppo.ProtocolLanes(dataclasses.asdict(PhaseConfig()))
    with pytest.raises(ValueError, match="seeds"):
        ppo.train(c, MultiValleyGymnax(), MultiValleyGymnax().default_params, [0, 0], 10**5)
    with pytest.raises(ValueError, match="total_steps"):
        ppo.train(c, MultiValleyGymnax(), MultiValleyGymnax().default_params, [0], 100)


def test_protocol_lanes_follow_the_continuing_protocol():
    lanes = ppo.ProtocolLanes(PhaseConfig(n_episodes=3, env=PhaseConfig().env.replace(max_steps_in_episode=2)))
    env, p = MultiValley(), lanes.default_params
    obs, lane = lanes.reset(jax.random.PRNGKey(0), p)
    assert obs.shape == (16,) and lanes.observation_space(p).shape == (16,) and lanes.action_space(p).n == 4
    # task 0 (0 -> 1) with the car at rest at valley 1's centre: a success at the first step
    lane = lane.replace(env_state=env.set_task(lane.env_state.replace(position=env.valley_centre(1),
                                                                      velocity=jnp.zeros(2)), 0))
    _, moved, *_ = env.step(None, lane.env_state, jnp.int32(0), p)
    obs, lane2, r, term, trunc, info = lanes.step(jax.random.PRNGKey(1), lane, jnp.int32(0), p)
    assert bool(term) and not bool(trunc) and float(r) == -1.0
    np.testing.assert_array_equal(lane2.env_state.position, moved.position)  # the car stays
    new_task = int(lane2.env_state.task)
    assert env.tasks[new_task, 0] == 1 and int(lane2.env_state.time) == 0  # next task starts in valley 1
    assert float(info["final_observation"][4 + 0]) == 1.0 and float(obs[4 + new_task]) == 1.0
    assert int(lane2.record.count) == 1 and int(lane2.record.lengths[0]) == 1 and bool(lane2.record.solved[0])
    assert int(lane2.end_step[0]) == 1 and int(lane2.t) == 1
    # two steps without success: a timeout, recorded unsolved, ended at lane step 3
    lane3 = lane2
    for k in range(2):
        _, lane3, _, term, trunc, _ = lanes.step(jax.random.PRNGKey(2 + k), lane3, jnp.int32(3), p)
    assert bool(trunc) and not bool(term)
    assert int(lane3.record.count) == 2 and int(lane3.record.lengths[1]) == 2 and not bool(lane3.record.solved[1])
    assert int(lane3.end_step[1]) == 3 and int(lane3.record.tasks[1]) == new_task


def test_protocol_results_merge_a_seeds_lanes_in_the_order_they_ended():
    def rec(lengths, solved):
        lengths = np.asarray(lengths, np.int32)
        return EpisodeRecord(lengths=lengths, tasks=np.arange(lengths.size, dtype=np.int32).reshape(lengths.shape),
                             solved=np.asarray(solved), count=(lengths > 0).sum(-1))

    # one seed, two lanes, E = 3: lane 0 ends at steps 5, 9; lane 1 at 3, 9, 12
    r = rec([[[5, 4, 0], [3, 6, 3]]], [[[True, False, False], [True, True, False]]])
    lanes = ppo.LaneState(env_state=None, record=r, end_step=np.array([[[5, 9, 0], [3, 9, 12]]], np.int32),
                          t=None)
    spe, tasks, solved, steps = ppo.protocol_results(lanes, n_episodes=6)
    np.testing.assert_array_equal(spe[0, :5], [3, 5, 4, 6, 3])  # tie at step 9: lane 0 first
    assert np.isnan(spe[0, 5]) and tasks[0, 5] == -1
    np.testing.assert_array_equal(tasks[0, :5], [3, 0, 1, 4, 5])
    np.testing.assert_array_equal(solved[0, :5], [True, True, False, True, False])
    np.testing.assert_array_equal(steps[0, :5], np.array([3, 5, 9, 9, 12]) * 2)
    spe2, *_ = ppo.protocol_results(lanes, n_episodes=2)
    np.testing.assert_array_equal(spe2, [[3, 5]])


def test_train_on_the_protocol_lanes_two_seeds():
    c = ppo.PPOConfig(n_envs=4, n_steps=16, n_minibatches=2, update_epochs=1)
    lanes = ppo.ProtocolLanes(PhaseConfig(n_episodes=20, env=PhaseConfig().env.replace(max_steps_in_episode=10)))
    runner, m = ppo.train(c, lanes, lanes.default_params, [0, 1], total_steps=3 * c.batch_size, progress=False)
    assert m["reward"].shape == (2, 3) and int(runner.updates[0]) == 3
    spe, tasks, solved, steps = ppo.protocol_results(runner.env_state, 20)
    assert spe.shape == (2, 20)
    k = np.isfinite(spe[0])
    assert k.sum() >= 4 * 19 // 10 and np.all(spe[0, k] <= 10) and np.all(np.diff(steps[0, k]) >= 0)
    assert int(m["episodes"].sum()) >= np.isfinite(spe).sum()  # every recorded episode was counted
    assert not np.array_equal(spe[0], spe[1])  # seeds differ
    assert m["timings"]["env_steps_per_seed"] == 3 * c.batch_size


def test_train_resumes_from_its_checkpoint_with_the_same_result(tmp_path, monkeypatch):
    """A run stopped after its second chunk and started again ends bitwise equal to one that ran through; a
    checkpoint of another config is refused."""
    c = ppo.PPOConfig(n_envs=4, n_steps=8, n_minibatches=2, update_epochs=1)
    lanes = ppo.ProtocolLanes(PhaseConfig(n_episodes=10, env=PhaseConfig().env.replace(max_steps_in_episode=10)))
    kw = dict(total_steps=5 * c.batch_size, chunk_updates=1, progress=False)
    ref, m_ref = ppo.train(c, lanes, lanes.default_params, [0, 1], **kw)
    ckpt = tmp_path / "ppo.npz"
    calls = {"n": 0}
    real = ppo.files.write_checkpoint

    def write_then_stop(*a, **k):
        real(*a, **k)
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(ppo.files, "write_checkpoint", write_then_stop)
    with pytest.raises(KeyboardInterrupt):
        ppo.train(c, lanes, lanes.default_params, [0, 1], checkpoint=ckpt, checkpoint_every_s=0.0, **kw)
    monkeypatch.setattr(ppo.files, "write_checkpoint", real)
    assert ppo.files.read_checkpoint(ckpt, None)[0]["done"] == 2
    out, m = ppo.train(c, lanes, lanes.default_params, [0, 1], checkpoint=ckpt, **kw)
    assert int(out.updates[0]) == 5
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(out), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in ("reward", "entropy", "episodes"):
        np.testing.assert_array_equal(m[k], m_ref[k])
    with pytest.raises(ppo.files.FileFormatError, match="another run"):
        ppo.train(c.replace(lr=1e-3), lanes, lanes.default_params, [0, 1], checkpoint=ckpt, **kw)


def test_ppo_learns_a_task_that_starts_next_to_its_goal():
    """Task 0 (valley 0 -> 1) made easy: floors of half-width 1.0 (the start floor ends 0.09 short of the target
    floor), thrust 0.01 (above gravity: no pumping), any speed counts, 50-step episodes. A random policy needs
    ~40 steps; PPO, within 80 updates of 1 024 steps per seed, about 20."""
    env = MultiValleyGymnax(task=0)
    p = env.default_params.replace(thrust=0.01, goal_speed=0.1, floor_half_width=1.0, max_steps_in_episode=50)
    c = ppo.PPOConfig(n_envs=32, n_steps=32, lr=3e-3)
    _, m = ppo.train(c, env, p, [0, 1], total_steps=80 * c.batch_size, chunk_updates=80, progress=False)
    length = m["episode_steps"] / np.maximum(m["episodes"], 1)  # (seeds, updates)
    first, last = length[:, :8].mean(1), length[:, -16:].mean(1)
    assert np.all(first > 30) and np.all(last < 0.7 * first) and np.all(last < 28), (first, last)
    assert np.all(m["entropy"][:, -16:].mean(1) < m["entropy"][:, :8].mean(1) - 0.2)


def test_count_bonus_counts_repeats_and_cells_split_by_task():
    counts = jnp.zeros(5, jnp.int32).at[1].set(3)
    counts, bonus = ppo.count_bonus(counts, jnp.array([1, 4, 1, 0], jnp.int32), 0.5)
    np.testing.assert_array_equal(counts, [1, 5, 0, 0, 1])
    np.testing.assert_allclose(bonus, 0.5 / np.sqrt([5, 1, 5, 1]), rtol=1e-6)
    lanes = ppo.ProtocolLanes(PhaseConfig())
    assert lanes.n_count_cells(8) == 12 * 8**4
    x = jnp.array([0.0, 0.99, 0.5, 1.3])  # the last dimension outside [0, 1] is clipped into the top bin
    one = lambda t: jnp.concatenate([x, jax.nn.one_hot(t, 12)])  # noqa: E731
    cell = int(lanes.count_cell(one(0), 8))
    assert cell == 0 + 7 * 8 + 4 * 64 + 7 * 512
    assert int(lanes.count_cell(one(5), 8)) == 5 * 8**4 + cell
    with pytest.raises(ValueError, match="count_cell"):
        ppo.make_train(ppo.PPOConfig(count_bonus=0.1), MultiValleyGymnax(), MultiValleyGymnax().default_params, 1)
