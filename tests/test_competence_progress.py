"""Competence-progress motivation: LP against a plain reference, exploration as novelty, reset, jit and vmap, a tiny
developmental run, bad configs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.agents.development import DevelopmentConfig, OGAHCConfig, run_development
from imrl_jax.config import config_hash, with_overrides
from imrl_jax.learn import options
from imrl_jax.motivation import base, competence_progress, novelty
from imrl_jax.motivation.competence_progress import CompetenceProgressConfig

CP = base.get("competence_progress")
NOV = base.get("novelty")


def ref_lp(history: list[int], w: int, lp_ref: float) -> float:
    """LP of one skill from its outcomes (oldest first), as docs/progress.md defines it; lp_ref before 2W."""
    if len(history) < 2 * w:
        return lp_ref
    newest, before = history[-w:], history[-2 * w:-w]
    return abs(sum(newest) / w - sum(before) / w)


def ref_reward(history, w, lp_ref, k):
    return -k * (1.0 - min(1.0, ref_lp(history, w, lp_ref) / lp_ref))


def event(ended, outcome):
    return base.Event(ended=jnp.asarray(ended), outcome=jnp.asarray(outcome, jnp.int32))


def test_progress_follows_the_scalar_reference_through_the_first_2w_and_the_ring_wrap():
    w, lp_ref, k = 3, 0.5, 10
    cfg = CompetenceProgressConfig(window=w, lp_ref=lp_ref, k=k, capacity=50)
    state = CP.init(4, 2, cfg)
    observe = jax.jit(lambda st, o, s, key, ev: CP.observe(st, o, jnp.zeros(2), s, key, cfg, event=ev))
    # Skill 1's outcomes: failures, then a rise (progress), then a plateau; skill 2 interleaved; 17 executions of
    # skill 1 run the ring of 2W = 6 round almost three times.
    seq1 = [0, 0, 0, 0, 1, 0, 1, 1, 1, 1, 1, 1, 1, 0, 1, 1, 1]
    seq2 = [1, 0, 1, 1, 0, 0, 1]
    hist = {1: [], 2: []}
    rng = np.random.default_rng(0)
    plan = []
    for i, y in enumerate(seq1):
        plan += [(1, False, options.RUNNING)] * int(rng.integers(0, 3))  # steps of the execution before its end
        plan.append((1, True, options.SUCCESS if y else options.FAILURE))
        if i < len(seq2):
            plan.append((2, True, options.SUCCESS if seq2[i] else options.FAILURE))
        if i % 4 == 0:  # endings that record nothing: an empty slot's (RUNNING at an end) and exploration's
            plan += [(1, True, options.RUNNING), (0, True, options.RUNNING)]
    seen_optimistic = seen_progress = seen_clipped = 0
    for t, (o, ended, outcome) in enumerate(plan):
        want = 0.0 if o == 0 else ref_reward(hist[o], w, lp_ref, k)
        r, state = observe(state, o, jnp.asarray([0.01 * t, 0.5]), jax.random.key(t), event(ended, outcome))
        if o != 0:
            # LP is read before this step's outcome is recorded: held fixed over the execution
            np.testing.assert_allclose(float(r), want, rtol=0, atol=1e-5, err_msg=f"step {t}")
            if len(hist[o]) < 2 * w:
                seen_optimistic += 1
            elif ref_lp(hist[o], w, lp_ref) >= lp_ref:
                seen_clipped += 1
            else:
                seen_progress += 1
        if o != 0 and ended and outcome != options.RUNNING:
            hist[o].append(int(outcome == options.SUCCESS))
        for slot in (1, 2):
            got = float(competence_progress.progress(state, slot, lp_ref))
            assert got == pytest.approx(ref_lp(hist[slot], w, lp_ref), abs=1e-6), (t, slot)
    assert seen_optimistic and seen_progress and seen_clipped  # every regime was checked
    assert state.count.tolist() == [0, len(seq1), len(seq2), 0]
    # the ring holds skill 1's last 2W outcomes at positions n % 2W
    n = len(seq1)
    ring = np.asarray(state.outcomes[1])
    assert [int(ring[(n - 1 - a) % (2 * w)]) for a in range(2 * w)] == seq1[::-1][: 2 * w]
    assert state.outcomes.dtype == jnp.int8


def test_reward_and_insert_compose_to_observe():
    cfg = CompetenceProgressConfig(window=2, capacity=20)
    st = CP.init(3, 2, cfg)
    rng = np.random.default_rng(1)
    for t in range(40):
        o = int(rng.integers(0, 3))
        ev = event(bool(rng.integers(0, 2)), int(rng.integers(0, 3)))
        s = jnp.asarray(rng.random(2), jnp.float32)
        key = jax.random.key(t)
        r1 = CP.reward(st, o, None, s, cfg, event=ev)
        st1 = CP.insert(st, o, None, s, key, cfg, event=ev)
        r2, st2 = CP.observe(st, o, None, s, key, cfg, event=ev)
        assert float(r1) == float(r2)
        for a, b in zip(jax.tree.leaves(st1), jax.tree.leaves(st2), strict=True):
            np.testing.assert_array_equal(a, b)
        st = st2
    assert int(st.count[1:].sum()) > 0 and int(st.explore.count[0]) > 0


def test_exploration_reward_and_memory_equal_novelty_slot_0():
    """The same steps through novelty (one memory per option) and competence progress (one exploration memory):
    at every exploration step the rewards are equal, and the exploration memories stay equal, eviction included."""
    ncfg = novelty.NoveltyConfig(b=0.3, k=4, capacity=25, n_candidates=5)
    ccfg = CompetenceProgressConfig(b=0.3, k=4, capacity=25, n_candidates=5, window=2)
    n_opt = 4
    mem, st = NOV.init(n_opt, 3, ncfg), CP.init(n_opt, 3, ccfg)
    nov_obs = jax.jit(lambda m, o, s, key: NOV.observe(m, o, None, s, key, ncfg, event=None))
    cp_obs = jax.jit(lambda m, o, s, key, ev: CP.observe(m, o, None, s, key, ccfg, event=ev))
    rng = np.random.default_rng(2)
    n_explore = 0
    for t in range(160):
        o = int(rng.choice(n_opt, p=[0.6, 0.2, 0.1, 0.1]))
        s = jnp.asarray(rng.random(3) * 0.5, jnp.float32)
        key = jax.random.key(t)
        before = jax.tree.map(np.asarray, st.explore)
        r_n, mem = nov_obs(mem, o, s, key)
        r_c, st = cp_obs(st, o, s, key, event(True, options.SUCCESS))
        if o == 0:
            n_explore += 1
            assert float(r_c) == float(r_n), t
        else:  # a skill step leaves the exploration memory as it was
            for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(st.explore), strict=True):
                np.testing.assert_array_equal(a, b)
    assert n_explore > ncfg.capacity  # the memory filled and evicted
    np.testing.assert_array_equal(st.explore.states[0], mem.states[0])
    np.testing.assert_array_equal(st.explore.count[0], mem.count[0])
    np.testing.assert_array_equal(st.explore.nn_d2[0], mem.nn_d2[0])
    np.testing.assert_array_equal(st.explore.nn_idx[0], mem.nn_idx[0])
    # one exploration row, not one per option
    assert st.explore.states.shape == (1, 3, 25)


def test_reset_option_empties_one_slot_only():
    cfg = CompetenceProgressConfig(window=2, capacity=10)
    st = CP.init(3, 2, cfg)
    for t in range(12):
        o = t % 3
        _, st = CP.observe(st, o, None, jnp.asarray([0.1 * t, 0.0]), jax.random.key(t), cfg,
                           event=event(True, options.SUCCESS if t % 2 else options.FAILURE))
    assert st.count.tolist() == [0, 4, 4] and int(st.explore.count[0]) == 4
    assert float(competence_progress.progress(st, 1)) != 1.0  # past 2W: measured, not optimistic
    reset = jax.jit(CP.reset_option)
    st1 = reset(st, jnp.asarray(1))  # a traced slot
    assert st1.count.tolist() == [0, 0, 4] and not np.asarray(st1.outcomes[1]).any()
    np.testing.assert_array_equal(st1.outcomes[2], st.outcomes[2])
    assert float(competence_progress.progress(st1, 1)) == 1.0  # optimistic again
    assert float(CP.reward(st1, 1, None, jnp.zeros(2), cfg)) == 0.0
    assert int(st1.explore.count[0]) == 4  # the exploration memory is kept
    st0 = reset(st, jnp.asarray(0))
    assert int(st0.explore.count[0]) == 0 and st0.count.tolist() == [0, 4, 4]
    assert float(CP.reward(st0, 0, None, jnp.asarray([0.1, 0.0]), cfg)) == 0.0  # empty memory: most novel


def test_jit_vmap_over_seeds_equals_each_seed_alone():
    cfg = CompetenceProgressConfig(window=2, capacity=16, k=3)
    n_seeds, n_steps, n_opt = 3, 60, 4
    rng = np.random.default_rng(3)
    opts = jnp.asarray(rng.integers(0, n_opt, (n_steps, n_seeds)), jnp.int32)
    ended = jnp.asarray(rng.random((n_steps, n_seeds)) < 0.5)
    outcome = jnp.asarray(rng.integers(0, 3, (n_steps, n_seeds)), jnp.int32)
    states = jnp.asarray(rng.random((n_steps, n_seeds, 2)), jnp.float32)
    keys = jax.random.split(jax.random.key(0), n_steps * n_seeds).reshape(n_steps, n_seeds)

    def step(st, o, s, key, e, out):
        return CP.observe(st, o, None, s, key, cfg, event=base.Event(e, out))

    def scan(st, xs, f):
        return jax.lax.scan(lambda c, x: f(c, *x)[::-1], st, xs)

    init = jax.vmap(lambda _: CP.init(n_opt, 2, cfg))(jnp.arange(n_seeds))
    vstep = jax.vmap(step)
    batch, r_batch = jax.jit(lambda st: scan(st, (opts, states, keys, ended, outcome), vstep))(init)
    one = jax.jit(lambda st, xs: scan(st, xs, step))
    for i in range(n_seeds):
        st_i, r_i = one(CP.init(n_opt, 2, cfg), (opts[:, i], states[:, i], keys[:, i], ended[:, i], outcome[:, i]))
        np.testing.assert_array_equal(r_batch[:, i], r_i)
        for a, b in zip(jax.tree.leaves(batch), jax.tree.leaves(st_i), strict=True):
            np.testing.assert_array_equal(a[i], b)
    assert int(batch.count.sum()) > 0


def test_memory_per_seed_is_one_exploration_memory_plus_the_windows():
    cfg = DevelopmentConfig(motivation="competence_progress")
    st = CP.init(cfg.capacity_options, 4, cfg.competence_progress)
    nov = novelty.init(1, cfg.competence_progress.capacity, 4)
    windows = cfg.capacity_options * 2 * cfg.competence_progress.window + cfg.capacity_options * 4
    assert competence_progress.memory_bytes(st) == competence_progress.memory_bytes(nov) + windows
    assert competence_progress.memory_bytes(st) < 0.05 * competence_progress.memory_bytes(
        novelty.init(cfg.capacity_options, 2500, 4))


# The tiny developmental run of tests/test_development.py (skills within a few thousand steps).
TINY = DevelopmentConfig(
    total_steps=6_000, chunk_steps=1_000, window=500, capacity_nodes=256, capacity_options=48, snapshot_steps=(),
    graph_steps=(), motivation="competence_progress", competence_progress=CompetenceProgressConfig(window=3),
    ogahc=OGAHCConfig(period=1_000, min_cluster_size=5, psi=-0.2),
)


def test_tiny_development_run_with_competence_progress():
    carries = []
    res = run_development(TINY, seeds=[1], progress=False, callback=lambda i: carries.append(i["carry"]))
    for k in ("intrinsic_reward", "explore_share", "explore_time_share", "n_choices", "n_nodes", "n_skills"):
        assert np.all(np.isfinite(res.metrics[k])), k
    r = res.metrics["intrinsic_reward"]
    assert np.all(r <= 0) and np.all(r >= -TINY.competence_progress.k * TINY.window)
    assert res.per_skill["choices"][:, :, 1:].sum() > 0, "no skill was chosen"
    sr = res.metrics["success_ratio"]
    assert np.isfinite(sr).any() and np.all((sr[np.isfinite(sr)] >= 0) & (sr[np.isfinite(sr)] <= 1))
    mem = carries[-1].memory
    assert isinstance(mem, competence_progress.ProgressState) and mem.explore.states.shape[1] == 1
    assert int(np.asarray(mem.explore.count).sum()) > 0


def test_the_agent_step_passes_each_skill_ending_to_the_windows():
    """One chunk of the agent on a fixed table of two clusters split at x = 0.5 and their two skills: the windows
    recorded exactly the successes and failures that the chunk counted, per slot, and none for exploration."""
    from imrl_jax.agents.development import DevelopmentAgent

    cfg = dataclasses.replace(TINY, capacity_options=4, capacity_nodes=256)
    agent = DevelopmentAgent(cfg)
    nodes = np.random.default_rng(0).random((200, 4))
    labels = (nodes[:, 0] > 0.5).astype(int)
    table, slots = options.build(nodes, labels, [(0, 1), (1, 0)], {}, cfg.capacity_nodes, cfg.capacity_options)
    carry = agent.init_batch([0, 1])
    carry, _, sums = agent.run_chunk(carry, options.stack([table, table]))
    ends = np.asarray(sums["successes"]).sum(1) + np.asarray(sums["failures"]).sum(1)  # (seeds, O)
    assert ends[:, 1:].sum() > 0, "no skill ended in the chunk"
    np.testing.assert_array_equal(np.asarray(carry.memory.count), ends)
    successes = np.asarray(sums["successes"]).sum(1)
    for i in range(2):
        for o in slots.values():
            n = int(ends[i, o])
            ring = np.asarray(carry.memory.outcomes[i, o])
            newest = [int(ring[(n - 1 - a) % ring.size]) for a in range(min(n, ring.size))]
            assert sum(newest) <= successes[i, o] and (n > ring.size or sum(newest) == successes[i, o])


def test_bad_config_raises_naming_class_field_value_and_rule():
    cases = [
        (dict(window=0), ValueError, r"^CompetenceProgressConfig\.window must be an integer >= 1, got 0$"),
        (dict(window=2.5), TypeError, r"^CompetenceProgressConfig\.window must be an integer >= 1, got 2\.5"),
        (dict(lp_ref=0.0), ValueError, r"^CompetenceProgressConfig\.lp_ref must be a finite number in \(0, 1\], got 0"),
        (dict(lp_ref=-1.0), ValueError, r"CompetenceProgressConfig\.lp_ref .* got -1\.0"),
        (dict(lp_ref=float("nan")), ValueError, r"CompetenceProgressConfig\.lp_ref .* got nan"),
        (dict(b=0.0), ValueError, r"^CompetenceProgressConfig\.b must be a finite number > 0"),
        (dict(k=0), ValueError, r"^CompetenceProgressConfig\.k must be an integer >= 1, got 0$"),
        (dict(capacity=5), ValueError, r"CompetenceProgressConfig\.capacity must be >= .*k = 10, got 5"),
        (dict(exact="no"), TypeError, r"CompetenceProgressConfig\.exact must be True or False"),
    ]
    for kw, exc, pattern in cases:
        with pytest.raises(exc, match=pattern):
            CompetenceProgressConfig(**kw)
    with pytest.raises(ValueError, match=r"^DevelopmentConfig\.competence_progress\.window must be an integer >= 1"):
        with_overrides(DevelopmentConfig(), ["competence_progress.window=0"])
    with pytest.raises(TypeError, match=r"DevelopmentConfig\.competence_progress must be a CompetenceProgressConfig"):
        DevelopmentConfig(competence_progress=novelty.NoveltyConfig())
    assert with_overrides(DevelopmentConfig(), ["competence_progress.window=4"]).competence_progress.window == 4


def test_default_config_keeps_its_hash_and_motivation_config_follows_the_name():
    # the hashes of the default configs from before competence progress existed (their cached runs' folders); the
    # graph weights changed default later, and at their earlier value (1, 1) the configs keep those hashes
    old = (1.0, 1.0)
    assert config_hash(DevelopmentConfig(graph_weights=old)) == "0a86e849be"
    assert config_hash(DevelopmentConfig(motivation="prediction_error", graph_weights=old)) == "6feb25ba40"
    assert config_hash(DevelopmentConfig()) != "0a86e849be"  # runs under the new default are not taken for old ones
    changed = dataclasses.replace(DevelopmentConfig(), competence_progress=CompetenceProgressConfig(window=5))
    assert config_hash(changed) != config_hash(DevelopmentConfig())  # a changed value is part of the identity
    for name in base.REGISTRY:
        cfg = DevelopmentConfig(motivation=name)
        assert isinstance(cfg.motivation_config, base.get(name).config)


def test_figures_lay_out_three_motivations_and_test_the_third_against_the_papers_two(tmp_path):
    from types import SimpleNamespace

    import matplotlib.image

    from imrl_jax.analysis import figures

    rng = np.random.default_rng(4)
    names = ["novelty", "prediction_error", "competence_progress"]
    results = {}
    for i, m in enumerate(names):
        ns, nf = rng.integers(0, 4 + 3 * i, (5, 30)), rng.integers(0, 5, (5, 30))
        n_choices = rng.integers(1, 20, (5, 30))
        results[m] = SimpleNamespace(config=SimpleNamespace(window=1000), seeds=list(range(5)), metrics={
            "n_successes": ns, "n_failures": nf, "n_choices": n_choices, "explore_share": rng.random((5, 30))})
    figures.plot_explore(results, tmp_path / "fig6.png")
    figures.plot_success(results, tmp_path / "fig5.png")
    height, width = matplotlib.image.imread(tmp_path / "fig6.png").shape[:2]
    assert width == 3 * 5 * 120 and height == int(3.6 * 120)  # three panels side by side
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3)
    figures.draw_explore(axes, results)
    assert [ax.get_title() for ax in axes] == ["Novelty", "Prediction error", "Competence progress"]
    fig2, ax2 = plt.subplots()
    figures.draw_success(ax2, results)
    assert [t.get_text() for t in ax2.get_legend().get_texts()] == ["Novelty", "Prediction error",
                                                                    "Competence progress"]
    plt.close("all")
    assert figures.paper_pairs(names) == [("prediction_error", "novelty"), ("competence_progress", "novelty"),
                                          ("competence_progress", "prediction_error")]
    assert figures.paper_pairs(["novelty", "prediction_error"]) == [("prediction_error", "novelty")]
    assert figures.paper_pairs(["competence_progress", "novelty"]) == [("competence_progress", "novelty")]
    assert "competence_progress" not in figures.PAPER_SUCCESS_AT_1E5  # no paper number: the scripts print "–"
    a = figures.second_half_per_seed(results["competence_progress"])
    b = figures.second_half_per_seed(results["novelty"])
    w = figures.welch(a, b)
    from scipy import stats

    assert w["diff"] == pytest.approx(np.nanmean(a) - np.nanmean(b))
    assert w["welch_p"] == pytest.approx(stats.ttest_ind(a, b, equal_var=False).pvalue)
