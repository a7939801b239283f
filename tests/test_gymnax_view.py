"""The gymnax views of both domains against the native step and gymnax 1.1's contract (check_env-style)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.envs import gymnax_view as gv
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.octopus import OctopusArm
from imrl_jax.envs.scaling import scale


def test_multivalley_reset_step_shapes_and_spaces():
    env = gv.MultiValleyGymnax()
    p = env.default_params
    obs, st = env.reset(jax.random.PRNGKey(0), p)
    assert obs.shape == (16,) and obs.dtype == jnp.float32
    assert env.observation_space(p).shape == (16,) and bool(env.observation_space(p).contains(obs))
    assert 0 <= int(st.task) < 12 and float(obs[4 + int(st.task)]) == 1.0 and float(obs[4:].sum()) == 1.0
    space = env.action_space(p)
    assert space.n == 4 and env.num_actions == 4
    a = space.sample(jax.random.PRNGKey(1))
    assert a.shape == () and bool(space.contains(a)) and not bool(space.contains(4))
    obs2, st2, r, term, trunc, info = env.step(jax.random.PRNGKey(2), st, a, p)
    assert obs2.shape == (16,) and r.dtype == jnp.float32 and float(r) == -1.0
    assert term.shape == () and trunc.shape == () and int(st2.time) == 1
    assert {"terminated", "truncated", "final_observation", "valley"} <= set(info)
    # raw and fixed-task views
    raw = gv.MultiValleyGymnax(task=3, scaled=False)
    o, s = raw.reset(jax.random.PRNGKey(0), p)
    assert o.shape == (4,) and int(s.task) == 3
    np.testing.assert_array_equal(raw.observation_space(p).low, MultiValley().bounds[0])


def test_multivalley_step_equals_native_step():
    env, native = gv.MultiValleyGymnax(), MultiValley()
    p = env.default_params
    _, st = env.reset(jax.random.PRNGKey(3), p)
    actions = native.random_actions(jax.random.PRNGKey(4), (50,))
    native_step = jax.jit(native.step)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)  # noqa: E731 (XLA fusion rounding)
    for t, a in enumerate(actions):
        ro, ref, rr, rt, rtr, _ = native_step(None, st, a, p)  # from the same state: one step each
        obs, st, r, term, trunc, _ = env.step(jax.random.PRNGKey(t), st, a, p)
        assert not bool(term | trunc) and not bool(rt | rtr)
        jax.tree.map(close, st, ref)
        close(obs[:4], scale(ro, native.bounds))
        assert float(r) == float(rr) and int(st.task) == int(ref.task) and int(st.time) == t + 1


def test_multivalley_auto_reset_on_truncation_and_success():
    env = gv.MultiValleyGymnax(task=0)
    p = env.default_params.replace(max_steps_in_episode=3)
    _, st = env.reset(jax.random.PRNGKey(0), p)
    for t in range(3):
        key = jax.random.PRNGKey(10 + t)
        obs, st_new, r, term, trunc, info = env.step(key, st, jnp.int32(0), p)
        if t < 2:
            assert not bool(trunc) and int(st_new.time) == t + 1
        st_prev, st = st, st_new
    assert bool(trunc) and not bool(term) and bool(info["truncated"])
    # the contract: the reset half of the step's key gives the new episode; final_observation is the old one
    o_re, s_re = env.reset_env(jax.random.split(key)[1], p)
    jax.tree.map(np.testing.assert_array_equal, st, s_re)
    np.testing.assert_array_equal(obs, o_re)
    _, s_old, *_ = MultiValley().step(None, st_prev, jnp.int32(0), p)
    np.testing.assert_allclose(info["final_observation"], env.get_obs(s_old), rtol=0, atol=1e-6)
    # a success: the car at rest in valley 1's floor (task 0 = 0 -> 1) ends the episode at once
    at_goal = st.replace(position=MultiValley().valley_centre(1), velocity=jnp.zeros(2))
    assert bool(env.is_terminal(at_goal, p))
    obs, st2, r, term, trunc, info = env.step(jax.random.PRNGKey(5), at_goal, jnp.int32(0), p)
    assert bool(term) and int(st2.time) == 0 and float(r) == -1.0
    assert np.asarray(MultiValley().valley_index(st2.position)) == 0  # reset into the start floor


def test_multivalley_developmental_view_never_ends():
    env = gv.MultiValleyGymnax(task=-1)
    p = env.default_params.replace(max_steps_in_episode=2)
    _, st = env.reset(jax.random.PRNGKey(0), p)

    def body(s, k):
        _, s, r, te, tr, _ = env.step(k, s, jnp.int32(1), p)
        return s, (r, te | tr)

    st, (r, done) = jax.lax.scan(body, st, jax.random.split(jax.random.PRNGKey(1), 10))
    assert not bool(done.any()) and float(jnp.abs(r).sum()) == 0.0 and int(st.time) == 10


def test_vmapped_scanned_random_rollout():
    """What a PureJaxRL loop does: vmapped reset/step inside a jitted scan, actions from the space."""
    env = gv.MultiValleyGymnax()
    p = env.default_params.replace(max_steps_in_episode=20)
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    obs, st = jax.vmap(env.reset, in_axes=(0, None))(keys, p)

    @jax.jit
    def roll(st, key):
        def body(st, k):
            ka, ks = jax.random.split(k)
            a = jax.vmap(env.action_space(p).sample)(jax.random.split(ka, 8))
            obs, st, r, te, tr, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(jax.random.split(ks, 8), st, a, p)
            return st, (obs, te | tr)
        return jax.lax.scan(body, st, jax.random.split(key, 45))

    st, (obs, done) = roll(st, jax.random.PRNGKey(1))
    assert obs.shape == (45, 8, 16) and done.shape == (45, 8)
    assert int(done.sum()) >= 2 * 8 and int(st.time.max()) < 20  # every lane truncated at least twice


def test_octopus_view_reset_step_hit_and_truncation():
    arm = OctopusArm()
    # a target inside the resting arm's 6th compartment: the first step is a hit
    env = gv.OctopusGymnax(target=(5.5, 0.5))
    p = env.default_params
    obs, st = env.reset(jax.random.PRNGKey(0), p)
    assert obs.shape == (98,) and env.observation_space(p).shape == (98,)
    space = env.action_space(p)
    assert space.shape == (3,) and bool(space.contains(space.sample(jax.random.PRNGKey(1))))
    a = jnp.zeros(3)
    obs2, st2, r, term, trunc, info = env.step(jax.random.PRNGKey(2), st, a, p)
    assert bool(term) and float(r) == pytest.approx(100.0) and int(st2.time) == 0
    _, ref, *_ = arm.step(None, st, a, p)
    np.testing.assert_allclose(info["final_observation"], scale(arm.get_obs(ref), arm.bounds), rtol=1e-6)
    # far target, one-step episodes: truncated and reset; the developmental view never ends
    far = gv.OctopusGymnax(target="C", scaled=False)
    q = far.default_params.replace(max_steps_in_episode=1)
    _, s = far.reset(jax.random.PRNGKey(0), q)
    o, s, r, term, trunc, _ = far.step(jax.random.PRNGKey(3), s, a, q)
    assert bool(trunc) and not bool(term) and float(r) == pytest.approx(-0.01) and int(s.time) == 0
    np.testing.assert_allclose(o, arm.reset(None, q)[0])
    dev = gv.OctopusGymnax()
    _, s = dev.reset(jax.random.PRNGKey(0), dev.default_params)
    assert not bool(dev.is_truncated(s.replace(time=jnp.int32(10**6)), dev.default_params))


def test_bad_arguments_name_the_problem():
    with pytest.raises(TypeError, match="task must be None"):
        gv.MultiValleyGymnax(task=1.5)
    with pytest.raises(ValueError, match="task"):
        gv.MultiValleyGymnax(task=12)
    with pytest.raises(TypeError, match="scaled must be True or False"):
        gv.MultiValleyGymnax(scaled="yes")
    with pytest.raises(ValueError, match="no tasks"):
        gv.MultiValleyGymnax(n_valleys=1)
    with pytest.raises(ValueError, match="unknown target name"):
        gv.OctopusGymnax(target="Z")
    env = gv.MultiValleyGymnax()
    _, st = env.reset(jax.random.PRNGKey(0), env.default_params)
    with pytest.raises(TypeError, match="action must be an integer"):
        env.step(jax.random.PRNGKey(0), st, jnp.float32(1.0), env.default_params)


def test_contract_copy_matches_gymnax_when_installed():
    """Where gymnax is installed the views subclass it; its `step` and the copy's give the same outputs."""
    gymnax = pytest.importorskip("gymnax")
    from gymnax.wrappers.purerl import LogWrapper

    assert gv.HAVE_GYMNAX and issubclass(gv.MultiValleyGymnax, gymnax.environments.environment.Environment)
    env = gv.MultiValleyGymnax(task=0)
    p = env.default_params.replace(max_steps_in_episode=2)
    _, st = env.reset(jax.random.PRNGKey(0), p)
    for t in range(3):
        key = jax.random.PRNGKey(t)
        ours = jax.jit(lambda k, s: gv.ContractEnvironment.step.__wrapped__(env, k, s, jnp.int32(1), p))(key, st)
        theirs = env.step(key, st, jnp.int32(1), p)
        jax.tree.map(np.testing.assert_array_equal, ours, theirs)
        st = theirs[1]
    log = LogWrapper(env)
    _, ls = log.reset(jax.random.PRNGKey(0), p)
    _, ls, *_ = log.step(jax.random.PRNGKey(1), ls, jnp.int32(1), p)
    assert int(ls.episode_lengths) == 1
