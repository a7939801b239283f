"""Linear forms of the octopus learners against plain numpy."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from imrl_jax.learn import es, linear


def test_policy_is_tanh_of_a_linear_map_with_bias():
    rng = np.random.default_rng(0)
    d, a = 98, 3  # the octopus: 98-D state, 3 action dimensions
    theta = rng.normal(0, 0.1, linear.n_policy_params(d, a)).astype(np.float32)
    s = rng.random(d).astype(np.float32)
    w = theta.reshape(a, d + 1)
    want = np.tanh(w[:, :d] @ s + w[:, d])
    np.testing.assert_allclose(np.asarray(jax.jit(linear.policy)(jnp.asarray(theta), jnp.asarray(s))), want,
                               rtol=1e-5, atol=1e-6)
    assert linear.n_policy_params(d, a) == 297
    with pytest.raises(ValueError, match="multiple of state_dim"):
        linear.policy(jnp.zeros(11), jnp.zeros(4))
    with pytest.raises(AssertionError):  # a batch of parameter vectors would silently act as extra action rows
        linear.policy(jnp.zeros((2, 10)), jnp.zeros(4))


def _q_update_closed_form(w, state, option, target, lr):
    """The step as written before optax: w_o += lr · (y − Q(s, o)) · (s, 1)."""
    x = jnp.concatenate([state, jnp.ones((1,), state.dtype)])
    err = target - w[option] @ x
    return w.at[option].add(lr * err * x)


def test_q_update_is_sgd_on_the_td_loss_and_matches_the_closed_form():
    rng = np.random.default_rng(3)
    step = jax.jit(linear.q_update)
    reference = jax.jit(_q_update_closed_form)

    @jax.jit
    def sgd_step(w, s, o, y, lr):
        opt = optax.sgd(lr)
        return linear.q_step(opt, opt.init(w), w, s, o, y)[0]

    for _ in range(50):
        w = jnp.asarray(rng.normal(size=(4, 6)), jnp.float32)
        s = jnp.asarray(rng.random(5), jnp.float32)
        o, y, lr = int(rng.integers(4)), jnp.float32(rng.normal()), jnp.float32(rng.random())
        new = step(w, s, o, y, lr)
        chex.assert_shape(new, (4, 6))
        chex.assert_type(new, jnp.float32)
        # equal to float32 rounding: optax rounds (y − Q)·x before the product with lr (docstring of q_update)
        chex.assert_trees_all_close(new, reference(w, s, o, y, lr), rtol=1e-6, atol=1e-6)
        rows = np.arange(4) != o
        np.testing.assert_array_equal(np.asarray(new)[rows], np.asarray(w)[rows])  # other rows exactly unchanged
        # q_update is optax.sgd through q_step, bit for bit
        chex.assert_trees_all_equal(new, sgd_step(w, s, o, y, lr))
    with pytest.raises(AssertionError):  # a batch of states would broadcast into a (B, n_options) answer
        linear.q_values(w, jnp.zeros((3, 5)))


def test_q_values_and_update_match_numpy():
    rng = np.random.default_rng(1)
    w = np.asarray(linear.init_q(4, 5, init_value=-2.0))
    assert np.allclose(np.asarray(linear.q_values(jnp.asarray(w), jnp.asarray(rng.random(5), jnp.float32))), -2.0)
    w = rng.normal(size=(4, 6)).astype(np.float32)
    for _ in range(20):
        s, o, y = rng.random(5).astype(np.float32), int(rng.integers(4)), float(rng.normal())
        q = w[:, :5] @ s + w[:, 5]
        np.testing.assert_allclose(np.asarray(linear.q_values(jnp.asarray(w), jnp.asarray(s))), q, rtol=1e-5)
        new = np.asarray(linear.q_update(jnp.asarray(w), jnp.asarray(s), o, y, 0.1))
        x = np.append(s, 1.0)
        want = w.copy()
        want[o] += 0.1 * (y - q[o]) * x
        np.testing.assert_allclose(new, want, rtol=1e-5, atol=1e-6)
        w = new
    # a step of lr = 1/|(s, 1)|² lands exactly on the target
    s = rng.random(5).astype(np.float32)
    lr = 1.0 / (1.0 + float(s @ s))
    w2 = linear.q_update(jnp.asarray(w), jnp.asarray(s), 2, 3.0, lr)
    assert float(linear.q_values(w2, jnp.asarray(s))[2]) == pytest.approx(3.0, rel=1e-5)


def test_es_evolves_a_linear_policy_toward_a_target_action():
    # a tiny stand-in for an octopus skill: reach a = (0.5, −0.5) from three fixed states
    states = jnp.asarray(np.random.default_rng(2).random((3, 4)), jnp.float32)
    goal = jnp.array([0.5, -0.5])
    params = es.ESParams(sigma_init=0.3)

    def fitness(theta):
        a = jax.vmap(lambda s: linear.policy(theta, s))(states)
        return -jnp.sum((a - goal) ** 2)

    def gen(state, k):
        x, state = es.ask(k, state, params)
        return es.tell(x, jax.vmap(fitness)(x), state, params), None

    st = es.init(jax.random.PRNGKey(0), jnp.zeros(linear.n_policy_params(4, 2)), params)
    st, _ = jax.jit(lambda st: jax.lax.scan(gen, st, jax.random.split(jax.random.PRNGKey(1), 80)))(st)
    assert float(st.fitness[0]) > -1e-3 and float(fitness(jnp.zeros(10))) < -0.4


def test_normalised_q_step_moves_q_by_lr_times_the_error_and_stays_stable():
    rng = np.random.default_rng(0)
    d, n_o = 98, 3
    w = linear.init_q(n_o, d)
    s = jnp.asarray(rng.random(d), jnp.float32)
    y = 5.0
    q0 = float(linear.q_values(w, s)[1])
    w1 = linear.q_update_normalized(w, s, 1, y, 0.1)
    assert float(linear.q_values(w1, s)[1]) - q0 == pytest.approx(0.1 * (y - q0), rel=1e-5)
    np.testing.assert_array_equal(np.asarray(w1)[[0, 2]], np.asarray(w)[[0, 2]])  # other rows untouched
    x = np.append(np.asarray(s, np.float64), 1.0)
    want = np.asarray(w, np.float64)[1] + 0.1 * (y - q0) * x / (x @ x)
    np.testing.assert_allclose(np.asarray(w1[1]), want, rtol=1e-5, atol=1e-7)
    # TD-like fitting on random [0, 1] states: plain LMS at lr 0.1 diverges (lr·|x|² ≈ 3 > 2), NLMS does not
    states = jnp.asarray(rng.random((300, d)), jnp.float32)
    wp, wn = w, w
    for t in range(300):
        wp = linear.q_update(wp, states[t], 0, 1.0, 0.1)
        wn = linear.q_update_normalized(wn, states[t], 0, 1.0, 0.1)
    assert not np.all(np.isfinite(np.asarray(wp))) or float(jnp.abs(wp).max()) > 1e6
    assert float(jnp.abs(linear.q_values(wn, states[0])[0] - 1.0)) < 0.5
