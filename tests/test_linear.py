"""Linear forms of the octopus learners against plain numpy."""

import jax
import jax.numpy as jnp
import numpy as np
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
