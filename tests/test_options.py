import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.learn import options as opt


def four_valley_snapshot(n=40, seed=0):
    """Nodes in the four quadrants of the (x, y) plane; cluster = quadrant."""
    rng = np.random.default_rng(seed)
    nodes = rng.random((n, 4))
    cluster = (nodes[:, 0] > 0.5).astype(int) + 2 * (nodes[:, 1] > 0.5).astype(int)
    return nodes, cluster


SKILLS = [(0, 1), (1, 0), (0, 2), (2, 3), (3, 1)]


def ref_cluster(nodes, cluster, s):
    return int(cluster[np.argmin(((nodes - s) ** 2).sum(1))])


def test_empty_table_has_only_exploration():
    t = opt.SkillTable.empty(16, 8, 4)
    s = jnp.array([0.1, 0.2, 0.3, 0.4])
    av = np.asarray(opt.available(t, s))
    assert av.tolist() == [True] + [False] * 7
    assert int(opt.nearest_cluster(t, s)) == -1
    assert bool(opt.terminates(t, 3, s, jax.random.key(0)))  # empty slot ends at once


def test_available_terminates_outcome_match_reference():
    nodes, cluster = four_valley_snapshot()
    table, slots = opt.build(nodes, cluster, SKILLS, capacity_nodes=64, capacity_options=8)
    assert sorted(slots.values()) == [1, 2, 3, 4, 5]
    rng = np.random.default_rng(1)
    for _ in range(50):
        s = rng.random(4).astype(np.float32)
        c = ref_cluster(nodes, cluster, s)
        want = np.zeros(8, bool)
        want[0] = True
        for sk, slot in slots.items():
            want[slot] = sk[0] == c
        np.testing.assert_array_equal(np.asarray(opt.available(table, jnp.asarray(s))), want)
        for (src, dst), slot in slots.items():
            ends = bool(opt.terminates(table, slot, jnp.asarray(s), jax.random.key(0)))
            assert ends == (c != src)
            code = int(opt.outcome(table, slot, jnp.asarray(s)))
            assert code == (opt.RUNNING if c == src else opt.SUCCESS if c == dst else opt.FAILURE)
        assert int(opt.outcome(table, opt.EXPLORATION, jnp.asarray(s))) == opt.RUNNING


def test_exploration_terminates_with_probability_beta():
    table = opt.SkillTable.empty(4, 2, 4)
    keys = jax.random.split(jax.random.key(0), 20000)
    ends = np.asarray(jax.vmap(lambda k: opt.terminates(table, 0, jnp.zeros(4), k, beta=0.05))(keys))
    assert abs(ends.mean() - 0.05) < 5 * np.sqrt(0.05 * 0.95 / ends.size)


def test_pseudo_reward():
    codes = jnp.array([opt.RUNNING, opt.SUCCESS, opt.FAILURE])
    np.testing.assert_array_equal(np.asarray(opt.pseudo_reward(codes)), [-1.0, -1.0, -1000.0])
    np.testing.assert_array_equal(np.asarray(opt.pseudo_reward(codes, -1.0, -100.0)), [-1.0, -1.0, -100.0])


def test_slots_persist_across_builds():
    nodes, cluster = four_valley_snapshot()
    _, slots = opt.build(nodes, cluster, SKILLS, capacity_nodes=64, capacity_options=8)
    new_skills = [(0, 1), (2, 3), (3, 2), (1, 3)]  # (1,0), (0,2), (3,1) vanished; two new ones
    table2, slots2 = opt.build(nodes, cluster, new_skills, previous_slots=slots, capacity_nodes=64,
                               capacity_options=8)
    for sk in [(0, 1), (2, 3)]:
        assert slots2[sk] == slots[sk]
    freed = sorted(set(range(1, 8)) - {slots[(0, 1)], slots[(2, 3)]})
    assert sorted([slots2[(3, 2)], slots2[(1, 3)]]) == freed[:2]
    assert opt.fresh_slots(slots, slots2) == sorted([slots2[(3, 2)], slots2[(1, 3)]])
    ov = np.asarray(table2.option_valid)
    assert ov.sum() == 1 + len(new_skills) and ov[0]
    for (a, b), slot in slots2.items():
        assert int(table2.option_src[slot]) == a and int(table2.option_dst[slot]) == b


def test_build_errors():
    nodes, cluster = four_valley_snapshot(n=10)
    with pytest.raises(ValueError, match="capacity_nodes"):
        opt.build(nodes, cluster, SKILLS, capacity_nodes=5)
    with pytest.raises(ValueError, match="capacity_options"):
        opt.build(nodes, cluster, SKILLS, capacity_options=5)
    with pytest.raises(ValueError, match="same"):
        opt.build(nodes, cluster, [(1, 1)])
    with pytest.raises(ValueError, match="twice"):
        opt.build(nodes, cluster, [(0, 1), (0, 1)])
    with pytest.raises(ValueError, match="no node"):
        opt.build(nodes, cluster, [(0, 7)])
    with pytest.raises(ValueError, match="NaN"):
        opt.build(np.full((3, 4), np.nan), [0, 1, 2], [])
    with pytest.raises(ValueError, match="node_cluster"):
        opt.build(nodes, cluster[:-1], [])


def test_vmap_over_seed_tables_agrees_with_single_calls():
    tables = []
    for seed in range(3):
        nodes, cluster = four_valley_snapshot(n=30 + seed, seed=seed)
        tables.append(opt.build(nodes, cluster, SKILLS[: 3 + seed % 3], capacity_nodes=64, capacity_options=8)[0])
    batch = opt.stack(tables)
    assert batch.nodes.shape == (3, 64, 4)
    states = jax.random.uniform(jax.random.key(0), (3, 4))
    keys = jax.random.split(jax.random.key(1), 3)
    o = jnp.array([1, 2, 3])

    def f(t, s, k, o):
        return opt.available(t, s), opt.terminates(t, o, s, k), opt.outcome(t, o, s)

    batched = jax.jit(jax.vmap(f))(batch, states, keys, o)
    for i, t in enumerate(tables):
        single = f(t, states[i], keys[i], o[i])
        for b, s in zip(batched, single, strict=True):
            np.testing.assert_array_equal(np.asarray(b[i]), np.asarray(s))


def test_skill_update_matches_a_scalar_reference_for_both_rules():
    """Intra-option learning updates every skill that may start in s with its own one-step target; the paper's
    rule updates only the executing skill (checked against a plain Python loop over the slots)."""
    from imrl_jax.learn import cmac

    nodes, cluster = four_valley_snapshot()
    table, slots = opt.build(nodes, cluster, SKILLS, capacity_nodes=64, capacity_options=8)
    cfg = opt.OptionConfig()
    params = cmac.make(jax.random.key(1), cfg.resolutions, cfg.n_tilings, n_codings=8)
    rng = np.random.default_rng(2)
    w = jnp.asarray(rng.normal(-50, 20, size=cmac.init_weights(params, 4, 0.0).shape).astype(np.float32))
    gamma, action = 0.99, 1
    for _ in range(20):
        s = rng.random(4).astype(np.float32)
        s_next = np.clip(s + rng.normal(0, 0.3, 4), 0, 1).astype(np.float32)
        c, c_next = ref_cluster(nodes, cluster, s), ref_cluster(nodes, cluster, s_next)
        executing = [slot for (src, _), slot in slots.items() if src == c] or [0]
        for intra in (True, False):
            learners = opt.skill_learners(table, jnp.int32(c), jnp.int32(executing[0]), intra)
            got = np.asarray(opt.skill_update(params, w, table, jnp.asarray(s), jnp.int32(action),
                                              jnp.asarray(s_next), jnp.int32(c_next), learners, cfg, gamma, 1.0))
            want = np.asarray(w).copy()
            for (src, dst), slot in slots.items():
                learns = src == c and (intra or slot == executing[0])
                assert bool(learners[slot]) == learns
                if not learns:
                    continue
                r = -1000.0 if c_next not in (src, dst) else -1.0
                ended = c_next != src
                q_next = np.asarray(cmac.q_values(params, w, jnp.asarray(s_next), slot)).max()
                y = r if ended else r + gamma * q_next
                want = np.asarray(cmac.update(params, jnp.asarray(want), jnp.asarray(s), action, y, 1.0, slot))
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)
            assert not bool(learners[0])


def test_frozen_search_gives_the_cluster_of_the_first_nearest_node():
    """`nearest_cluster_frozen` against a plain numpy reference (first index at the smallest distance), with
    invalid slots, exact ties between nodes of different clusters, cluster ids up to 40, NaN and an empty table."""
    rng = np.random.default_rng(3)
    n = 50
    nodes = rng.random((n, 4)).astype(np.float32)
    nodes[7] = nodes[30]  # exact tie, other clusters
    nodes[12] = nodes[3]
    cluster = rng.integers(0, 41, n)
    cluster[[7, 30, 3, 12]] = [9, 2, 17, 5]
    valid = rng.random(n) < 0.8
    valid[[3, 7, 12, 30]] = True
    table = opt.SkillTable(nodes=jnp.asarray(nodes), node_cluster=jnp.asarray(np.where(valid, cluster, -1)),
                           node_valid=jnp.asarray(valid), option_src=jnp.full(2, -1), option_dst=jnp.full(2, -1),
                           option_valid=jnp.array([True, False]))
    fn = opt.frozen_nodes(table)
    assert float(fn.k) == 64
    search = jax.jit(opt.nearest_cluster_frozen)
    queries = [rng.random(4).astype(np.float32) for _ in range(200)] + [nodes[30], nodes[3], nodes[7] + 1e-3]
    for s in queries:
        d2 = np.where(valid, ((nodes - s) ** 2).sum(1), np.inf)
        want = int(cluster[np.argmin(d2)])
        assert int(search(fn, jnp.asarray(s))) == want == int(opt.nearest_cluster(table, jnp.asarray(s)))
    assert int(search(fn, jnp.asarray(nodes[30]))) == 9  # the tie goes to the first node, index 7
    assert int(search(fn, jnp.asarray(nodes[3]))) == 17
    nan = jnp.array([np.nan, 0.5, 0.5, 0.5], jnp.float32)
    assert int(search(fn, nan)) == int(opt.nearest_cluster(table, nan))
    empty = opt.SkillTable.empty(16, 2, 4)
    assert int(search(opt.frozen_nodes(empty), jnp.zeros(4))) == -1
    with pytest.raises(ValueError, match="power of two"):
        opt.frozen_nodes(table, k=48)
    with pytest.raises(ValueError, match="2\\*\\*24"):
        opt.frozen_nodes(opt.SkillTable.empty(1 << 15, 2, 4).replace(
            node_cluster=jnp.full(1 << 15, 1000, jnp.int32)))


def _ref_node(nodes, valid, s):
    """Plain numpy: the first valid node at the smallest distance (float64)."""
    d2 = np.where(valid, ((nodes.astype(np.float64) - s) ** 2).sum(1), np.inf)
    return int(np.argmin(d2))


def test_near_rows_hold_the_k_nearest_and_a_radius_within_which_they_contain_the_nearest():
    """`near_rows` against brute force: each valid node's K nearest valid nodes (itself first), their keys and
    r² = (0.49 · distance to the (K+1)-th)²; then `nearest_near` agrees with the full search and with numpy
    wherever `near_inside` (states around the nodes, exact ties between nodes included)."""
    rng = np.random.default_rng(5)
    n, kk = 120, 8
    nodes = rng.random((n, 4)).astype(np.float32)
    nodes[40] = nodes[10]  # an exact tie between clusters
    cluster = rng.integers(0, 6, n)
    cluster[[10, 40]] = [4, 1]
    valid = rng.random(n) < 0.85
    valid[[10, 40]] = True
    table = opt.SkillTable(nodes=jnp.asarray(nodes), node_cluster=jnp.asarray(np.where(valid, cluster, -1)),
                           node_valid=jnp.asarray(valid), option_src=jnp.full(2, -1), option_dst=jnp.full(2, -1),
                           option_valid=jnp.array([True, False]))
    fn = opt.frozen_nodes(table, n_near=kk)
    assert fn.n_near == kk and fn.near.shape == (n, 5 * kk + 1)
    near = np.asarray(fn.near)
    idx = np.flatnonzero(valid)
    for a in idx:
        d = np.sqrt(((nodes[idx].astype(np.float64) - nodes[a]) ** 2).sum(1))
        order = idx[np.argsort(d, kind="stable")]
        got = near[a, 4 * kk : 5 * kk]
        assert np.array_equal(np.sort(got), np.sort(np.asarray(fn.key)[order[:kk]]))
        assert np.allclose(near[a, :4 * kk].reshape(4, kk)[:, 0], nodes[a])
        assert np.isclose(near[a, -1], (0.49 * np.sort(d)[kk]) ** 2, rtol=1e-6)
    assert np.all(near[~valid, -1] == -1)  # rows of invalid nodes: never inside

    inside_f = jax.jit(opt.near_inside)
    local = jax.jit(opt.nearest_near)
    full = jax.jit(opt.nearest_node_frozen)
    n_inside = 0
    for t in range(400):
        a = int(rng.choice(idx))
        s = (nodes[a] + rng.normal(0, 0.02 if t % 2 else 0.08, 4)).astype(np.float32)
        if t == 0:
            a, s = 40, nodes[10]  # the tie, seen from the second of the two nodes
        row = opt.near_row(fn, jnp.int32(a))
        c_full, i_full = full(fn, jnp.asarray(s))
        assert int(i_full) == _ref_node(nodes, valid, s) and int(c_full) == int(cluster[int(i_full)])
        if bool(inside_f(fn, row, jnp.asarray(s))):
            n_inside += 1
            c, i = local(fn, row, jnp.asarray(s))
            assert (int(c), int(i)) == (int(c_full), int(i_full)), t
    assert int(full(fn, jnp.asarray(nodes[10]))[1]) == 10  # the first of the tied nodes
    assert 100 < n_inside < 400  # both sides of the radius were visited
    nan = jnp.array([np.nan, 0.5, 0.5, 0.5], jnp.float32)
    assert not bool(inside_f(fn, opt.near_row(fn, jnp.int32(idx[0])), nan))


def test_near_rows_of_small_and_empty_tables():
    """Fewer valid nodes than K: every valid node is a candidate and r² = inf (the local search is exact
    everywhere); no valid node: always inside, and the local and the full search give (−1, 0)."""
    rng = np.random.default_rng(6)
    nodes = rng.random((10, 4)).astype(np.float32)
    valid = np.arange(10) < 6
    table = opt.SkillTable(nodes=jnp.asarray(nodes), node_cluster=jnp.asarray(np.where(valid, np.arange(10) % 3, -1)),
                           node_valid=jnp.asarray(valid), option_src=jnp.full(2, -1), option_dst=jnp.full(2, -1),
                           option_valid=jnp.array([True, False]))
    fn = opt.frozen_nodes(table, n_near=8)
    assert np.all(np.asarray(fn.near)[valid, -1] == np.inf)
    for _ in range(50):
        s = jnp.asarray(rng.random(4) * 3 - 1, jnp.float32)
        row = opt.near_row(fn, jnp.int32(rng.integers(0, 6)))
        assert bool(opt.near_inside(fn, row, s))
        c, i = opt.nearest_near(fn, row, s)
        assert int(i) == _ref_node(nodes, valid, np.asarray(s)) and (int(c), int(i)) == tuple(
            int(v) for v in opt.nearest_node_frozen(fn, s))
    empty = opt.frozen_nodes(opt.SkillTable.empty(16, 2, 4), n_near=8)
    row = opt.near_row(empty, jnp.int32(0))
    assert bool(opt.near_inside(empty, row, jnp.zeros(4)))
    assert tuple(int(v) for v in opt.nearest_near(empty, row, jnp.zeros(4))) == (-1, 0)
    assert tuple(int(v) for v in opt.nearest_node_frozen(empty, jnp.zeros(4))) == (-1, 0)
    with pytest.raises(ValueError, match="n_near"):
        opt.frozen_nodes(table, n_near=-1)


def test_a_graph_scale_weights_every_nearest_node_search():
    """With `SkillTable.scale` the nodes are in graph coordinates and a scaled state s is compared as s ⊙ scale:
    `nearest_cluster`, the frozen search and the local search of `near` rows all give the numpy answer of that
    weighted problem, which differs from the unweighted one on some queries."""
    rng = np.random.default_rng(11)
    n, w = 120, np.array([1.5, 1.5, 1.0, 1.0], np.float32)
    states = rng.random((n, 4)).astype(np.float32)
    nodes = states * w  # graph coordinates
    cluster = rng.integers(0, 9, n)
    valid = rng.random(n) < 0.9
    table = opt.SkillTable(nodes=jnp.asarray(nodes), node_cluster=jnp.asarray(np.where(valid, cluster, -1)),
                           node_valid=jnp.asarray(valid), option_src=jnp.full(2, -1), option_dst=jnp.full(2, -1),
                           option_valid=jnp.array([True, False]), scale=jnp.asarray(w))
    fn = opt.frozen_nodes(table, n_near=8)
    assert fn.scale is not None
    full = jax.jit(opt.nearest_node_frozen)
    local = jax.jit(lambda f, a, s: (opt.near_inside(f, opt.near_row(f, a), s),
                                     opt.nearest_near(f, opt.near_row(f, a), s)))
    differ = inside = 0
    for _ in range(300):
        s = rng.random(4).astype(np.float32)
        want = _ref_node(nodes, valid, s * w)
        differ += want != _ref_node(nodes / w, valid, s)
        assert int(opt.nearest_cluster(table, jnp.asarray(s))) == int(cluster[want])
        c, i = full(fn, jnp.asarray(s))
        assert (int(c), int(i)) == (int(cluster[want]), want)
        ok, (c2, i2) = local(fn, jnp.asarray(want), jnp.asarray(s))
        if bool(ok):
            inside += 1
            assert (int(c2), int(i2)) == (int(cluster[want]), want)
    assert differ > 0 and inside > 0
    empty = opt.SkillTable.empty(8, 2, 4, scale=w)
    assert np.allclose(np.asarray(empty.scale), w)
    built, _ = opt.build(nodes[:10], np.zeros(10, int), [], None, 16, 2, scale=w)
    assert np.allclose(np.asarray(built.scale), w) and opt.SkillTable.empty(8, 2, 4).scale is None
