"""The 2D multi-valley domain against an independent scalar reference written from docs/multivalley.md."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.envs.multivalley import EnvState, MultiValley

# ---------------------------------------------------------------------------------------------- reference
# Plain-Python scalar version of the dynamics as docs/multivalley.md states them (float64), independent of the
# package's code.
THRUST, GRAVITY, VMAX, HALF, GOAL = 0.001, 0.004, 0.07, 2 * math.pi / 15, 0.03
DIRECTIONS = {0: (-1, 1), 1: (1, 1), 2: (-1, -1), 3: (1, -1)}  # NW, NE, SW, SE as (dvx, dvy) signs


def ref_bounds(n):
    return -math.pi / 2, -math.pi / 2 + n * 2 * math.pi / 3


def ref_axis(p, v, d, n):
    """One axis of one step: velocity from the old position, then position; inelastic walls."""
    low, high = ref_bounds(n)
    v = v + THRUST * d - GRAVITY * math.cos(3 * p)
    v = min(max(v, -VMAX), VMAX)
    p = p + v
    if p <= low:
        p = low
        v = 0.0 if v < 0 else v
    elif p >= high:
        p = high
        v = 0.0 if v > 0 else v
    return p, v


def ref_step(x, y, vx, vy, a, n=2):
    dx, dy = DIRECTIONS.get(a, (0, 0))  # an invalid action applies no thrust (documented behaviour)
    x, vx = ref_axis(x, vx, dx, n)
    y, vy = ref_axis(y, vy, dy, n)
    return x, y, vx, vy


def ref_valley(x, y, n=2):
    def axis(p):
        return sum(p > -math.pi / 6 + (k + 0.5) * 2 * math.pi / 3 for k in range(n - 1))

    return axis(x) + n * axis(y)


def ref_centre(valley, n=2):
    return (-math.pi / 6 + (valley % n) * 2 * math.pi / 3, -math.pi / 6 + (valley // n) * 2 * math.pi / 3)


def ref_in_floor(x, y, valley, n=2):
    cx, cy = ref_centre(valley, n)
    return abs(x - cx) <= HALF and abs(y - cy) <= HALF


def grazes_wall(p, v, n, eps=1e-5):
    """Whether one axis' unclipped next position lies within float32 rounding of a wall (either side)."""
    low, high = ref_bounds(n)
    v = min(max(v - GRAVITY * math.cos(3 * p), -VMAX), VMAX)  # thrust ±0.001 moves it by more than eps
    return any(abs(p + v + d * THRUST - b) < eps for b in (low, high) for d in (-1, 0, 1))


def random_states(rng, m, n=2):
    """Positions inside, at and beyond the walls; velocities up to and beyond the speed limit."""
    low, high = ref_bounds(n)
    pos = rng.uniform(low - 0.3, high + 0.3, size=(m, 2))
    vel = rng.uniform(-0.1, 0.1, size=(m, 2))
    k = m // 4
    pos[:k, 0] = np.float32(low)  # exactly at a wall, some moving outward
    pos[k : 2 * k, 1] = np.float32(high)
    vel[: k // 2, 0] = -np.abs(vel[: k // 2, 0])
    vel[k : k + k // 2, 1] = np.abs(vel[k : k + k // 2, 1])
    return pos.astype(np.float32), vel.astype(np.float32)


def make_state(pos, vel, task=-1, time=0):
    return EnvState(
        position=jnp.asarray(pos, jnp.float32),
        velocity=jnp.asarray(vel, jnp.float32),
        time=jnp.broadcast_to(jnp.asarray(time, jnp.int32), np.shape(task)),
        task=jnp.asarray(task, jnp.int32),
    )


@pytest.fixture(scope="module")
def env():
    return MultiValley(2)


# ---------------------------------------------------------------------------------------------- dynamics
@pytest.mark.parametrize("n", [1, 2, 3])
def test_physics_matches_scalar_reference(n):
    env = MultiValley(n)
    rng = np.random.default_rng(n)
    m = 2000
    pos, vel = random_states(rng, m, n)
    act = rng.integers(-2, 6, size=m).astype(np.int32)  # includes invalid actions
    p, v, valid = jax.jit(env.physics)(pos, vel, act, env.default_params)
    p, v = np.asarray(p), np.asarray(v)
    checked = 0
    for k in range(m):
        x, y, vx, vy = (float(q) for q in (*pos[k], *vel[k]))
        if grazes_wall(x, vx, n) or grazes_wall(y, vy, n):
            continue  # within float32 rounding of a wall the wall test may go either way (rare)
        want = ref_step(x, y, vx, vy, int(act[k]), n)
        np.testing.assert_allclose(p[k], want[:2], atol=2e-6, err_msg=f"position, sample {k}")
        np.testing.assert_allclose(v[k], want[2:], atol=2e-6, err_msg=f"velocity, sample {k}")
        checked += 1
    assert checked > 0.95 * m
    np.testing.assert_array_equal(np.asarray(valid), (act >= 0) & (act <= 3))


def test_walls_stop_outward_motion_and_keep_positions_in_bounds(env):
    low, high = env.bounds[0][0], env.bounds[1][0]
    pos = np.array([[low, high], [low - 1.0, high + 1.0], [low + 0.01, high - 0.01]], np.float32)
    vel = np.array([[-0.05, 0.05], [0.02, -0.02], [-0.07, 0.07]], np.float32)
    p, v, _ = env.physics(pos, vel, jnp.array([2, 1, 0]), env.default_params)
    p, v = np.asarray(p), np.asarray(v)
    assert np.all(p >= low) and np.all(p <= high)
    # Rows 0 and 2 hit the walls moving outward: stopped there. Row 1 starts beyond, moving inward: clipped.
    np.testing.assert_array_equal(p[0], [low, high])
    np.testing.assert_array_equal(v[0], [0.0, 0.0])
    np.testing.assert_array_equal(p[2], [low, high])
    np.testing.assert_array_equal(v[2], [0.0, 0.0])
    np.testing.assert_array_equal(p[1], [low, high])
    assert v[1, 0] > 0 and v[1, 1] < 0


def test_step_obs_and_state_match_reference(env):
    rng = np.random.default_rng(0)
    pos, vel = random_states(rng, 50)
    pos = np.clip(pos, env.low + 0.1, env.high - 0.1)
    for k in range(50):
        a = int(rng.integers(4))
        obs, st, *_ = env.step(jax.random.PRNGKey(k), make_state(pos[k], vel[k]), a, env.default_params)
        want = ref_step(*map(float, (*pos[k], *vel[k])), a)
        chex.assert_shape(obs, (4,))
        chex.assert_type(obs, jnp.float32)
        np.testing.assert_allclose(np.asarray(obs), want, atol=2e-6)
        np.testing.assert_array_equal(np.asarray(obs), np.concatenate([st.position, st.velocity]))
        assert int(st.time) == 1


def test_valley_centres_are_floors_of_the_height_field(env):
    for v in range(env.n_total_valleys):
        c = np.asarray(env.valley_centre(v))
        np.testing.assert_allclose(c, ref_centre(v), atol=1e-6)
        # A local minimum of h, and the gravity term vanishes there: a car at rest stays at rest.
        h0 = env.height(c[0], c[1])
        for dx, dy in [(0.05, 0), (-0.05, 0), (0, 0.05), (0, -0.05)]:
            assert env.height(c[0] + dx, c[1] + dy) > h0
        _, vel, _ = env.physics(jnp.asarray(c), jnp.zeros(2), -1, env.default_params)
        np.testing.assert_allclose(np.asarray(vel), 0.0, atol=1e-9)


# ---------------------------------------------------------------------------------------------- geometry
def test_valley_index_at_ridges(env):
    ridge = np.float32(env.ridges_1d[0])
    above = np.nextafter(ridge, np.float32(10))
    below = np.nextafter(ridge, np.float32(-10))
    c0 = np.float32(env.centres_1d[0])
    pts = np.array(
        [
            [ridge, c0],
            [above, c0],
            [below, c0],
            [c0, ridge],
            [c0, above],
            [ridge, ridge],
            [above, above],
            [env.low, env.low],
            [env.high, env.high],
        ],
        np.float32,
    )
    # A point exactly on the ridge belongs to the lower valley.
    np.testing.assert_array_equal(np.asarray(env.valley_index(pts)), [0, 1, 0, 0, 2, 0, 3, 0, 3])


@pytest.mark.parametrize("n", [1, 2, 3])
def test_valley_index_matches_reference(n):
    env = MultiValley(n)
    rng = np.random.default_rng(1)
    pts = rng.uniform(env.low, env.high, size=(3000, 2)).astype(np.float32)
    got = np.asarray(jax.jit(env.valley_index)(pts))
    want = np.array([ref_valley(float(x), float(y), n) for x, y in pts])
    np.testing.assert_array_equal(got, want)
    host = env.valley_index(pts)  # a numpy input is computed in numpy
    assert isinstance(host, np.ndarray)
    np.testing.assert_array_equal(host, want)
    assert set(np.unique(got)) <= set(range(n * n))


def test_in_floor_at_its_edges(env):
    for v in range(env.n_total_valleys):
        cx, cy = ref_centre(v)
        inside = [(cx + HALF * s * (1 - 1e-5), cy + HALF * t * (1 - 1e-5)) for s in (-1, 1) for t in (-1, 1)]
        outside = [(cx + HALF * (1 + 1e-5), cy), (cx, cy - HALF * (1 + 1e-5)), (cx - 2 * HALF, cy)]
        assert np.all(np.asarray(env.in_floor(np.array(inside, np.float32), v)))
        assert not np.any(np.asarray(env.in_floor(np.array(outside, np.float32), v)))
        # The floor is inclusive: exactly centre ± half (in float32) belongs to it.
        c32 = np.asarray(env.valley_centre(v))
        edge = np.array([c32[0] + np.float32(HALF), c32[1]], np.float32)
        if abs(edge[0] - c32[0]) <= np.float32(HALF):
            assert bool(env.in_floor(edge, v))


def test_in_floor_matches_reference(env):
    rng = np.random.default_rng(2)
    pts = rng.uniform(env.low, env.high, size=(2000, 2)).astype(np.float32)
    valleys = rng.integers(0, 4, size=2000)
    got = np.asarray(env.in_floor(pts, valleys))
    want = np.array(
        [ref_in_floor(float(x), float(y), int(v)) for (x, y), v in zip(pts, valleys, strict=True)]
    )
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < len(want)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_tasks_bounds_and_actions(n):
    env = MultiValley(n)
    total = n * n
    want = {(i, j) for i in range(total) for j in range(total) if i != j}
    assert {tuple(t) for t in env.tasks.tolist()} == want
    assert env.n_tasks == len(want) == total * (total - 1)
    low, high = env.bounds
    np.testing.assert_allclose(low, [-math.pi / 2, -math.pi / 2, -VMAX, -VMAX], rtol=1e-6)
    np.testing.assert_allclose(high, [ref_bounds(n)[1], ref_bounds(n)[1], VMAX, VMAX], rtol=1e-6)
    assert low.dtype == high.dtype == np.float32
    assert env.actions.shape == (4, 2) and env.action_names == ("NW", "NE", "SW", "SE")
    for a, (dx, dy) in DIRECTIONS.items():
        np.testing.assert_array_equal(env.actions[a], [dx, dy])


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_graph_scale_puts_adjacent_valley_centres_half_a_unit_apart(n):
    """In the graph's coordinates (scaled state ⊙ graph_scale) neighbouring valley centres are 0.5 apart on every
    layout (as on the 2 × 2 domain scaled to [0, 1]) and velocities keep their [0, 1] scaling."""
    from imrl_jax.envs.scaling import scale

    env = MultiValley(n)
    w = env.graph_scale
    assert w.shape == (4,) and w.dtype == np.float32
    low, high = env.bounds
    centres = np.array([np.asarray(env.valley_centre(v)) for v in range(n * n)])
    g = np.asarray(scale(np.concatenate([centres, np.zeros_like(centres)], 1), env.bounds)) * w
    for a in range(n * n):
        for b in range(n * n):
            if abs(a % n - b % n) + abs(a // n - b // n) == 1:
                assert abs(np.linalg.norm(g[a, :2] - g[b, :2]) - 0.5) < 1e-5
    vel = np.asarray(scale(np.array([0.0, 0.0, high[2], low[3]]), env.bounds)) * w
    np.testing.assert_allclose(vel[2:], [1.0, 0.0], atol=1e-6)
    if n == 2:
        np.testing.assert_array_equal(w, np.ones(4, np.float32))


def test_paper_has_twelve_tasks_and_paper_constants(env):
    assert env.n_tasks == 12
    p = env.default_params
    assert (p.thrust, p.gravity, p.max_speed, p.goal_speed, p.max_steps_in_episode) == (
        THRUST,
        GRAVITY,
        VMAX,
        GOAL,
        10_000,
    )
    assert p.floor_half_width == pytest.approx(HALF)


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "2"])
def test_bad_n_valleys(bad):
    with pytest.raises(ValueError, match="n_valleys"):
        MultiValley(bad)


# ---------------------------------------------------------------------------------------------- jit / vmap
def test_jit_and_vmap_equal_single_steps(env):
    rng = np.random.default_rng(3)
    m = 64
    pos, vel = random_states(rng, m)
    act = rng.integers(0, 4, size=m).astype(np.int32)
    tasks = rng.integers(-1, 12, size=m).astype(np.int32)
    states = make_state(pos, vel, tasks, rng.integers(0, 10, size=m))
    keys = jax.random.split(jax.random.PRNGKey(0), m)
    p = env.default_params
    batched = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))(keys, states, act, p)
    single_jit = jax.jit(env.step)
    for k in range(m):
        s_k = jax.tree.map(lambda x, k=k: x[k], states)
        eager = env.step(keys[k], s_k, int(act[k]), p)
        jitted = single_jit(keys[k], s_k, act[k], p)
        for ref in (eager, jitted):
            for got_leaf, ref_leaf in zip(
                jax.tree.leaves(jax.tree.map(lambda x, k=k: x[k], batched)), jax.tree.leaves(ref), strict=True
            ):
                np.testing.assert_allclose(np.asarray(got_leaf), np.asarray(ref_leaf), atol=1e-7)


def test_vmapped_reset_equals_single_resets(env):
    keys = jax.random.split(jax.random.PRNGKey(1), 24)
    tasks = jnp.arange(24) % 13 - 1
    obs, states = jax.vmap(env.reset, in_axes=(0, None, 0))(keys, env.default_params, tasks)
    for k in range(24):
        o, s = env.reset(keys[k], env.default_params, int(tasks[k]))
        np.testing.assert_allclose(np.asarray(obs[k]), np.asarray(o), atol=1e-7)
        assert int(states.task[k]) == int(s.task)


# ---------------------------------------------------------------------------------------------- task mode
def test_reset_developmental_and_task_modes(env):
    p = env.default_params
    obs, s = env.reset(jax.random.PRNGKey(0), p)
    np.testing.assert_allclose(np.asarray(obs), [-math.pi / 6, -math.pi / 6, 0, 0], atol=1e-6)
    assert int(s.task) == -1 and int(s.time) == 0
    keys = jax.random.split(jax.random.PRNGKey(2), 200)
    vreset = jax.jit(jax.vmap(env.reset, in_axes=(0, None, None)))
    for t in range(env.n_tasks):
        _, st = vreset(keys, p, jnp.int32(t))
        start = int(env.tasks[t, 0])
        assert np.all(np.asarray(env.in_floor(st.position, start)))
        assert np.all(np.asarray(env.valley_index(st.position)) == start)
        np.testing.assert_array_equal(np.asarray(st.velocity), 0.0)
        assert np.all(np.asarray(st.task) == t)
        # Spread over the floor, not a single point.
        assert np.ptp(np.asarray(st.position), axis=0).min() > HALF


def test_task_reward_and_termination_match_reference(env):
    rng = np.random.default_rng(4)
    p = env.default_params
    m = 1500
    tasks = rng.integers(0, 12, size=m)
    targets = env.tasks[tasks, 1]
    # States near the target floor with small velocities so that both outcomes occur often.
    centres = np.array([ref_centre(int(v)) for v in targets])
    pos = (centres + rng.uniform(-1.3 * HALF, 1.3 * HALF, size=(m, 2))).astype(np.float32)
    vel = rng.uniform(-0.035, 0.035, size=(m, 2)).astype(np.float32)
    act = rng.integers(0, 4, size=m).astype(np.int32)
    states = make_state(pos, vel, tasks.astype(np.int32))
    _, new, reward, term, trunc, _ = jax.vmap(env.step, in_axes=(None, 0, 0, None))(
        jax.random.PRNGKey(0), states, act, p
    )
    want = []
    for k in range(m):
        x, y, vx, vy = ref_step(*map(float, (*pos[k], *vel[k])), int(act[k]))
        speed = math.hypot(vx, vy)
        if (
            abs(speed - GOAL) < 1e-6
            or min(abs(abs(c - q) - HALF) for c, q in zip(centres[k], (x, y), strict=True)) < 1e-6
        ):
            want.append(None)  # within float32 rounding of the boundary
            continue
        want.append(ref_in_floor(x, y, int(targets[k])) and speed <= GOAL)
    mask = np.array([w is not None for w in want])
    want = np.array([bool(w) for w in want])
    np.testing.assert_array_equal(np.asarray(term)[mask], want[mask])
    assert 0.1 < want[mask].mean() < 0.9
    np.testing.assert_array_equal(np.asarray(reward), -1.0)
    assert not np.any(np.asarray(trunc))
    np.testing.assert_array_equal(np.asarray(new.time), 1)


def test_truncation_at_time_limit(env):
    p = env.default_params.replace(max_steps_in_episode=7)
    _, s = env.reset(jax.random.PRNGKey(0), p, 0)  # task (0, 1): far from solved under constant NW pushes

    def body(s, _):
        _, s, r, term, trunc, _ = env.step(jax.random.PRNGKey(0), s, 2, p)
        return s, (r, term, trunc, s.time)

    s, (r, term, trunc, time) = jax.lax.scan(body, s, None, length=10)
    trunc, time = np.asarray(trunc), np.asarray(time)
    assert not np.any(np.asarray(term))
    np.testing.assert_array_equal(trunc, time >= 7)  # no auto-reset: stays truncated
    assert trunc[6] and not trunc[5]
    np.testing.assert_array_equal(np.asarray(r), -1.0)


def test_termination_wins_over_truncation(env):
    p = env.default_params.replace(max_steps_in_episode=1)
    target = int(env.tasks[0, 1])
    s = make_state(ref_centre(target), (0.0, 0.0), task=0)
    _, _, _, term, trunc, _ = env.step(jax.random.PRNGKey(0), s, 0, p)
    assert bool(term) and not bool(trunc)


def test_developmental_mode_never_ends(env):
    p = env.default_params.replace(max_steps_in_episode=3)
    rng = np.random.default_rng(5)
    # At rest in every floor (where every task would terminate) and anywhere else, for many steps.
    pos = np.concatenate(
        [np.array([ref_centre(v) for v in range(4)]), rng.uniform(env.low, env.high, (60, 2))]
    )
    states = make_state(pos, np.zeros_like(pos), task=np.full(len(pos), -1))
    acts = jnp.asarray(rng.integers(0, 4, size=(20, len(pos))), jnp.int32)
    vstep = jax.vmap(env.step, in_axes=(None, 0, 0, None))

    def body(s, a):
        _, s, r, term, trunc, _ = vstep(jax.random.PRNGKey(0), s, a, p)
        return s, (r, term, trunc)

    _, (r, term, trunc) = jax.lax.scan(body, states, acts)
    assert not np.any(np.asarray(term)) and not np.any(np.asarray(trunc))
    np.testing.assert_array_equal(np.asarray(r), 0.0)


def test_set_task_keeps_the_car(env):
    s = make_state((0.3, -0.2), (0.01, -0.02), task=-1, time=123)
    s2 = env.set_task(s, 5)
    np.testing.assert_array_equal(np.asarray(s2.position), np.asarray(s.position))
    np.testing.assert_array_equal(np.asarray(s2.velocity), np.asarray(s.velocity))
    assert int(s2.task) == 5 and int(s2.time) == 0
    s3 = jax.jit(env.set_task)(s2, jnp.int32(-1))
    assert int(s3.task) == -1
    np.testing.assert_array_equal(np.asarray(s3.position), np.asarray(s.position))


# ---------------------------------------------------------------------------------------------- bad input
def test_invalid_action_inside_jit_applies_no_thrust(env):
    p = env.default_params
    s = make_state((0.1, 0.2), (0.01, 0.0))
    step = jax.jit(env.step)
    for bad in (-1, 4, 100):
        _, st, *_, info = step(jax.random.PRNGKey(0), s, jnp.int32(bad), p)
        assert bool(info["invalid_action"])
        want = ref_step(0.1, 0.2, 0.01, 0.0, None)
        np.testing.assert_allclose(np.asarray(st.position), want[:2], atol=2e-6)
    _, _, *_, info = step(jax.random.PRNGKey(0), s, jnp.int32(3), p)
    assert not bool(info["invalid_action"])


def test_concrete_bad_input_raises(env):
    s = make_state((0.1, 0.2), (0.0, 0.0))
    with pytest.raises(ValueError, match="action"):
        env.step(jax.random.PRNGKey(0), s, 4, env.default_params)
    with pytest.raises(ValueError, match="one action per car"):  # a vector would turn the car into a batch of cars
        env.step(jax.random.PRNGKey(0), s, jnp.array([0, 1]), env.default_params)
    for bad in (12, -2, True):
        with pytest.raises(ValueError, match="task"):
            env.reset(jax.random.PRNGKey(0), env.default_params, bad)
        with pytest.raises(ValueError, match="task"):
            env.set_task(s, bad)


def test_render_returns_rgb_uint8(env):
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    _, s = env.reset(jax.random.PRNGKey(0), env.default_params, 3)
    img2 = env.render(s)
    assert img2.shape == img.shape and np.any(img2 != img)  # the car is drawn


def test_random_actions_uniform_and_independent(env):
    a = np.asarray(jax.jit(env.random_actions, static_argnums=1)(jax.random.PRNGKey(0), (1000, 37)))
    assert a.shape == (1000, 37) and a.dtype == np.int32
    assert a.min() == 0 and a.max() == 3
    n = a.size
    freq = np.bincount(a.ravel(), minlength=4) / n
    np.testing.assert_allclose(freq, 0.25, atol=5 * np.sqrt(0.25 * 0.75 / n))
    # Neighbouring actions (drawn from the same random word) are independent: joint frequencies ≈ 1/16.
    flat = a.ravel()
    joint = np.bincount(4 * flat[:-1] + flat[1:], minlength=16) / (n - 1)
    np.testing.assert_allclose(joint, 1 / 16, atol=5 * np.sqrt(1 / 16 * 15 / 16 / n))
    assert env.random_actions(jax.random.PRNGKey(1)).shape == ()
    assert not np.array_equal(a, np.asarray(env.random_actions(jax.random.PRNGKey(1), (1000, 37))))


def test_physics_structure_of_arrays_layout_matches(env):
    rng = np.random.default_rng(6)
    pos, vel = random_states(rng, 500)
    act = rng.integers(-1, 5, size=500).astype(np.int32)
    p1, v1, ok1 = env.physics(pos, vel, act, env.default_params)
    p0, v0, ok0 = jax.jit(env.physics, static_argnames="axis")(pos.T, vel.T, act, env.default_params, axis=0)
    np.testing.assert_allclose(np.asarray(p0).T, np.asarray(p1), atol=1e-7)  # jit may fuse differently
    np.testing.assert_allclose(np.asarray(v0).T, np.asarray(v1), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(ok0), np.asarray(ok1))


def test_random_walk_matches_single_env_steps():
    from imrl_jax.envs.random_walk import random_walk
    from imrl_jax.envs.scaling import scale

    states, actions = random_walk([3, 5], 50)
    assert states.shape == (2, 51, 4) and actions.shape == (2, 50)
    env = MultiValley()
    params = env.default_params
    pos, vel = env.valley_centre(0).astype(np.float32), np.zeros(2, np.float32)
    np.testing.assert_allclose(states[1, 0], np.asarray(scale(np.concatenate([pos, vel]), env.bounds)))
    p, v = pos[None], vel[None]
    for t in range(50):  # plain per-step reference for lane 1
        p, v, _ = env.physics(p, v, actions[1, t : t + 1], params)
        np.testing.assert_allclose(states[1, t + 1], np.asarray(scale(np.concatenate([p[0], v[0]]), env.bounds)),
                                   rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="n_steps"):
        random_walk([0], 0)


def test_axis_energy_matches_reference_and_is_nearly_kept_by_gravity_alone(env):
    import math

    p, g = env.default_params, env.default_params.gravity
    pos, vel = np.array([[-math.pi / 6, math.pi / 6], [0.3, -1.2]]), np.array([[0.0, 0.0], [0.05, -0.02]])
    e = env.axis_energy(pos, vel)
    ref = [[0.5 * v * v + g / 3 * (math.sin(3 * x) + 1) for x, v in zip(px, pv, strict=True)]
           for px, pv in zip(pos, vel, strict=True)]
    np.testing.assert_allclose(e, ref, rtol=1e-12)
    assert e[0, 0] == pytest.approx(0.0, abs=1e-15) and e[0, 1] == pytest.approx(2 * g / 3)  # centre, ridge
    # Without thrust (an out-of-range action inside jit applies none) the energy drifts only by the
    # discretisation: over 200 steps of swinging from near the floor edge, within 10 % of its start (measured: 5 %).
    step = jax.jit(lambda q, v: env.physics(q, v, jnp.asarray(-1), p)[:2])
    q, v = jnp.asarray([-math.pi / 6 + 0.4, -math.pi / 6], jnp.float32), jnp.zeros(2, jnp.float32)
    e0 = float(env.axis_energy(q, v)[0])
    es = []
    for _ in range(200):
        q, v = step(q, v)
        es.append(float(env.axis_energy(q, v)[0]))
    assert e0 > 0 and np.max(np.abs(np.asarray(es) - e0)) < 0.1 * e0
