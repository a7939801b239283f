"""The task phase: the continuing protocol on hand-made states, the skill agent on a hand-made snapshot and on a
development snapshot made here, and the reference controller."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import flat_config, replace, task_config
from flax import struct

from imrl_jax.agents import baselines as B
from imrl_jax.agents import protocol as PR
from imrl_jax.agents import skill_agent as SA
from imrl_jax.agents import skills as S
from imrl_jax.agents.development import DevelopmentConfig, OGAHCConfig, run_development
from imrl_jax.config import with_overrides
from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac
from imrl_jax.learn.options import OptionConfig, SkillTable
from imrl_jax.runtime import lanes as L
from imrl_jax.runtime import tasks as RT
from imrl_jax.runtime import variates as V

ENV = MultiValley(2)
ADJACENT = [(0, 1), (1, 0), (0, 2), (2, 0), (1, 3), (3, 1), (2, 3), (3, 2)]


def handmade_snapshot(n_seeds=2, grid=8, n_options=12, n_nodes=80, skills=ADJACENT):
    """4 clusters = the 4 valleys (nodes on a grid of cell centres at rest, so c(s) is the valley of s), one skill
    per ordered pair of adjacent valleys in slots 1..8, fresh option values (−100)."""
    low, high = ENV.bounds
    g = low[0] + (np.arange(grid) + 0.5) / grid * (high[0] - low[0])
    xx, yy = np.meshgrid(g, g, indexing="ij")
    pos = np.stack([xx.ravel(), yy.ravel()], 1)
    nodes = np.asarray(scale(np.concatenate([pos, np.zeros_like(pos)], 1), ENV.bounds))
    n = len(nodes)
    tab_nodes = np.zeros((n_nodes, 4), np.float32)
    tab_nodes[:n] = nodes
    cl = np.full(n_nodes, -1, np.int32)
    cl[:n] = np.asarray(ENV.valley_index(pos))
    nv = np.zeros(n_nodes, bool)
    nv[:n] = True
    src = np.full(n_options, -1, np.int32)
    dst = src.copy()
    ov = np.zeros(n_options, bool)
    ov[0] = True
    for k, (a, b) in enumerate(skills):
        src[k + 1], dst[k + 1], ov[k + 1] = a, b, True
    p = cmac.make(jax.random.PRNGKey(0), (7, 7, 5, 5), 10, n_options)
    w = np.asarray(cmac.init_weights(p, 4, -100.0))

    def rep(x):
        return np.repeat(x[None], n_seeds, 0)

    return {
        "option_w": rep(w), "option_offsets": rep(np.asarray(p.offsets)),
        "table/nodes": rep(tab_nodes), "table/node_cluster": rep(cl), "table/node_valid": rep(nv),
        "table/option_src": rep(src), "table/option_dst": rep(dst), "table/option_valid": rep(ov),
        "n_seeds": np.asarray(n_seeds),
    }


def _state(pos, vel, task, time=0):
    return EnvState(position=jnp.asarray(pos, jnp.float32), velocity=jnp.asarray(vel, jnp.float32),
                    time=jnp.asarray(time, jnp.int32), task=jnp.asarray(task, jnp.int32))


def _task_index(i, j):
    return int(np.flatnonzero((ENV.tasks[:, 0] == i) & (ENV.tasks[:, 1] == j))[0])


# ------------------------------------------------------------------------------------------------ protocol
def test_success_keeps_the_car_and_draws_a_task_from_the_success_valley():
    params = EnvParams()
    task = _task_index(0, 1)
    centre = np.asarray(ENV.valley_centre(1))
    st = _state(centre, [0.0, 0.0], task, time=41)
    rec = PR.record_init(4)
    for k in range(20):
        _, st2, r, term, trunc, _ = ENV.step(None, st, jnp.asarray(1), params)
        assert bool(term) and not bool(trunc) and float(r) == -1.0
        new, rec2, ended = PR.continue_protocol(ENV, jax.random.PRNGKey(k), st2, term, trunc, rec)
        assert bool(ended)
        np.testing.assert_array_equal(np.asarray(new.position), np.asarray(st2.position))  # the car stays
        np.testing.assert_array_equal(np.asarray(new.velocity), np.asarray(st2.velocity))
        assert int(ENV.tasks[int(new.task), 0]) == 1  # a task starting in the success valley
        assert int(new.time) == 0
        assert int(rec2.count) == 1 and int(rec2.lengths[0]) == 42 and bool(rec2.solved[0])
        assert int(rec2.tasks[0]) == task


def test_timeout_draws_from_the_valley_the_car_is_in_even_off_its_floor():
    params = EnvParams(max_steps_in_episode=5)
    task = _task_index(0, 1)
    # Valley 2 (x low, y high), near the ridge: outside every floor.
    pos = [np.asarray(ENV.valley_centre(2))[0] + 0.7, np.asarray(ENV.valley_centre(2))[1] - 0.7]
    assert int(ENV.valley_index(jnp.asarray(pos))) == 2
    st = _state(pos, [0.0, 0.0], task)
    rec = PR.record_init(3)
    key = jax.random.PRNGKey(3)
    for step in range(5):
        _, st, _, term, trunc, _ = ENV.step(None, st, jnp.asarray(step % 4), params)
        assert not bool(term)
        st, rec, ended = PR.continue_protocol(ENV, key, st, term, trunc, rec)
        assert bool(ended) == (step == 4)
    valley_now = int(ENV.valley_index(st.position))
    assert not bool(ENV.in_floor(st.position, valley_now))
    assert int(ENV.tasks[int(st.task), 0]) == valley_now
    assert int(rec.count) == 1 and int(rec.lengths[0]) == 5 and not bool(rec.solved[0])


def test_timeout_reset_puts_the_car_at_rest_in_the_floor_of_any_task_success_still_stays():
    params = EnvParams(max_steps_in_episode=5)
    task = _task_index(0, 1)
    pos = [np.asarray(ENV.valley_centre(2))[0] + 0.7, np.asarray(ENV.valley_centre(2))[1] - 0.7]  # valley 2, off floor
    st = _state(pos, [0.01, -0.02], task, time=4)
    _, st2, _, term, trunc, _ = ENV.step(None, st, jnp.asarray(0), params)
    assert bool(trunc) and not bool(term)

    def after(k):
        new, rec, ended = PR.continue_protocol(ENV, k, st2, term, trunc, PR.record_init(2), reset_after_timeout=True,
                                              params=params)
        return new, rec.count, ended

    new, count, ended = jax.vmap(after)(jax.random.split(jax.random.PRNGKey(0), 1200))
    assert np.all(np.asarray(ended)) and np.all(np.asarray(count) == 1)
    tasks = np.asarray(new.task)
    start = ENV.tasks[tasks, 0]
    # Every task can follow, not only those of valley 2 where the car was: 12 equally likely, 100 each (sd ≈ 9.6).
    counts = np.bincount(tasks, minlength=ENV.n_tasks)
    assert np.all(np.abs(counts - 100) < 5 * 9.6), counts
    np.testing.assert_array_equal(np.asarray(new.velocity), 0.0)
    assert np.all(np.asarray(new.time) == 0)
    inside = jax.vmap(lambda p, v: ENV.in_floor(p, v, params))(new.position, jnp.asarray(start))
    assert np.all(np.asarray(inside))
    # The reset positions spread over the whole floor (uniform on centre ± half width per axis).
    rel = np.asarray(new.position) - np.asarray(jax.vmap(ENV.valley_centre)(jnp.asarray(start)))
    assert np.all(np.abs(rel) <= params.floor_half_width + 1e-5)
    assert np.abs(rel.mean(0)).max() < 0.05 and rel.std(0).min() > 0.8 * params.floor_half_width / np.sqrt(3)

    # A success with the flag: the car stays, the next task starts in the success valley.
    centre = np.asarray(ENV.valley_centre(1))
    st = _state(centre, [0.0, 0.0], task, time=4)
    _, st2, _, term, trunc, _ = ENV.step(None, st, jnp.asarray(1), params)
    assert bool(term)  # solved on the last allowed step: a success, not a timeout
    new, rec, _ = PR.continue_protocol(ENV, jax.random.PRNGKey(1), st2, term, trunc, PR.record_init(2),
                                      reset_after_timeout=True, params=params)
    np.testing.assert_array_equal(np.asarray(new.position), np.asarray(st2.position))
    assert int(ENV.tasks[int(new.task), 0]) == 1 and bool(rec.solved[0])


def test_next_task_is_uniform_among_the_tasks_of_the_current_valley():
    keys = jax.random.split(jax.random.PRNGKey(0), 6000)
    table = jnp.asarray(ENV.tasks)
    for valley in range(4):
        draws = np.asarray(jax.vmap(lambda k, v=valley: PR.draw_task(k, table, v))(keys))
        assert np.all(ENV.tasks[draws, 0] == valley)
        counts = np.bincount(draws, minlength=ENV.n_tasks)[ENV.tasks[:, 0] == valley]
        assert len(counts) == 3
        # 3 equally likely tasks: each count is Binomial(6000, 1/3), sd ≈ 36.5; allow 5 sd.
        assert np.all(np.abs(counts - 2000) < 5 * 36.5), counts


def test_task_subset_restricts_the_draw():
    allowed = jnp.zeros(ENV.n_tasks, bool).at[jnp.asarray([0, 3])].set(True)  # (0, 1) and (1, 0)
    keys = jax.random.split(jax.random.PRNGKey(1), 200)
    table = jnp.asarray(ENV.tasks)
    from_1 = np.asarray(jax.vmap(lambda k: PR.draw_task(k, table, 1, allowed))(keys))
    assert set(from_1.tolist()) == {3}
    from_2 = np.asarray(jax.vmap(lambda k: PR.draw_task(k, table, 2, allowed))(keys))  # none starts in 2
    assert set(from_2.tolist()) == {0, 3}
    with pytest.raises(ValueError, match="task_subset"):
        task_config(task_subset=(0, 12))


def test_record_keeps_the_first_episodes_and_counts_all():
    rec = PR.record_init(2)
    for length in (5, 7, 9):
        rec = PR.record_episode(rec, jnp.asarray(True), length, 1, jnp.asarray(False))
        rec = PR.record_episode(rec, jnp.asarray(False), 100, 2, jnp.asarray(True))  # no episode end: no-op
    assert int(rec.count) == 3
    np.testing.assert_array_equal(np.asarray(rec.lengths), [5, 7])


# ------------------------------------------------------------------------------------------------ skill agent
SMALL = task_config(n_episodes=3, env=EnvParams(max_steps_in_episode=300), chunk_steps=300)


def test_choices_mask_out_exploration_and_fall_back_to_primitives_only_without_skills():
    snap = handmade_snapshot(1, skills=ADJACENT[:6])  # valley 3 -> nothing? (3, 1) is slot 6; (2, 3),(3, 2) gone
    skills = S.stack_skills([S.skills_from_snapshot(snap, 0, SMALL)])
    agent = SA.SkillAgent(SMALL, int(skills.option_w.shape[1]))
    table = jax.tree.map(lambda x: x[0], skills.table)
    src = np.asarray(table.option_src)
    for cluster in range(4):
        m = np.asarray(agent.choices_available(table, jnp.asarray(cluster)))
        o = agent.n_options
        assert not m[0]  # the exploration option is removed
        np.testing.assert_array_equal(m[1:o], (src[1:] == cluster) & np.asarray(table.option_valid)[1:])
        assert np.all(m[o:] == (not m[:o].any()))
    # A cluster without skills (and the empty table's −1) offers exactly the 4 primitives.
    m = np.asarray(agent.choices_available(table, jnp.asarray(7)))
    assert not m[: agent.n_options].any() and m[agent.n_options:].all()
    # The variant with primitives everywhere: the same skills, and the 4 primitives in every cluster.
    both = SA.SkillAgent(replace(SMALL, primitives=True), agent.n_options)
    for cluster in (0, 1, 2, 3, 7):
        m2 = np.asarray(both.choices_available(table, jnp.asarray(cluster)))
        m1 = np.asarray(agent.choices_available(table, jnp.asarray(cluster)))
        np.testing.assert_array_equal(m2[: agent.n_options], m1[: agent.n_options])
        assert m2[agent.n_options:].all()


def test_cut_off_clusters_are_those_no_chain_of_skills_leads_out_of():
    from types import SimpleNamespace

    def cut(skills):
        snap = handmade_snapshot(1, skills=skills)
        table = {f: snap[f"table/{f}"][0] for f in S.TABLE_FIELDS}
        return S.cut_off_clusters(ENV, SimpleNamespace(**table)).tolist()

    assert cut(ADJACENT) == [False] * 4
    assert cut(ADJACENT[:6]) == [False] * 4  # 2 -> 0 -> 1 -> 3 and 3 -> 1 -> 0 -> 2: every valley reachable
    assert cut([(0, 1), (1, 0), (2, 3), (3, 2)]) == [True] * 4  # two islands
    assert cut([(0, 1), (1, 0), (0, 2), (2, 0), (2, 3), (1, 3)]) == [False, False, False, True]  # 3 is a sink
    # In the agent: with the flag, a cut-off cluster that has skills offers the primitives beside them.
    cfg = replace(SMALL, primitives_where_cut_off=True)
    for config, want in ((SMALL, False), (cfg, True)):
        skills = S.stack_skills([S.skills_from_snapshot(handmade_snapshot(1, skills=[(0, 1), (1, 0), (2, 3), (3, 2)]),
                                                        0, config)])
        agent = SA.SkillAgent(config, int(skills.option_w.shape[1]))
        one = jax.tree.map(lambda x: x[0], skills)
        m = np.asarray(agent.choices_available(one.table, jnp.asarray(0), one.cut_off))
        assert m[1 : agent.n_options].any()  # the skill 0 -> 1
        assert bool(m[agent.n_options :].all()) == want
        assert not np.asarray(agent.choices_available(one.table, jnp.asarray(-1), one.cut_off))[: agent.n_options].any()


def test_a_skill_chosen_in_valley_0_starts_in_valley_0():
    snap = handmade_snapshot(1)
    skills = S.stack_skills([S.skills_from_snapshot(snap, 0, SMALL)])
    one = jax.tree.map(lambda x: x[0], skills)
    agent = SA.SkillAgent(SMALL, int(skills.option_w.shape[1]))
    src = np.asarray(one.table.option_src)

    def first_choice(key, valley):
        st = agent.init(key, one)
        pos = ENV.valley_centre(valley)
        env_state = st.env_state.replace(position=pos, velocity=jnp.zeros(2))
        s = scale(ENV.get_obs(env_state), ENV.bounds)
        from imrl_jax.learn import options

        st = st.replace(env_state=env_state, s=s, cluster=options.nearest_cluster(one.table, s))
        return agent.step(st, one).choice

    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    choose = jax.jit(jax.vmap(first_choice, in_axes=(0, None)))
    for valley in range(4):
        chosen = np.asarray(choose(keys, jnp.asarray(valley)))
        assert np.all(chosen < agent.n_options)
        assert np.all(src[chosen] == valley)
        assert len(set(chosen.tolist())) == 2  # both skills leaving the valley get picked (ties are random)


def test_a_running_skill_learns_with_its_own_discount():
    """The skill's one-step target is −1 + γ_o max Q(s', ·) with γ_o = options.gamma (None: the shared γ)."""
    from imrl_jax.learn import options

    snap = handmade_snapshot(1)
    # Distinct values per tile so that max Q(s', ·) and the update are informative.
    snap["option_w"] = np.asarray(jax.random.uniform(jax.random.PRNGKey(3), snap["option_w"].shape,
                                                     minval=-20.0, maxval=-1.0))
    for g in (None, 0.5):
        cfg = replace(SMALL, options=replace(SMALL.options, gamma=g))
        one = jax.tree.map(lambda x: x[0], S.stack_skills([S.skills_from_snapshot(snap, 0, cfg)]))
        agent = SA.SkillAgent(cfg, int(one.option_w.shape[0]))
        st = agent.init(jax.random.PRNGKey(1), one)
        env_state = st.env_state.replace(position=ENV.valley_centre(0), velocity=jnp.zeros(2))
        s = scale(ENV.get_obs(env_state), ENV.bounds)
        st = st.replace(env_state=env_state, s=s, cluster=options.nearest_cluster(one.table, s))
        new = agent.step(st, one)
        o = int(new.choice)
        assert 0 < o < agent.n_options  # a skill of valley 0 runs (primitives are not offered there)
        ocm = cmac.CMACParams(one.option_offsets, cfg.options.resolutions, cfg.options.n_tilings)
        q_old = np.asarray(cmac.q_values(ocm, one.option_w, s, o))  # the snapshot's layout
        q_new = np.asarray(cmac.q_values(agent.option_cmac(one), new.option_w, s, o))  # the lane state's
        changed = np.flatnonzero(~np.isclose(q_old, q_new, rtol=0, atol=1e-4))
        assert len(changed) == 1  # only Q(s, a) of the action taken moves
        a = int(changed[0])
        obs, *_ = ENV.step(jax.random.PRNGKey(0), env_state, jnp.int32(a), cfg.protocol.env)
        s2 = scale(obs, ENV.bounds)
        assert int(options.nearest_cluster(one.table, s2)) == 0  # still running: no termination, r = −1
        gamma_o = cfg.qlearning.gamma if g is None else g
        y = -1.0 + gamma_o * float(np.max(np.asarray(cmac.q_values(ocm, one.option_w, s2, o))))
        assert q_new[a] == pytest.approx(y, rel=1e-5)
    with pytest.raises(ValueError, match="OptionConfig.gamma"):
        replace(SMALL, options=replace(SMALL.options, gamma=1.5))


def test_a_running_skill_learns_by_q_lambda_and_each_invocation_starts_a_new_trace():
    from imrl_jax.learn import options

    cfg = with_overrides(SMALL, ["options.gamma=0.999", "options.trace_lambda=0.9"])
    one = jax.tree.map(lambda x: x[0], S.stack_skills([S.skills_from_snapshot(handmade_snapshot(1), 0, cfg)]))
    agent = SA.SkillAgent(cfg, int(one.option_w.shape[0]))
    st = agent.init(jax.random.PRNGKey(1), one)
    env_state = st.env_state.replace(position=ENV.valley_centre(0), velocity=jnp.zeros(2))
    env_state = ENV.set_task(env_state, jnp.asarray(_task_index(0, 1)))  # not solved where it starts
    s = scale(ENV.get_obs(env_state), ENV.bounds)
    st = st.replace(env_state=env_state, s=s, cluster=options.nearest_cluster(one.table, s))
    step = jax.jit(agent.step)
    for _ in range(5):  # from rest a skill cannot leave its valley in 5 steps
        st = step(st, one)
    o = int(st.choice)
    assert 0 < o < agent.n_options and not bool(st.need_choice)
    np.testing.assert_allclose(np.asarray(st.trace.e[:5]), (0.9 * 0.999) ** np.arange(5), rtol=1e-5)
    assert np.all(np.asarray(st.trace.e[5:]) == 0) and np.all(np.asarray(st.trace.coding[:5]) == o)
    # The weights that moved are exactly the tiles of the 5 stored pairs (all values start equal, so every
    # correction is nonzero); a one-step learner would have moved only 10 per step.
    w0 = np.asarray(cmac.to_action_last(one.option_w))  # the lane state's layout: (O, tilings, tiles, actions)
    changed = set(zip(*np.nonzero(~np.isclose(np.asarray(st.option_w), w0)), strict=True))
    idx, act = np.asarray(st.trace.idx), np.asarray(st.trace.action)
    stored = {(o, t, int(idx[k, t]), int(act[k])) for k in range(5) for t in range(cfg.options.n_tilings)}
    assert changed == stored
    st = step(st.replace(need_choice=jnp.asarray(True)), one)  # a new invocation
    assert float(st.trace.e[0]) == 1.0 and np.all(np.asarray(st.trace.e[1:]) == 0)


def test_after_a_timeout_reset_the_skill_agent_starts_from_the_new_state_and_its_cluster():
    from imrl_jax.learn import options

    cfg = replace(SMALL, timeout_reset=True, env=EnvParams(max_steps_in_episode=4))
    one = jax.tree.map(lambda x: x[0], S.stack_skills([S.skills_from_snapshot(handmade_snapshot(1), 0, cfg)]))
    agent = SA.SkillAgent(cfg, int(one.option_w.shape[0]))
    step = jax.jit(agent.step)
    seen = 0
    for seed in range(6):
        st = agent.init(jax.random.PRNGKey(seed), one)
        for _ in range(4):  # from rest no task is solved within 4 steps: the 4th step times out
            prev, st = st, step(st, one)
        assert int(st.record.count) == 1 and not bool(st.record.solved[0])
        np.testing.assert_array_equal(np.asarray(st.env_state.velocity), 0.0)
        start = int(ENV.tasks[int(st.env_state.task), 0])
        assert bool(ENV.in_floor(st.env_state.position, start)) and int(st.env_state.time) == 0
        np.testing.assert_allclose(np.asarray(st.s), np.asarray(scale(ENV.get_obs(st.env_state), ENV.bounds)))
        assert int(st.cluster) == int(options.nearest_cluster(one.table, st.s)) == start  # clusters = valleys here
        assert bool(st.need_choice)
        seen += start != int(ENV.tasks[int(prev.env_state.task), 0])
    assert seen > 0  # some resets moved the car to another valley


@pytest.fixture(scope="module")
def two_lanes():
    return RT.run_tasks(SMALL, handmade_snapshot(2), seeds=[0, 1], progress=False)


def test_skill_agent_runs_and_follows_the_protocol(two_lanes):
    res = two_lanes
    x = res.steps_per_episode
    assert x.shape == (2, SMALL.protocol.n_episodes)
    assert np.all(np.isfinite(x)) and np.all((x >= 1) & (x <= SMALL.protocol.max_episode_steps))
    assert np.all(res.solved == (x < SMALL.protocol.max_episode_steps))
    for lane in range(2):
        for k in range(SMALL.protocol.n_episodes - 1):
            if res.solved[lane, k]:  # after a success the next task starts in the success valley
                assert ENV.tasks[res.tasks[lane, k + 1], 0] == ENV.tasks[res.tasks[lane, k], 1]


def test_vmap_gives_the_numbers_of_a_single_lane(two_lanes):
    both = two_lanes
    alone = RT.run_tasks(SMALL, handmade_snapshot(2), seeds=[1], snapshot_indices=[1], progress=False)
    np.testing.assert_array_equal(both.steps_per_episode[1], alone.steps_per_episode[0])
    np.testing.assert_array_equal(both.tasks[1], alone.tasks[0])


@pytest.mark.parametrize("over, pairs, few", [([], ADJACENT, 2), ([], ADJACENT, 1),
                                              (["protocol.timeout_reset=true", "options.trace_lambda=0.9",
                                                "protocol.timeout_terminal=true", "top_return=sum"],
                                               ADJACENT, 2),
                                              ([], [], 2)])
def test_a_chunk_of_a_batch_equals_stepping_each_lane_by_hand(over, pairs, few, monkeypatch):
    # The chunk skips the top level and the protocol on steps where no lane of the batch needs them; stepping each
    # lane alone with `step` (which never skips) from the chunk's own variates must give the same state, bit
    # for bit. Episodes of 60 steps (a skill needs longer to leave its valley from rest, so they end by timeouts)
    # make the protocol run several times within the 400 steps. With 8 search candidates of the 64 nodes the
    # chunk's search looks locally on some steps and at every node on others; `step` always at every node.
    # The chunk runs the top level for the `few` lanes that need it apart from the others where there are no more
    # and for the whole batch where there are: the steps below have both.
    monkeypatch.setattr(S, "SEARCH_CANDIDATES", 8)
    monkeypatch.setattr(S, "SEARCH_MIN_NODES", 0)
    cfg = with_overrides(task_config(n_episodes=50, env=EnvParams(max_steps_in_episode=60), chunk_steps=400), over)
    # Without skills (pairs = []) every choice is a primitive: the top level works on every step of every lane.
    skills = S.stack_skills([S.skills_from_snapshot(handmade_snapshot(3, skills=pairs), i, cfg) for i in range(3)])
    # Skill values off the fixed point of their updates (the fresh −100 is one for γ 0.99), so the skills learn.
    noise = jax.random.uniform(jax.random.PRNGKey(7), skills.option_w.shape, minval=-1.0, maxval=1.0)
    skills = skills.replace(option_w=skills.option_w + noise)
    agent = SA.SkillAgent(cfg, int(skills.option_w.shape[1]), few_lanes=few)
    assert (agent.n_options > 1) == bool(pairs) and agent.few_lanes == (few if pairs else 0)
    st0 = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in range(3)]), skills)
    # Lanes whose episodes end on different steps, so that on some steps one lane needs the top level and another not.
    st0 = st0.replace(env_state=st0.env_state.replace(time=jnp.asarray([0, 17, 41], jnp.int32)))
    batch = L.chunk_for(agent)(st0, skills)
    step = jax.jit(agent.step)
    need = np.zeros((3, cfg.protocol.chunk_steps), bool)  # lanes that choose on each step
    for lane in range(3):
        st, one = jax.tree.map(lambda x, i=lane: x[i], (st0, skills))
        key, us = V.chunk_variates(st.key, cfg.protocol.chunk_steps, agent.n_uniforms)
        st = st.replace(key=key)
        for t, u in enumerate(us):
            need[lane, t] = bool(st.need_choice)
            st = step(st, one, u)
        for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(jax.tree.map(lambda x, i=lane: x[i], batch)),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(st.record.count) >= 3  # the protocol ran
    changed = np.asarray(batch.top_w) != np.asarray(st0.top_w)
    assert changed.any()  # the top level learned
    if pairs:  # and the skills
        assert (np.asarray(batch.option_w) != np.asarray(st0.option_w)).any()
    counts = set(need.sum(0).tolist())
    if pairs:  # steps on which no lane, few lanes and every lane chose
        assert {0, 3} <= counts and counts & set(range(1, few + 1))
    else:  # without skills every lane chooses on every step
        assert counts == {3}


def test_variates_by_number_are_those_of_jax_random_bit_for_bit():
    # `uniform_at` computes variate i of jax.random.uniform's stream from the key and i alone; `Variates.cols`
    # reads the block's head or computes the rest, and either gives `chunk_variates`' numbers.
    key = jax.random.PRNGKey(11)
    ref = np.asarray(jax.random.uniform(key, (50, 21)))
    counts = np.random.default_rng(0).integers(0, 50 * 21, size=(7, 3))
    got = np.asarray(V.uniform_at(key, jnp.asarray(counts, jnp.uint32)))
    np.testing.assert_array_equal(got.view(np.uint32), ref.ravel()[counts].view(np.uint32))
    keys = jnp.stack([key, jax.random.PRNGKey(12)])
    refs = np.stack([ref, np.asarray(jax.random.uniform(keys[1], (50, 21)))])
    step = 17
    u = V.Variates(head=jnp.asarray(refs[:, step, :7]), key=keys, count=jnp.uint32(step * 21), n=21)
    for start, stop in [(0, 2), (2, 7), (0, 21), (2, 21), (7, 21), (9, 12)]:
        np.testing.assert_array_equal(np.asarray(u.cols(start, stop)), refs[:, step, start:stop])


@struct.dataclass
class _Probe:  # a lane state that records the variates each step sees
    key: jax.Array
    out: jax.Array
    t: jax.Array


def test_a_chunk_draws_the_variates_of_chunk_variates_whatever_it_draws_ahead():
    # scan_in_blocks with every variate drawn with the block, and with only the first few (the rest by number
    # where a step asks): each step sees the rows chunk_variates gives, and the keys move on alike.
    n, steps = 9, 2_000
    keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])

    def run(n_head):
        def body(st, u):
            row = u if n_head is None else u.cols(0, n)
            return st.replace(out=st.out.at[st.t].set(row), t=st.t + 1), None

        st = _Probe(key=keys, out=jnp.zeros((steps, 2, n)), t=jnp.int32(0))
        return jax.jit(lambda s: V.scan_in_blocks(body, s, steps, n, n_head))(st)

    # Without JAX's partitionable threefry the block draws every variate (and chunk_variates' stream is another).
    for partitionable in (True, False):
        with jax.threefry_partitionable(partitionable):
            want = [V.chunk_variates(k, steps, n) for k in keys]
            for n_head in (None, 3):
                st = run(n_head)
                for lane in range(2):
                    np.testing.assert_array_equal(np.asarray(st.out[:, lane]), np.asarray(want[lane][1]))
                    np.testing.assert_array_equal(np.asarray(st.key[lane]), np.asarray(want[lane][0]))


def test_the_batch_search_gives_the_full_searchs_answer_inside_and_outside_the_radius():
    """`TaskAgent.search_batch` on 3 lanes of 150 random nodes (K = 8): states near each lane's anchor (every lane
    inside its radius: the local branch), the same with one lane far off (that lane searches every node, the
    others locally) and every lane far off (the full branch) give the answer of numpy's brute force, node and
    cluster."""
    from imrl_jax.learn import options as opt

    rng = np.random.default_rng(8)
    tables, raw = [], []
    for _ in range(3):
        nodes = rng.random((150, 4)).astype(np.float32)
        valid = rng.random(150) < 0.9
        cluster = np.where(valid, rng.integers(0, 5, 150), -1)
        raw.append((nodes, valid, cluster))
        tables.append(opt.frozen_nodes(opt.SkillTable(
            nodes=jnp.asarray(nodes), node_cluster=jnp.asarray(cluster), node_valid=jnp.asarray(valid),
            option_src=jnp.full(2, -1), option_dst=jnp.full(2, -1), option_valid=jnp.array([True, False])), 8, 8))
    fn = jax.tree.map(lambda *a: jnp.stack(a), *tables)
    agent = SA.SkillAgent(task_config(), 2)
    search = jax.jit(agent.search_batch)
    inside = jax.jit(jax.vmap(lambda f, a, s: opt.near_inside(f, opt.near_row(f, a), s)))
    seen = set()
    for t in range(60):
        anchor = np.array([rng.choice(np.flatnonzero(v)) for _, v, _ in raw], np.int32)
        s = np.stack([raw[i][0][anchor[i]] for i in range(3)]) + rng.normal(0, 0.003, (3, 4)).astype(np.float32)
        if t % 4 == 1:
            s[t % 3] = rng.random(4)  # one lane far from its anchor
        if t % 4 == 3:
            s = rng.random((3, 4)).astype(np.float32)  # every lane far off
        ins = np.asarray(inside(fn, jnp.asarray(anchor), jnp.asarray(s)))
        seen.add(int((~ins).sum()))
        cl, node = search(fn, jnp.asarray(s), jnp.asarray(anchor))
        for i, (nodes, valid, cluster) in enumerate(raw):
            d2 = np.where(valid, ((nodes.astype(np.float64) - s[i]) ** 2).sum(1), np.inf)
            assert int(node[i]) == int(np.argmin(d2)) and int(cl[i]) == int(cluster[int(node[i])])
    assert {0, 1, 3} <= seen  # every lane inside (local), one outside (it alone searches every node), all outside
    # stack_skills gives candidates only where the node capacity exceeds SEARCH_MIN_NODES.
    cfg = task_config()
    parts = [S.skills_from_snapshot(handmade_snapshot(1), 0, cfg)]
    assert S.stack_skills(parts).nodes.n_near == 0
    big = S.skills_capacity(parts)._replace(nodes=S.SEARCH_MIN_NODES + 1)
    assert S.stack_skills(parts, capacity=big).nodes.n_near == S.SEARCH_CANDIDATES


@pytest.mark.parametrize("agent", ["skills", "flat"])
def test_the_numbers_do_not_depend_on_chunk_steps_nor_on_donating_the_state(agent):
    # Two chunks of 1 000 steps and one of 2 000 draw the same variates (blocks of 1 000 steps), and a chunk that
    # consumes its input gives what one that copies it gives.
    from imrl_jax.agents import flat as F

    def make(chunk_steps):
        env = EnvParams(max_steps_in_episode=300)
        if agent == "flat":
            a = F.FlatAgent(flat_config(n_episodes=50, chunk_steps=chunk_steps, env=env))
            return a, jax.vmap(a.init)(jnp.stack([jax.random.PRNGKey(s) for s in range(2)])), None
        cfg = task_config(n_episodes=50, chunk_steps=chunk_steps, env=env)
        skills = S.stack_skills([S.skills_from_snapshot(handmade_snapshot(2), i, cfg) for i in range(2)])
        a = SA.SkillAgent(cfg, int(skills.option_w.shape[1]))
        return a, jax.vmap(a.init)(jnp.stack([jax.random.PRNGKey(s) for s in range(2)]), skills), skills

    assert V.variate_block(1000) == V.variate_block(2000) == 1000 and V.variate_block(150) == 50
    short, st, consts = make(1000)
    long, st_long, _ = make(2000)
    two = L.chunk_for(short)(L.chunk_for(short)(st, consts), consts)
    given = jax.tree.map(jnp.copy, st_long)
    one = L.chunk_for(long)(given, consts, donate=True)
    for a, b in zip(jax.tree.leaves(two), jax.tree.leaves(one), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(one.record.count.sum()) >= 2  # episodes ended in between
    assert given.key.is_deleted() and not st.key.is_deleted()  # donating consumed the input, the plain call not


@pytest.mark.parametrize("agent", ["skills", "flat"])
def test_an_interrupted_run_continues_from_its_checkpoint(tmp_path, monkeypatch, agent):

    cfg = replace(SMALL, n_episodes=6, chunk_steps=150)
    fcfg = flat_config(n_episodes=6, chunk_steps=150, env=cfg.protocol.env)
    ckpt = tmp_path / "checkpoint.npz"

    def run(**kw):
        if agent == "flat":
            return RT.run_flat(fcfg, seeds=[0, 1], progress=False, **kw)
        return RT.run_tasks_batch(cfg, [(handmade_snapshot(2), [0, 1], [0, 1])], ["a"], progress=False, **kw)[0]

    whole = run()
    real, calls = L.Chunk.__call__, []

    def dying(self, st, consts, **kw):  # the 3rd chunk never returns, as if the process were killed
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(self, st, consts, **kw)

    monkeypatch.setattr(L.Chunk, "__call__", dying)
    with pytest.raises(KeyboardInterrupt):
        run(checkpoint=ckpt, checkpoint_every_s=0.0)
    assert ckpt.exists()
    after = []

    def counting(self, st, consts, **kw):
        after.append(1)
        return real(self, st, consts, **kw)

    monkeypatch.setattr(L.Chunk, "__call__", counting)
    resumed = run(checkpoint=ckpt)
    assert not ckpt.exists()  # deleted once the run is done
    assert whole.total_steps > 2 * 150 and resumed.total_steps == whole.total_steps
    assert len(after) == whole.total_steps // 150 - 2  # it went on from the 2 chunks done, not from the start
    np.testing.assert_array_equal(resumed.steps_per_episode, whole.steps_per_episode)
    np.testing.assert_array_equal(resumed.tasks, whole.tasks)
    # another run refuses the checkpoint of this one
    with pytest.raises(KeyboardInterrupt):
        monkeypatch.setattr(L.Chunk, "__call__", dying)
        calls.clear()
        run(checkpoint=ckpt, checkpoint_every_s=0.0)
    monkeypatch.setattr(L.Chunk, "__call__", real)
    with pytest.raises(ValueError, match="another run"):
        if agent == "flat":
            RT.run_flat(replace(fcfg, n_episodes=7), seeds=[0, 1], progress=False, checkpoint=ckpt)
        else:
            RT.run_tasks_batch(cfg, [(handmade_snapshot(2), [0, 1], [1, 0])], ["a"], progress=False, checkpoint=ckpt)


def test_a_new_config_field_at_its_default_keeps_older_checkpoints_valid():
    old = L.run_signature(SMALL, labels=["a"])
    assert "primitives" not in old["config"]  # as in a checkpoint written before the field existed
    assert L.run_signature(replace(SMALL, primitives=True), labels=["a"]) != old


def test_run_and_save_writes_what_the_direct_runs_give(tmp_path):
    """The worker of Figure 7's process split: a skill setting and the flat agent, saved and read back, equal the
    same runs made directly."""

    fcfg = flat_config(n_episodes=3, chunk_steps=300, env=SMALL.protocol.env)
    snap = handmade_snapshot(2)
    items = [(fcfg, None, [0, 1], "flat", tmp_path / "flat", tmp_path / "ck_flat.npz"),
             (SMALL, snap, [0, 1], "skills", tmp_path / "skills", tmp_path / "ck_skills.npz")]
    assert RT.run_and_save(items, progress=False) == [str(tmp_path / "flat"), str(tmp_path / "skills")]
    direct = {"flat": RT.run_flat(fcfg, seeds=[0, 1], progress=False),
              "skills": RT.run_tasks_batch(SMALL, [(snap, [0, 1], [0, 1])], ["skills"], progress=False)[0]}
    for name, ref in direct.items():
        got = PR.load_task_results(tmp_path / name)
        np.testing.assert_array_equal(got.steps_per_episode, ref.steps_per_episode)
        np.testing.assert_array_equal(got.tasks, ref.tasks)
        assert not (tmp_path / f"ck_{name}.npz").exists()


def test_skills_digest_tells_equal_skills_from_different_ones():
    a, b = handmade_snapshot(2), handmade_snapshot(2)
    assert S.skills_digest(a, [0, 1], SMALL) == S.skills_digest(b, [0, 1], SMALL)
    b["option_w"] = b["option_w"].copy()
    b["option_w"][1, 1, 0, 0, 0] += 1.0  # one weight of lane 1's first skill
    assert S.skills_digest(a, [0], SMALL) == S.skills_digest(b, [0], SMALL)
    assert S.skills_digest(a, [0, 1], SMALL) != S.skills_digest(b, [0, 1], SMALL)
    assert S.skills_digest(b, [0, 1], SMALL) != S.skills_digest(b, [1, 0], SMALL)  # lanes in order


def test_bad_input_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="snapshot"):
        RT.run_tasks(SMALL, tmp_path / "snapshot_10000.npz", seeds=[0], progress=False)
    snap = handmade_snapshot(1)
    wrong = replace(SMALL, options=OptionConfig(resolutions=(5, 5, 5, 5)))
    with pytest.raises(ValueError, match="mismatch"):
        RT.run_tasks(wrong, snap, seeds=[0], progress=False)
    with pytest.raises(ValueError, match="development seeds"):
        RT.run_tasks(SMALL, snap, seeds=[0, 1], progress=False)
    with pytest.raises(ValueError, match="lacks"):
        RT.run_tasks(SMALL, {"option_w": snap["option_w"]}, seeds=[0], progress=False)
    with pytest.raises(ValueError, match="n_episodes"):
        task_config(n_episodes=0)
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="few_lanes"):
            SA.SkillAgent(SMALL, 3, few_lanes=bad)


def test_from_a_development_snapshot(tmp_path):
    dev = DevelopmentConfig(
        total_steps=2_000, chunk_steps=1_000, window=500, capacity_nodes=128, capacity_options=8,
        snapshot_steps=(2_000,), graph_steps=(), ogahc=OGAHCConfig(period=1_000, min_cluster_size=5),
    )
    run_development(dev, seeds=[0, 1], out=tmp_path, progress=False)
    cfg = task_config(n_episodes=2, env=EnvParams(max_steps_in_episode=200), chunk_steps=200)
    res = RT.run_tasks(cfg, tmp_path / "snapshot_2000.npz", seeds=[0, 1], progress=False)
    assert res.steps_per_episode.shape == (2, 2)
    assert np.all((res.steps_per_episode >= 1) & (res.steps_per_episode <= 200))


# ------------------------------------------------------------------------------------------------ navigation
def _lane_table(snap):
    table, _, _ = S.skills_from_snapshot(snap, 0, task_config())
    return SkillTable(**{k: jnp.asarray(v) for k, v in table.items()})


def test_cluster_valleys_of_the_handmade_table():
    # there the clusters are the valleys
    table = _lane_table(handmade_snapshot(1))
    np.testing.assert_array_equal(S.cluster_valleys(ENV, table), [0, 1, 2, 3])
    empty = table.replace(node_valid=jnp.zeros_like(table.node_valid))
    assert S.cluster_valleys(ENV, empty).shape == (0,)
    with pytest.raises(ValueError, match="no clustered nodes"):
        B.navigation_choice(ENV, empty, jnp.zeros((0,), jnp.int32), 0, 1, jnp.zeros(12))


@pytest.mark.parametrize("skills", [ADJACENT, [(0, 1), (1, 3), (3, 2)], [(0, 1), (0, 3), (1, 0)]])
def test_navigation_choice_heads_for_the_target(skills):
    table = _lane_table(handmade_snapshot(1, skills=skills))
    voc = jnp.arange(4, dtype=jnp.int32)
    choose = jax.jit(lambda c, t, u: B.navigation_choice(ENV, table, voc, c, t, u))
    rng = np.random.default_rng(0)
    for here in range(4):
        for target in range(4):
            own = [k + 1 for k, (a, _) in enumerate(skills) if a == here]
            picks = {int(choose(here, target, jnp.asarray(rng.random(12), jnp.float32))) for _ in range(20)}
            if not own:
                assert picks == {0}  # no skill here: exploration, i.e. random actions
                continue
            dst = {k: skills[k - 1][1] for k in own}
            hops = {k: abs(dst[k] % 2 - target % 2) + abs(dst[k] // 2 - target // 2) for k in own}
            want = set(own) if here == target else {k for k in own if hops[k] == min(hops.values())}
            assert picks == want, (here, target, picks, want)  # every tied skill gets picked in 20 draws


def test_navigation_episode_follows_the_task_protocol():
    snap = handmade_snapshot(1)
    table = _lane_table(snap)
    cfg = task_config()
    p = cmac.CMACParams(jnp.asarray(snap["option_offsets"][0]), cfg.options.resolutions, cfg.options.n_tilings)
    params = EnvParams(max_steps_in_episode=1_500)
    f = jax.jit(jax.vmap(lambda t, k: B.navigation_episode(ENV, params, table, p, jnp.asarray(snap["option_w"][0]),
                                                          jnp.arange(4, dtype=jnp.int32), t, k)))
    tasks = jnp.repeat(jnp.arange(ENV.n_tasks), 3)
    steps, solved, arrived = (np.asarray(x) for x in f(tasks, jax.random.split(jax.random.PRNGKey(0), len(tasks))))
    assert np.all((steps >= 1) & (steps <= 1_500))
    np.testing.assert_array_equal(solved, steps < 1_500)
    assert np.all(arrived <= steps) and np.all(arrived[solved] >= 1)  # the car starts outside the target valley


# ------------------------------------------------------------------------------------------------ reference
def test_controller_solves_every_task_faster_than_a_random_walk():
    env = MultiValley(2)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    steps = np.asarray(jax.vmap(jax.vmap(lambda k, t: B.controller_steps(env, k, t, 0.01, 3_000),
                                         in_axes=(0, None)), in_axes=(None, 0))(keys, jnp.arange(env.n_tasks)))
    # Uniform random actions change valley about once per 2 700–2 900 steps (docs/multivalley.md).
    assert np.all(steps < 1_000), steps
    assert np.all(steps > 10)
