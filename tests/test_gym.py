"""The gymnasium adapter: registration, check_env, types, validation, rendering, agreement with the step."""

import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import imrl_jax  # noqa: F401  (registers the ids)
from imrl_jax.envs.gym import JaxEnvAdapter, MultiValleyGym
from imrl_jax.envs.multivalley import MultiValley

ID = "imrl_jax/MultiValley-v0"


@pytest.mark.parametrize(
    "kwargs", [{}, {"task": 4}, {"n_valleys": 3, "task": 70}, {"render_mode": "rgb_array"}]
)
def test_check_env_passes(kwargs):
    env = gymnasium.make(ID, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env.unwrapped)
    env.close()


def test_make_passes_kwargs():
    env = gymnasium.make(ID, n_valleys=3, task=5)
    assert env.unwrapped.env.n_valleys == 3 and env.unwrapped.task == 5
    assert env.action_space == spaces.Discrete(4)
    low, high = MultiValley(3).bounds
    np.testing.assert_array_equal(env.observation_space.low, low)
    np.testing.assert_array_equal(env.observation_space.high, high)


def test_types_and_agreement_with_functional_step():
    genv = MultiValleyGym(task=2)
    obs, info = genv.reset(seed=7)
    assert isinstance(obs, np.ndarray) and obs.dtype == np.float32 and obs.shape == (4,) and info == {}
    env, p = MultiValley(2), MultiValley(2).default_params
    step = jax.jit(env.step)
    state = genv._state
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = int(rng.integers(4))
        obs, r, term, trunc, info = genv.step(a)
        o2, state, r2, term2, trunc2, _ = step(jax.random.PRNGKey(0), state, a, p)
        assert type(r) is float and type(term) is bool and type(trunc) is bool
        assert isinstance(info["valley"], int) and isinstance(info["invalid_action"], bool)
        np.testing.assert_allclose(obs, np.asarray(o2), atol=1e-7)
        assert (r, term, trunc) == (float(r2), bool(term2), bool(trunc2))
        assert r == -1.0
        assert genv.observation_space.contains(obs)


def test_developmental_mode_reward_zero_and_start_in_valley_0():
    genv = MultiValleyGym()
    obs, _ = genv.reset(seed=0)
    np.testing.assert_allclose(obs, [-np.pi / 6, -np.pi / 6, 0, 0], atol=1e-6)
    for a in [0, 1, 2, 3] * 5:
        _, r, term, trunc, info = genv.step(a)
        assert r == 0.0 and not term and not trunc and info["valley"] == 0


def test_seeding_is_deterministic_and_seed_dependent():
    a, b = MultiValleyGym(task=0), MultiValleyGym(task=0)
    np.testing.assert_array_equal(a.reset(seed=3)[0], b.reset(seed=3)[0])
    np.testing.assert_array_equal(a.reset()[0], b.reset()[0])  # the key stream continues identically
    assert not np.array_equal(a.reset(seed=3)[0], a.reset(seed=4)[0])


@pytest.mark.parametrize("bad", [4, -1, 1.0, np.float32(2), 1.5, [1], np.array([1]), True, "1", None])
def test_bad_actions_raise_value_error(bad):
    genv = MultiValleyGym()
    genv.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        genv.step(bad)


@pytest.mark.parametrize("good", [0, 3, np.int64(1), np.int32(2), np.array(3), np.uint8(0)])
def test_integer_like_actions_accepted(good):
    genv = MultiValleyGym()
    genv.reset(seed=0)
    obs, *_ = genv.step(good)
    assert obs.shape == (4,)


def test_bad_constructor_arguments():
    with pytest.raises(TypeError, match="unknown keyword.*n_valley"):
        gymnasium.make(ID, n_valley=2)
    with pytest.raises(TypeError, match="unknown keyword"):
        MultiValleyGym(tasks=1)
    for bad in (12, -2, 1.0, True):
        with pytest.raises(ValueError, match="task"):
            MultiValleyGym(task=bad)
    with pytest.raises(ValueError, match="n_valleys"):
        MultiValleyGym(n_valleys=0)
    with pytest.raises(ValueError, match="render_mode"):
        MultiValleyGym(render_mode="human")


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        MultiValleyGym().step(0)


def test_render_rgb_array():
    genv = gymnasium.make(ID, task=1, render_mode="rgb_array")
    genv.reset(seed=0)
    img = genv.render()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 0
    assert MultiValleyGym().render() is None  # no render_mode


def test_no_auto_reset_after_truncation():
    genv = MultiValleyGym(task=0)
    genv.params = genv.params.replace(max_steps_in_episode=3)
    genv.reset(seed=0)
    with pytest.warns(UserWarning, match="without reset"):  # stepping on after the end: allowed, and said
        flags = [genv.step(2)[3] for _ in range(5)]
    assert flags == [False, False, True, True, True]
    assert genv._state.time == 5


# A second, trivial domain: the adapter must stay generic (the octopus adapter reuses it).
@struct.dataclass
class CounterState:
    count: jax.Array


class Counter:
    def reset(self, key, params, start=0):
        s = CounterState(count=jnp.asarray(start, jnp.int32) + jax.random.randint(key, (), 0, 2))
        return s.count[None].astype(jnp.float32), s

    def step(self, key, state, action, params):
        s = CounterState(count=state.count + action)
        return (
            s.count[None].astype(jnp.float32),
            s,
            jnp.float32(action),
            s.count >= params,
            jnp.bool_(False),
            {},
        )

    def render(self, state, params):
        return np.zeros((2, 2, 3), np.uint8)


class CounterGym(JaxEnvAdapter):
    def __init__(self, render_mode=None):
        super().__init__(Counter(), 10, render_mode, reset_kwargs={"start": 5})
        self.action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(0, 100, (1,), np.float32)

    def _check_action(self, action):
        return np.int32(action)


def test_adapter_is_generic():
    genv = CounterGym(render_mode="rgb_array")
    obs, _ = genv.reset(seed=0)
    assert obs[0] in (5.0, 6.0)
    obs, r, term, trunc, info = genv.step(1)
    assert obs[0] in (6.0, 7.0) and r == 1.0 and info == {}
    assert genv.render().shape == (2, 2, 3)
