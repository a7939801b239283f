"""Tests of the octopus arm (docs/octopus.md): check values, hit tests, action mapping, an independent numpy force
reference, area conservation, finiteness, jit/vmap agreement and the gymnasium adapter."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.envs.octopus import EnvState, OctopusArm

KEY = jax.random.PRNGKey(0)

# docs/octopus.md: one step from reset, the same (dorsal, transversal, ventral) in all compartments.
CHECK = {
    (0, 0, 0): dict(
        theta=1.5707963268, u1=(1.0017144289, 0.9980570457, 3.311983e-3, -2.588136e-3),
        u12=(12.0202027884, 0.9457907897), l12=(12.0202027884, 0.0542092103),
    ),
    (1, 0, 0): dict(
        theta=1.1841103523, omega=-8.8290798692e-2, u1=(1.0742935403, 1.0010460534, 3.752769e-2, -3.083577e-3),
        u12=(11.7571775644, 0.9748122435), l12=(12.0467757459, 0.0568007624),
    ),
    (0, 1, 0): dict(
        theta=1.5707963268, u1=(1.0010707222, 0.9984458427, -2.094987e-3, 9.845521e-3),
        u12=(12.2950239797, 0.8557019048), l12=(12.2950239797, 0.1442980952),
    ),
}  # fmt: skip


ENV36 = OctopusArm(action_dim=36)  # one env and one jitted step shared by the float64 tests (compile once)
STEP = jax.jit(ENV36.step)
VSTEP = jax.jit(jax.vmap(ENV36.step, in_axes=(0, 0, 0, None)))


def run64(params, actions, state=None):
    """float64 steps of the 36-D arm from reset (or `state`); returns [(obs, reward, terminated, truncated)]."""
    with jax.enable_x64(True):
        if state is None:
            _, state = ENV36.reset(KEY, params)
        out = []
        for a in actions:
            obs, state, r, te, tr, info = STEP(KEY, state, jnp.asarray(a, jnp.float64), params)
            assert obs.dtype == jnp.float64
            out.append((np.asarray(obs), float(r), bool(te), bool(tr)))
        return out


@pytest.mark.parametrize("act", sorted(CHECK))
def test_one_step_check_values_float64(act):
    env = OctopusArm(action_dim=36)
    params = env.developmental_params()
    ((obs, reward, terminated, truncated),) = run64(params, [np.tile(np.array(act, float), 12)])
    ref = CHECK[act]
    assert obs.shape == (98,)
    np.testing.assert_allclose(obs[0], ref["theta"], rtol=0, atol=1e-8)
    if "omega" in ref:
        np.testing.assert_allclose(obs[1], ref["omega"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(obs[2:6], ref["u1"], rtol=0, atol=1e-8)  # U_1 (x, y, vx, vy)
    np.testing.assert_allclose(obs[2 + 11 * 4 : 2 + 11 * 4 + 2], ref["u12"], rtol=0, atol=1e-8)  # U_12 (x, y)
    np.testing.assert_allclose(obs[2 + 23 * 4 : 2 + 23 * 4 + 2], ref["l12"], rtol=0, atol=1e-8)  # L_12 (x, y)
    assert reward == 0.0 and not terminated and not truncated  # developmental mode


def test_hit_inside_initial_arm():
    env = OctopusArm(action_dim=36)
    ((obs, reward, terminated, truncated),) = run64(env.task_params((5.5, 0.5)), [np.zeros(36)])
    assert reward == 100.0 and terminated and not truncated


def test_hit_under_all_transversal_at_t5():
    env = OctopusArm(action_dim=36)
    act = np.tile([0.0, 1.0, 0.0], 12)
    out = run64(env.task_params((13.5, 0.5)), [act] * 5)
    assert [o[2] for o in out] == [False] * 4 + [True]
    np.testing.assert_allclose([o[1] for o in out], [-0.01] * 4 + [100.0], rtol=1e-12)


def test_three_d_mapping_by_hand():
    env = OctopusArm(action_dim=3)
    # a = (−0.5, 0.8, −0.3): contract (c = 0.5), first half bends to U, second half to L.
    u, invalid = env.muscle_activations(jnp.array([-0.5, 0.8, -0.3]))
    first = [1.0, 0.0, 0.0]  # dorsal = clip(0.5 + 0.8), transversal = 0, ventral = clip(0.5 − 0.8)
    second = [0.2, 0.0, 0.8]
    np.testing.assert_allclose(np.asarray(u), np.array([first] * 6 + [second] * 6), atol=1e-6)
    assert not bool(invalid)
    # a = (0.7, −0.2, 0.4): elongate (transversal 0.7, c = 0).
    u, _ = env.muscle_activations(jnp.array([0.7, -0.2, 0.4]))
    np.testing.assert_allclose(
        np.asarray(u), np.array([[0.0, 0.7, 0.2]] * 6 + [[0.4, 0.7, 0.0]] * 6), atol=1e-6
    )
    # out of the box: clipped to [−1, 1] first; NaN entries count as 0 and are flagged.
    u, invalid = env.muscle_activations(jnp.array([-3.0, jnp.nan, 0.5]))
    np.testing.assert_allclose(
        np.asarray(u), np.array([[1.0, 0.0, 1.0]] * 6 + [[1.0, 0.0, 0.5]] * 6), atol=1e-6
    )
    assert bool(invalid)
    with pytest.raises(ValueError, match="shape"):
        env.muscle_activations(jnp.zeros(4))


# ----------------------------------------------------------------------------------------------- numpy reference
def _ref_forces(U, L, VU, VL, act, m, rest_dor, rest_ven, rest_w, rest_area):
    """Plain scalar-loop forces of docs/octopus.md on all nodes (U, L: (N+1, 2)); act (N, 3) [d, t, v]."""
    n = U.shape[0] - 1
    FU, FL = np.zeros_like(U), np.zeros_like(L)

    def unit(d):
        r = math.hypot(d[0], d[1])
        return d / r if r > 0 else np.zeros(2), r

    for F, P in ((FU, U), (FL, L)):  # gravity, cancelled strictly below y = 5
        for j in range(n + 1):
            F[j, 1] -= 0.01 * m[j]
            if P[j, 1] < 5.0:
                F[j, 1] += 0.01 * m[j]

    def muscle(Fa, ia, Pa, Va, Fb, ib, Pb, Vb, u, rest, K_scale):
        e, length = unit(Pb[ib] - Pa[ia])
        lam = length / rest
        t = (0.1 * K_scale * u + 0.05 * K_scale) * (lam - 0.4) if lam > 0.4 else 0.0
        t += -0.3 * K_scale * np.dot(Va[ia] - Vb[ib], e)
        Fa[ia] += t * e
        Fb[ib] -= t * e

    for k in range(1, n + 1):
        w = rest_w[k - 1]
        muscle(FU, k - 1, U, VU, FU, k, U, VU, act[k - 1, 0], rest_dor[k - 1], 0.5 * w * w / rest_dor[k - 1])
        muscle(FL, k, L, VL, FL, k - 1, L, VL, act[k - 1, 2], rest_ven[k - 1], 0.5 * w * w / rest_ven[k - 1])
        muscle(FU, k, U, VU, FL, k, L, VL, act[k - 1, 1], w, w)
        corners = [(FU, U, k - 1), (FU, U, k), (FL, L, k), (FL, L, k - 1)]
        p = [c[1][c[2]] for c in corners]
        r90 = lambda v: np.array([-v[1], v[0]])  # noqa: E731
        r270 = lambda v: np.array([v[1], -v[0]])  # noqa: E731
        area = 0.5 * np.dot(r90(p[2] - p[0]), p[1] - p[3])
        dp = 10.0 * (abs(area) - abs(rest_area[k - 1]))
        sigma = np.sign(area) * np.sign(dp) * math.sqrt(abs(dp))
        for i, (F, _, j) in enumerate(corners):
            F[j] += sigma * (r270(p[i] - p[i - 1]) + r270(p[(i + 1) % 4] - p[i]))
    for F, P, V in ((FU, U, VU), (FL, L, VL)):  # water drag, free nodes
        for k in range(1, n + 1):
            t_hat, _ = unit(P[k] - P[k - 1])
            vt = np.dot(V[k], t_hat)
            vperp = V[k] - vt * t_hat
            F[k] += -0.2 * abs(vt) * vt * t_hat - 1.0 * np.linalg.norm(vperp) * vperp
    nodes = np.concatenate([U, L])
    rep = np.zeros_like(nodes)
    for i in range(len(nodes)):  # repulsion, every ordered pair
        for j in range(len(nodes)):
            if i != j:
                e, r = unit(nodes[i] - nodes[j])
                if 0 < r < 0.7:
                    rep[i] += 0.04 / r**2.3 * e
    FU += rep[: n + 1]
    FL += rep[n + 1 :]
    return FU, FL, rep


def test_derivative_matches_numpy_reference():
    """One force evaluation at a deformed state with repulsion and a node above the surface (float64)."""
    with jax.enable_x64(True):
        env = OctopusArm(action_dim=36)
        params = env.default_params
        rng = np.random.default_rng(3)
        n = 12
        U = np.stack([np.arange(n + 1.0), np.ones(n + 1)], -1) + rng.normal(0, 0.08, (n + 1, 2))
        L = np.stack([np.arange(n + 1.0), np.zeros(n + 1)], -1) + rng.normal(0, 0.08, (n + 1, 2))
        U[4] = U[3] + [0.45, 0.1]  # near pair U_3–U_4 (repulsion)
        L[7] = U[7] + [0.1, -0.5]  # near pair U_7–L_7
        U[12] += [0.0, 4.8]  # above the surface (gravity acts)
        theta, omega = 1.4, 0.3
        c, r0 = np.array([0.0, 0.5]), 0.5
        U[0] = c + r0 * np.array([math.cos(theta), math.sin(theta)])
        L[0] = 2 * c - U[0]
        VU = rng.normal(0, 0.3, (n + 1, 2))
        VL = rng.normal(0, 0.3, (n + 1, 2))
        VU[0] = omega * np.array([-(U[0] - c)[1], (U[0] - c)[0]])
        VL[0] = -VU[0]
        act = rng.uniform(0, 1, (n, 3))
        state = EnvState(
            theta=jnp.float64(theta), omega=jnp.float64(omega),
            pos=jnp.asarray(np.stack([U[1:], L[1:]])), vel=jnp.asarray(np.stack([VU[1:], VL[1:]])),
            time=jnp.int32(0),
        )  # fmt: skip
        from imrl_jax.envs.octopus import _phys

        dy = np.asarray(jax.jit(env.derivative)(env.pack(state), jnp.asarray(act.T), _phys(params)))
        m = np.asarray(params.masses)
        FU, FL, rep = _ref_forces(
            U, L, VU, VL, act, m, env.rest_dorsal, env.rest_ventral, env.rest_width, env.rest_area
        )
        tau = np.array([-(U[0] - c)[1], (U[0] - c)[0]]) / r0
        alpha = math.atan2(np.dot(FU[0] - FL[0], tau), r0) / m[0]
        ref = np.concatenate(
            [[omega, alpha], VU[1:, 0], VU[1:, 1], FU[1:, 0] / m[1:], FU[1:, 1] / m[1:],
             VL[1:, 0], VL[1:, 1], FL[1:, 0] / m[1:], FL[1:, 1] / m[1:]]
        )  # fmt: skip
        assert np.abs(rep).max() > 0.1  # the repulsion is active in this state
        np.testing.assert_allclose(dy, ref, rtol=1e-10, atol=1e-10)


# ----------------------------------------------------------------------------------------------- float32 batches
@pytest.fixture(scope="module")
def batch_rollout():
    """16 arms × 12 steps in float32 (one vmapped compile): arms 0–7 under random 3-D actions (through the
    paper's mapping), arms 8–15 under random extreme 0/1 muscle vectors redrawn every step."""
    env3 = OctopusArm(action_dim=3)
    params = ENV36.developmental_params()
    b, t = 16, 12
    keys = jax.random.split(KEY, b)
    _, state = jax.vmap(ENV36.reset, in_axes=(0, None))(keys, params)
    a3 = jax.random.uniform(jax.random.PRNGKey(1), (t, b // 2, 3), minval=-1.0, maxval=1.0)
    mapped = jax.vmap(jax.vmap(lambda a: env3.muscle_activations(a)[0].reshape(-1)))(a3)
    extreme = jax.random.bernoulli(jax.random.PRNGKey(2), 0.5, (t, b // 2, 36)).astype(jnp.float32)
    actions = jnp.concatenate([mapped, extreme], axis=1)
    vstep = jax.vmap(ENV36.step, in_axes=(0, 0, 0, None))

    def body(s, a):
        obs, s, r, te, tr, info = vstep(keys, s, a, params)
        return s, (obs, s, r, te, tr)

    final, traj = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state, actions)
    return ENV36, params, keys, state, actions, traj


def test_float32_batch_finite_and_dtype(batch_rollout):
    env, params, keys, state, actions, (obs, states, reward, term, trunc) = batch_rollout
    chex.assert_shape(obs, (12, 16, 98))
    chex.assert_type(obs, jnp.float32)
    assert bool(jnp.all(jnp.isfinite(obs)))
    assert bool(jnp.all(reward == 0.0)) and not bool(jnp.any(term)) and not bool(jnp.any(trunc))


def test_area_stays_near_rest(batch_rollout):
    env, params, keys, state, actions, (obs, states, *_) = batch_rollout
    nodes = np.asarray(jax.vmap(jax.vmap(env.all_nodes))(states), np.float64)  # (T, B, 2, 13, 2)
    up, lo = nodes[:, :, 0], nodes[:, :, 1]
    d, dt, tv, v = up[..., :-1, :], up[..., 1:, :], lo[..., 1:, :], lo[..., :-1, :]
    a, b = tv - d, dt - v
    area = 0.5 * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])
    ratio = np.abs(area) / np.abs(env.rest_area)
    assert np.all(np.abs(ratio - 1.0) < 0.05), float(np.abs(ratio - 1.0).max())
    assert np.all(area > 0)  # no compartment turned inside out


def test_vmap_and_jit_equal_single_steps(batch_rollout):
    """float32: the vmapped (batch-last) and the single-arm programs round differently, and the √|ΔP| of the
    area law turns a float32 rounding of the area (~1e−7) into ~1e−3 of force near rest (docs/octopus.md), hence
    the loose tolerance on velocities; float64 agrees tightly."""
    env, params, keys, state, actions, (obs, *_) = batch_rollout
    for i in (0, 9, 15):
        s_i = jax.tree.map(lambda x, i=i: x[i], state)
        o_single = STEP(keys[i], s_i, actions[0, i], params)[0]
        o_single, o_batch = np.asarray(o_single), np.asarray(obs[0, i])
        pos = np.r_[0, np.arange(2, 98).reshape(-1, 4)[:, :2].ravel()]  # θ and node positions
        np.testing.assert_allclose(o_single[pos], o_batch[pos], rtol=0, atol=1e-4)
        np.testing.assert_allclose(o_single, o_batch, rtol=0, atol=3e-3)  # velocities: √ of float32 rounding
    with jax.enable_x64(True):
        b = 4
        keys = jax.random.split(KEY, b)
        _, s = jax.vmap(ENV36.reset, in_axes=(0, None))(keys, params)
        acts = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (2, b, 36)))
        singles = []
        for i in range(b):
            s_i = jax.tree.map(lambda x, i=i: x[i], s)
            obs_i = []
            for a in acts[:, i]:
                o_i, s_i, *_ = STEP(keys[i], s_i, a, params)
                obs_i.append(np.asarray(o_i))
            singles.append(obs_i)
        for t, a in enumerate(acts):
            o, s, *_ = VSTEP(keys, s, a, params)
            # one step: rounding-level agreement; two steps: the √ law has amplified it (still ≪ the dynamics)
            tol = 1e-9 if t == 0 else 1e-5
            np.testing.assert_allclose(np.asarray(o), np.stack([x[t] for x in singles]), rtol=0, atol=tol)


def test_params_closed_over_in_a_vmapped_step_work():
    # the parameters as a constant of a scan under nested vmaps, not an argument: the integrator once called
    # .astype on them, which fails on the scalar literal JAX passes there
    env = OctopusArm()
    params = env.task_params("B")
    _, st = env.reset(KEY, params)
    acts = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (2, 3, 3)), jnp.float32)

    def rollout(a, p):  # two steps of a held action, inside a scan as in an episode
        return jax.lax.scan(lambda s, _: (env.step(KEY, s, a, p)[1], None), st, None, length=2)[0].pos

    closed = jax.jit(jax.vmap(jax.vmap(lambda a: rollout(a, params))))(acts)  # nested: seeds x arms
    passed = jax.jit(jax.vmap(rollout, in_axes=(0, None)))(acts.reshape(6, 3), params).reshape(closed.shape)
    # two compiled programs round float32 differently; velocities amplify it (see the vmap test below)
    np.testing.assert_allclose(np.asarray(closed), np.asarray(passed), rtol=0, atol=3e-3)
    assert np.all(np.isfinite(np.asarray(closed)))


def test_developmental_and_time_limit():
    env = ENV36
    with jax.enable_x64(True):
        _, state = env.reset(KEY, env.default_params)
        late = state.replace(time=jnp.int32(999))
    # developmental: a target inside the arm is ignored, no truncation at the limit
    ((_, r, te, tr),) = run64(env.developmental_params(env.task_params((5.5, 0.5))), [np.zeros(36)], late)
    assert r == 0.0 and not te and not tr
    # task mode: truncated after 1 000 steps when not reached
    ((_, r, te, tr),) = run64(env.task_params((30.0, 30.0)), [np.zeros(36)], late)
    assert not te and tr and r == pytest.approx(-0.01)
    with pytest.raises(ValueError, match="target"):
        env.task_params("D")
    with pytest.raises(ValueError, match="action_dim"):
        OctopusArm(action_dim=5)


# ----------------------------------------------------------------------------------------------- gymnasium
@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is")  # (−inf, inf) by design
def test_gym_check_env_and_errors():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    from imrl_jax.envs.gym import register_envs

    register_envs()
    env = gymnasium.make("imrl_jax/OctopusArm-v0", target="A", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (98,) and obs.dtype == np.float32
    assert env.action_space.shape == (3,) and np.all(env.action_space.low == -1.0)
    obs, r, te, tr, info = env.step(np.array([0.2, -0.3, 0.5], np.float32))
    assert r == pytest.approx(-0.01) and not te and not tr
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.0, np.nan, 0.0], np.float32))
    with pytest.raises(TypeError, match="unknown keyword"):
        gymnasium.make("imrl_jax/OctopusArm-v0", speed=3)
    full = gymnasium.make("imrl_jax/OctopusArm-v0", action_dim=36).unwrapped
    assert full.action_space.shape == (36,) and np.all(full.action_space.low == 0.0)
    full.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        full.step(np.zeros(3, np.float32))


def test_step_takes_one_arm():
    """A batch of arms goes through vmap: passed whole, `pack` would flatten it into one wrong integrator vector."""
    env = OctopusArm()
    _, st = env.reset(KEY, env.default_params)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), st)
    with pytest.raises(AssertionError):
        env.step(KEY, batch, jnp.zeros(3, jnp.float32), env.default_params)
