"""The octopus arm domain (paper §4.2.1; the simulator as specified in docs/octopus.md).

A 2-D hydrostatic arm of N compartments (default 12) in water: a chain of node pairs (upper U_j, lower L_j),
j = 0..N, held together by dorsal, ventral and transversal muscles, a constant-area (pressure) law per compartment,
water drag and short-range node repulsion. The base pair (U_0, L_0) only rotates about its fixed midpoint. One
environment step holds the activations for 25 classic-RK4 sub-steps of h = 0.2 (100 force evaluations).

Pure, jittable and vmappable: `reset(key, params)` and `step(key, state, action, params)`, no auto-reset. Units are
the simulator's dimensionless ones (rest compartments are unit squares). Observations are the raw 98-vector
`[θ, ω, U_1..U_N as (x, y, vx, vy), L_1..L_N as (x, y, vx, vy)]` (docs/octopus.md); the agent scales it to [0, 1]
with `env.bounds`.

Precision: arrays follow JAX's default float type, float32 normally and float64 under `jax_enable_x64`.

Modes (decision, see docs/octopus.md): `params.has_target = True` is the reaching task (−0.01 per step, +100 and
terminal when the target lies inside a compartment, truncated after 1 000 steps); `has_target = False` is the
developmental period: reward 0, never terminated nor truncated. `OctopusArm.task_params(target)` and
`OctopusArm.developmental_params()` build either.
"""

from __future__ import annotations

import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from imrl_jax.config import check_bool, check_int, check_range

# Node masses m_0..m_12 of the original's default 12-compartment arm (docs/octopus.md; not monotone, kept as is).
MASSES_12 = (
    1.0, 0.9900990099, 0.9803921569, 0.9708737864, 0.9615384615, 0.9523809524, 0.8433962264,
    0.8345794393, 0.8259259259, 0.8174311927, 0.7090909091, 0.7009009009, 0.7928571429,
)  # fmt: skip

# Targets A, B, C of the paper's Figure 8, chosen by the procedure of docs/octopus.md with this simulator
# (experiments/octopus_targets.py; how, in docs/octopus.md). A: a constant 3-D action reaches it within 20 steps;
# B: a constant action within 100 steps; C: no constant action within 100 steps, but a sequence does.
TARGETS = {
    "A": (15.0, 0.5),  # a = (1, 0, 0) held reaches it at step 10
    "B": (4.0, -1.5),  # first reached at step 21 (a = (-1, 1, 0.75)); 187 of 729 constants within 100
    "C": (11.5, 3.0),  # no constant of 729 + 343 within 100; 11 of 512 random sequences, best in 25
}


def _default_target():
    return np.asarray(TARGETS["A"], dtype=np.float64)


def _default_masses():
    return np.asarray(MASSES_12, dtype=np.float64)


@struct.dataclass
class EnvState:
    theta: jax.Array  # () base angle (rad), never wrapped; π/2 at rest
    omega: jax.Array  # () base angular velocity (rad per time unit)
    pos: jax.Array  # (2, N, 2) free nodes [upper U_1..U_N, lower L_1..L_N] × (x, y)
    vel: jax.Array  # (2, N, 2) their velocities
    time: jax.Array  # () int32, environment steps since reset


@struct.dataclass
class EnvParams:
    """Every constant of the simulator (docs/octopus.md) with the original's default."""

    masses: jax.Array = struct.field(default_factory=_default_masses)  # (N+1,) m_j of U_j and L_j
    gravity: float = 0.01  # (0, −0.01 m) on every node ...
    surface_level: float = 5.0  # ... cancelled by (0, +0.01 m) strictly below y = 5
    buoyancy: float = 0.08  # in the original's settings but unused by it (docs/octopus.md); unused here too
    c_act: float = 0.1  # muscle constants: active,
    c_pas: float = 0.05  # passive,
    c_damp: float = -0.3  # damping
    slack: float = 0.4  # a muscle pulls only beyond λ = L/ℓ0 > 0.4
    pressure: float = 10.0  # ΔP = 10 (|A| − |A0|)
    drag_tangential: float = 0.2  # water drag along the arm axis,
    drag_normal: float = 1.0  # and across it
    repulsion_strength: float = 0.04  # 0.04 / r^2.3 between any two nodes closer than 0.7
    repulsion_exponent: float = 2.3
    repulsion_range: float = 0.7
    h: float = 0.2  # RK4 step (do not change: 0.4 is wrong, 0.5 blows up)
    n_substeps: int = struct.field(pytree_node=False, default=25)  # RK4 steps per environment step
    target: jax.Array = struct.field(default_factory=_default_target)  # (2,) target point (task mode)
    has_target: bool = True  # False = developmental period (reward 0, never ends)
    step_reward: float = -0.01  # paper §4.2.3
    target_reward: float = 100.0  # paper §4.2.3
    max_steps_in_episode: int = 1000  # paper §4.2.3

    def __post_init__(self):
        # Concrete values only (numbers, numpy or jax arrays): inside jit and vmap the fields are tracers or
        # placeholders and pass unchecked, so the traced step is the same program (config.check_range).
        name = "EnvParams"
        check_range(name, "masses", self.masses, lo=0.0, lo_open=True, leaf=True)
        for f in ("surface_level", "buoyancy", "c_damp", "repulsion_exponent", "step_reward", "target_reward"):
            check_range(name, f, getattr(self, f), leaf=True)
        for f in ("gravity", "c_act", "c_pas", "slack", "pressure", "drag_tangential", "drag_normal",
                  "repulsion_strength", "repulsion_range"):
            check_range(name, f, getattr(self, f), lo=0.0, leaf=True)
        check_range(name, "h", self.h, lo=0.0, lo_open=True, leaf=True)
        check_int(name, "n_substeps", self.n_substeps, lo=1)
        check_range(name, "target", self.target, leaf=True)
        check_bool(name, "has_target", self.has_target, leaf=True)
        check_int(name, "max_steps_in_episode", self.max_steps_in_episode, lo=1, leaf=True)


def _float():
    return jax.dtypes.canonicalize_dtype(jnp.float64)


CHUNK = 256  # arms per block when a vmapped batch is integrated in blocks (see `OctopusArm._integrator`)

_PHYS_FIELDS = (
    "masses", "gravity", "surface_level", "c_act", "c_pas", "c_damp", "slack", "pressure", "drag_tangential",
    "drag_normal", "repulsion_strength", "repulsion_exponent", "repulsion_range", "h",
)  # fmt: skip


def _phys(params: EnvParams) -> dict:
    """The constants the integrator reads, as arrays (custom_vmap takes array leaves only)."""
    return {k: jnp.asarray(getattr(params, k)) for k in _PHYS_FIELDS}


def _unit2(dx, dy):
    """Unit vector and length of (dx, dy); a zero vector gives zero (the original's guard)."""
    length = jnp.sqrt(dx * dx + dy * dy)
    ok = length > 0
    inv = jnp.where(ok, 1.0 / jnp.where(ok, length, 1.0), 0.0)
    return dx * inv, dy * inv, length


def _repulsion(x, y, phys):
    """Repulsion on M nodes (x, y each (M, ...)): 0.04 / r^2.3 · ê(p_j→p_i) from every node j closer than 0.7.

    A masked dense M × M block. Pairs closer than 0.7 are rare (about 1e−6 of all pairs in random rollouts: the
    area law keeps nodes apart), so the transcendental part is skipped by a `lax.cond` when no pair of the whole
    block is near (under an outer plain vmap the cond becomes a select: same numbers, full cost).
    r^−2.3 ê = d (r²)^−(2.3+1)/2, computed as exp(log): XLA's pow is several times slower on CPU.
    """
    m = x.shape[0]
    not_self = jnp.asarray(1.0 - np.eye(m), x.dtype).reshape((m, m) + (1,) * (x.ndim - 1))
    range2 = phys["repulsion_range"] ** 2

    def pairs(x, y):
        dx, dy = x[:, None] - x[None], y[:, None] - y[None]  # from p_j to p_i
        r2 = dx * dx + dy * dy
        return dx, dy, r2, (r2 < range2) & (r2 > 0)

    def forces(x, y):
        dx, dy, r2, near = pairs(x, y)
        safe = jnp.where(near, r2, 1.0)
        expo = -0.5 * (phys["repulsion_exponent"] + 1.0)
        c = jnp.where(near, phys["repulsion_strength"] * jnp.exp(expo * jnp.log(safe)), 0.0)
        return jnp.sum(c * dx, axis=1), jnp.sum(c * dy, axis=1)

    def none(x, y):
        return jnp.zeros_like(x), jnp.zeros_like(y)

    dx, dy = x[:, None] - x[None], y[:, None] - y[None]
    any_near = jnp.any(dx * dx + dy * dy + 2.0 * range2 * (1.0 - not_self) < range2)
    return jax.lax.cond(any_near, forces, none, x, y)


class OctopusArm:
    """The octopus arm with `n_compartments` compartments and an `action_dim`-D action.

    `action_dim = 3` is the paper's interface (a1, a2, a3) ∈ [−1, 1]³ (elongate/contract, bend the first half,
    bend the second half) with the mapping of docs/octopus.md; `action_dim = 3 N` is the full muscle vector,
    per compartment from the base [dorsal, transversal, ventral] ∈ [0, 1]. Actions are clamped to their box.
    A NaN action cannot raise inside `jit`: its NaN entries are replaced by 0 and `info["invalid_action"]` is
    set; the gymnasium adapter raises a `ValueError` instead.
    """

    def __init__(self, n_compartments: int = 12, action_dim: int = 3):
        if not isinstance(n_compartments, int | np.integer) or n_compartments < 2:
            raise ValueError(f"n_compartments must be an integer >= 2, got {n_compartments!r}")
        n = int(n_compartments)
        if action_dim not in (3, 3 * n):
            raise ValueError(
                f"action_dim must be 3 (paper interface) or {3 * n} (3 muscles × {n}), got {action_dim!r}"
            )
        self.n_compartments = n
        self.action_dim = int(action_dim)
        self.obs_dim = 2 + 8 * n
        self.n_first_half = n // 2  # compartments 0..n//2−1 follow a2, the rest a3 (docs/octopus.md)
        # Rest geometry: a straight strip U_j = (j, 1), L_j = (j, 0) (docs/octopus.md).
        j = np.arange(n + 1, dtype=np.float64)
        self.rest_upper = np.stack([j, np.ones_like(j)], axis=-1)  # (N+1, 2)
        self.rest_lower = np.stack([j, np.zeros_like(j)], axis=-1)
        self.base_centre = 0.5 * (self.rest_upper[0] + self.rest_lower[0])  # c = (0, 0.5)
        self.base_radius = 0.5 * float(np.linalg.norm(self.rest_upper[0] - self.rest_lower[0]))  # r0 = 0.5
        self.theta0 = math.pi / 2.0
        self.rest_dorsal = np.linalg.norm(np.diff(self.rest_upper, axis=0), axis=-1)  # (N,)
        self.rest_ventral = np.linalg.norm(np.diff(self.rest_lower, axis=0), axis=-1)
        self.rest_width = np.linalg.norm(self.rest_upper[1:] - self.rest_lower[1:], axis=-1)  # w_k
        self.rest_area = self._area_np(self.rest_upper, self.rest_lower)  # (N,) signed, +1 per unit square
        self._integrators: dict[int, Any] = {}
        if self.action_dim == 3:
            self.action_low, self.action_high = -np.ones(3, np.float32), np.ones(3, np.float32)
        else:
            self.action_low = np.zeros(self.action_dim, np.float32)
            self.action_high = np.ones(self.action_dim, np.float32)

    @staticmethod
    def _area_np(upper, lower):
        d, dt, tv, v = upper[:-1], upper[1:], lower[1:], lower[:-1]
        a, b = tv - d, dt - v
        return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])

    # ----------------------------------------------------------------------------------------------- params
    @property
    def default_params(self) -> EnvParams:
        """The original's defaults; for N ≠ 12 (not in the original) every node gets mass 1 (decision)."""
        if self.n_compartments == 12:
            return EnvParams()
        return EnvParams(masses=np.ones(self.n_compartments + 1, np.float64))

    def task_params(self, target, params: EnvParams | None = None) -> EnvParams:
        """Reaching task for `target`: a name in `TARGETS` ("A", "B", "C") or an (x, y) point."""
        if isinstance(target, str):
            if target not in TARGETS:
                raise ValueError(
                    f"unknown target name {target!r}; expected one of {sorted(TARGETS)} or (x, y)"
                )
            target = TARGETS[target]
        t = np.asarray(target, dtype=np.float64)
        if t.shape != (2,) or not np.all(np.isfinite(t)):
            raise ValueError(f"target must be a finite (x, y) point, got {target!r}")
        return (params or self.default_params).replace(target=t, has_target=True)

    def developmental_params(self, params: EnvParams | None = None) -> EnvParams:
        """The reward-free developmental period: reward 0, never terminated nor truncated."""
        return (params or self.default_params).replace(has_target=False)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension (low, high) of the observation for the agent's [0, 1] scaling.

        For N = 12 measured from rollouts (`OBS_BOUNDS_12`, docs/octopus.md): θ, ω, each node's x and y, and
        one symmetric range for every velocity. For other N (no measurement) a generic box: x ∈ [−1, N + 4],
        y ∈ [−N/3, N/3 + 1], the same θ, ω and velocity ranges (decision).
        """
        n = self.n_compartments
        b = OBS_BOUNDS_12
        if n == 12:
            ux, uy, lx, ly = (np.asarray(b[k], np.float32) for k in ("upper_x", "upper_y", "lower_x", "lower_y"))
        else:
            ux = lx = np.array([[-1.0] * n, [n + 4.0] * n], np.float32)
            uy = ly = np.array([[-n / 3.0] * n, [n / 3.0 + 1.0] * n], np.float32)
        v = np.full(n, b["speed"], np.float32)
        low = np.concatenate(
            [[b["theta"][0], b["omega"][0]],
             np.stack([ux[0], uy[0], -v, -v], -1).ravel(), np.stack([lx[0], ly[0], -v, -v], -1).ravel()]
        )  # fmt: skip
        high = np.concatenate(
            [[b["theta"][1], b["omega"][1]],
             np.stack([ux[1], uy[1], v, v], -1).ravel(), np.stack([lx[1], ly[1], v, v], -1).ravel()]
        )  # fmt: skip
        return low.astype(np.float32), high.astype(np.float32)

    # ----------------------------------------------------------------------------------------------- actions
    def check_action(self, action) -> None:
        """What `step` refuses: a bool or non-real dtype (TypeError), a shape other than (action_dim,)
        (ValueError), both also inside `jit`; a NaN in a concrete action (ValueError, outside `jit` only)."""
        kind = action.dtype.kind if hasattr(action, "dtype") else np.asarray(action).dtype.kind
        if kind not in "iuf":
            raise TypeError(f"action must be a real array of shape ({self.action_dim},), got {action!r}")
        if np.shape(action) != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {np.shape(action)}")
        if not isinstance(action, jax.core.Tracer) and np.any(np.isnan(np.asarray(action, np.float64))):
            raise ValueError(f"action must not hold a NaN (inside jit a NaN entry is taken as 0 and "
                             f"info['invalid_action'] set), got {np.asarray(action)}")

    def muscle_activations(self, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(N, 3) activations [dorsal, transversal, ventral] ∈ [0, 1] per compartment from the base, and a flag
        saying the action held a NaN (replaced by 0)."""
        action = jnp.asarray(action)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        invalid = jnp.any(jnp.isnan(action))
        action = jnp.where(jnp.isnan(action), 0.0, action)
        if self.action_dim == 3:
            a = jnp.clip(action, -1.0, 1.0)
            e = a[0]
            half = jnp.arange(self.n_compartments) >= self.n_first_half
            b = jnp.where(half, a[2], a[1])  # (N,)
            c = jnp.maximum(-e, 0.0)
            transversal = jnp.broadcast_to(jnp.maximum(e, 0.0), b.shape)
            dorsal = jnp.clip(c + b, 0.0, 1.0)
            ventral = jnp.clip(c - b, 0.0, 1.0)
            u = jnp.stack([dorsal, transversal, ventral], axis=-1)
        else:
            u = action.reshape(self.n_compartments, 3)
        return jnp.clip(u, 0.0, 1.0), invalid

    # ----------------------------------------------------------------------------------------------- physics
    # The integrator works on a structure-of-arrays vector y (2 + 8N, ...) with the node axis first and any
    # trailing batch axes last: rows [θ, ω, U_x, U_y, U_vx, U_vy, L_x, L_y, L_vx, L_vy] (N rows per block, free
    # nodes j = 1..N). Under `vmap` the batch axis is moved last (custom_vmap rule in `_integrator`) so every
    # elementwise op runs over contiguous arms; a single arm is the same code with no batch axes.

    def pack(self, state: EnvState) -> jax.Array:
        """(2 + 8N,) integrator vector of a state (see above)."""
        blocks = jnp.concatenate([state.pos, state.vel], axis=-1)  # (2, N, 4): x, y, vx, vy
        return jnp.concatenate(
            [state.theta[None], state.omega[None], jnp.moveaxis(blocks, -1, 1).reshape(-1)]
        )

    def unpack(self, y: jax.Array, time: jax.Array) -> EnvState:
        n = self.n_compartments
        blocks = jnp.moveaxis(y[2:].reshape(2, 4, n), 1, -1)  # (2, N, 4)
        return EnvState(theta=y[0], omega=y[1], pos=blocks[..., :2], vel=blocks[..., 2:], time=time)

    def base_nodes(self, theta, omega):
        """Base pair from θ, ω (docs/octopus.md): (x, y, vx, vy) of U_0, each shaped like θ; L_0 is the mirror
        image through c (position) and the negative (velocity)."""
        cx, cy = self.base_centre
        ct, st = jnp.cos(theta), jnp.sin(theta)
        rx, ry = self.base_radius * ct, self.base_radius * st
        # v(U_0) = ω R90(U_0 − c)
        return cx + rx, cy + ry, -omega * ry, omega * rx

    def derivative(self, y: jax.Array, act: jax.Array, phys: dict) -> jax.Array:
        """dy/dt of the integrator vector y (2 + 8N, ...); act (3, N, ...) = [dorsal, transversal, ventral];
        `phys` holds the constants of `EnvParams` as arrays (see `_phys`)."""
        n = self.n_compartments
        dtype = y.dtype
        bshape = y.shape[1:]
        theta, omega = y[0], y[1]
        ux, uy, vux, vuy, lx, ly, vlx, vly = y[2:].reshape((8, n) + bshape)
        u0x, u0y, vu0x, vu0y = self.base_nodes(theta, omega)
        cx, cy = self.base_centre
        # all nodes j = 0..N
        ax_ = lambda v0, v: jnp.concatenate([v0[None], v])  # noqa: E731
        UX, UY, VUX, VUY = ax_(u0x, ux), ax_(u0y, uy), ax_(vu0x, vux), ax_(vu0y, vuy)
        LX, LY, VLX, VLY = ax_(2 * cx - u0x, lx), ax_(2 * cy - u0y, ly), ax_(-vu0x, vlx), ax_(-vu0y, vly)

        col = (slice(None),) + (None,) * len(bshape)  # broadcast per-node constants over the batch axes
        mass = jnp.asarray(phys["masses"], dtype)[col]
        width = jnp.asarray(self.rest_width, dtype)[col]
        rest_dor = jnp.asarray(self.rest_dorsal, dtype)[col]
        rest_ven = jnp.asarray(self.rest_ventral, dtype)[col]
        rest_area = jnp.asarray(np.abs(self.rest_area), dtype)[col]

        # Muscles: T = (K_act u + K_pas)(λ − 0.4)⁺ + K_damp (v_a − v_b)·ê along ê = ê(a→b); F_a += T ê, F_b −= T ê.
        def tension(bx, by, ax, ay, vax, vay, vbx, vby, rest, act_, k):
            ex, ey, length = _unit2(bx - ax, by - ay)
            lam = length / rest
            active = (phys["c_act"] * act_ + phys["c_pas"]) * k * (lam - phys["slack"])
            t = jnp.where(lam > phys["slack"], active, 0.0)
            t = t + phys["c_damp"] * k * ((vax - vbx) * ex + (vay - vby) * ey)
            return t * ex, t * ey, ex, ey

        k_long = 0.5 * width * width  # K = ½ c w_k² / ℓ0 (longitudinal), c w_k (transversal)
        tdx, tdy, edx, edy = tension(
            UX[1:],
            UY[1:],
            UX[:-1],
            UY[:-1],
            VUX[:-1],
            VUY[:-1],
            VUX[1:],
            VUY[1:],
            rest_dor,
            act[0],
            k_long / rest_dor,
        )  # dorsal U_{k−1} → U_k
        tvx, tvy, evx, evy = tension(
            LX[:-1],
            LY[:-1],
            LX[1:],
            LY[1:],
            VLX[1:],
            VLY[1:],
            VLX[:-1],
            VLY[:-1],
            rest_ven,
            act[2],
            k_long / rest_ven,
        )  # ventral L_k → L_{k−1}
        ttx, tty, _, _ = tension(
            LX[1:], LY[1:], UX[1:], UY[1:], VUX[1:], VUY[1:], VLX[1:], VLY[1:], width, act[1], width
        )  # transversal U_k → L_k

        # Constant area on (d, dt, tv, v) = (U_{k−1}, U_k, L_k, L_{k−1}): A = ½ R90(tv − d)·(dt − v),
        # σ = sgn(A) sgn(ΔP) √|ΔP|, and corner c gets σ [R270(c − pred) + R270(succ − c)] = σ R270(succ − pred).
        dX, dY, dtX, dtY = UX[:-1], UY[:-1], UX[1:], UY[1:]
        tvX, tvY, vX, vY = LX[1:], LY[1:], LX[:-1], LY[:-1]
        area = 0.5 * ((tvX - dX) * (dtY - vY) - (tvY - dY) * (dtX - vX))
        dp = phys["pressure"] * (jnp.abs(area) - rest_area)
        sig = jnp.sign(area) * jnp.sign(dp) * jnp.sqrt(jnp.abs(dp))
        # R270(x, y) = (y, −x)
        p_d = (sig * (dtY - vY), -sig * (dtX - vX))
        p_dt = (sig * (tvY - dY), -sig * (tvX - dX))
        p_tv = (sig * (vY - dtY), -sig * (vX - dtX))
        p_v = (sig * (dY - tvY), -sig * (dX - tvX))

        # Water drag on the free nodes, axis = the dorsal (ventral) edge ending at the node (its sign is irrelevant).
        def drag(vx, vy, ex, ey):
            vt = vx * ex + vy * ey
            px, py = vx - vt * ex, vy - vt * ey
            pn = jnp.sqrt(px * px + py * py)
            tang = phys["drag_tangential"] * jnp.abs(vt) * vt
            return -tang * ex - phys["drag_normal"] * pn * px, -tang * ey - phys["drag_normal"] * pn * py

        dux, duy = drag(vux, vuy, edx, edy)
        dlx, dly = drag(vlx, vly, evx, evy)

        z = jnp.zeros((1,) + bshape, dtype)
        rows_prev = lambda a: jnp.concatenate([a, z])  # noqa: E731  terms on node k−1 (j = 0..N−1)
        rows_next = lambda a: jnp.concatenate([z, a])  # noqa: E731  terms on node k (j = 1..N)
        fux = rows_prev(tdx + p_d[0]) + rows_next(-tdx + ttx + p_dt[0] + dux)
        fuy = rows_prev(tdy + p_d[1]) + rows_next(-tdy + tty + p_dt[1] + duy)
        flx = rows_next(tvx - ttx + p_tv[0] + dlx) + rows_prev(-tvx + p_v[0])
        fly = rows_next(tvy - tty + p_tv[1] + dly) + rows_prev(-tvy + p_v[1])

        # Gravity: (0, −g m) on every node, cancelled strictly below the surface.
        fuy = fuy - jnp.where(UY < phys["surface_level"], 0.0, phys["gravity"] * mass)
        fly = fly - jnp.where(LY < phys["surface_level"], 0.0, phys["gravity"] * mass)

        rx, ry = _repulsion(jnp.concatenate([UX, LX]), jnp.concatenate([UY, LY]), phys)
        fux, fuy = fux + rx[: n + 1], fuy + ry[: n + 1]
        flx, fly = flx + rx[n + 1 :], fly + ry[n + 1 :]

        # Base: dω/dt = atan2((F(U_0) − F(L_0))·τ̂, r0) / m_0, τ̂ = unit(R90(U_0 − c)). Not a torque law; the
        # original's rule, kept exactly (docs/octopus.md).
        tx, ty, _ = _unit2(-(u0y - cy), u0x - cx)
        alpha = jnp.arctan2((fux[0] - flx[0]) * tx + (fuy[0] - fly[0]) * ty, self.base_radius) / mass[0]
        m1 = mass[1:]
        return jnp.concatenate(
            [
                omega[None],
                alpha[None],
                vux,
                vuy,
                fux[1:] / m1,
                fuy[1:] / m1,
                vlx,
                vly,
                flx[1:] / m1,
                fly[1:] / m1,
            ]
        )

    def integrate(self, y: jax.Array, act: jax.Array, phys: dict, n_substeps: int) -> jax.Array:
        """`n_substeps` classic RK4 steps of `phys["h"]` with activations held (one environment step)."""
        h = jnp.asarray(phys["h"], y.dtype)

        # The four RK4 stages as an inner loop over one derivative: a quarter of the program to compile, at
        # no measured cost in speed (docs/octopus.md).
        stage_step = jnp.asarray([0.5, 0.5, 1.0, 0.0], y.dtype) * h  # y_i = y + c_i h k_{i−1}
        weight = jnp.asarray([1.0, 2.0, 2.0, 1.0], y.dtype) * (h / 6.0)

        def rk4(_, y):
            def body(i, carry):
                yi, acc = carry
                k = self.derivative(yi, act, phys)
                return y + stage_step[i] * k, acc + weight[i] * k

            _, acc = jax.lax.fori_loop(0, 4, body, (y, jnp.zeros_like(y)))
            return y + acc

        return jax.lax.fori_loop(0, n_substeps, rk4, y)

    def _integrator(self, n_substeps: int):
        """`integrate` for one arm, whose vmap moves the batch axis last (one SoA call) instead of batching
        every op with the batch axis first (measured several times slower, docs/octopus.md)."""
        if n_substeps in self._integrators:
            return self._integrators[n_substeps]

        @jax.custom_batching.custom_vmap
        def run(y, act, phys):
            return self.integrate(y, act, phys, n_substeps)

        @run.def_vmap
        def run_batched(axis_size, in_batched, y, act, phys):
            y_b, act_b, phys_b = in_batched
            if any(jax.tree.leaves(phys_b)):  # per-arm constants: plain vmap (correct, slower)
                axes = (
                    0 if y_b else None,
                    0 if act_b else None,
                    jax.tree.map(lambda b: 0 if b else None, phys_b),
                )
                return jax.vmap(lambda a, b, c: self.integrate(a, b, c, n_substeps), in_axes=axes)(
                    y, act, phys
                ), True
            y = y if y_b else jnp.broadcast_to(y, (axis_size,) + y.shape)
            act = act if act_b else jnp.broadcast_to(act, (axis_size,) + act.shape)
            if axis_size <= 2 * CHUNK:
                out = self.integrate(jnp.moveaxis(y, 0, -1), jnp.moveaxis(act, 0, -1), phys, n_substeps)
                return jnp.moveaxis(out, -1, 0), True
            # Large batches in chunks of CHUNK arms: cache-sized blocks, and the repulsion cond per chunk.
            n_chunks = -(-axis_size // CHUNK)
            pad = n_chunks * CHUNK - axis_size
            yp = jnp.concatenate([y, jnp.broadcast_to(y[:1], (pad,) + y.shape[1:])]) if pad else y
            ap = jnp.concatenate([act, jnp.broadcast_to(act[:1], (pad,) + act.shape[1:])]) if pad else act
            yc = jnp.moveaxis(yp.reshape((n_chunks, CHUNK) + y.shape[1:]), 1, -1)
            ac = jnp.moveaxis(ap.reshape((n_chunks, CHUNK) + act.shape[1:]), 1, -1)
            out = jax.lax.map(lambda c: self.integrate(c[0], c[1], phys, n_substeps), (yc, ac))
            out = jnp.moveaxis(out, -1, 1).reshape((n_chunks * CHUNK,) + y.shape[1:])
            return out[:axis_size], True

        self._integrators[n_substeps] = run
        return run

    # ----------------------------------------------------------------------------------------------- env API
    def get_obs(self, state: EnvState) -> jax.Array:
        """(2 + 8N,) observation [θ, ω, U_1..U_N (x, y, vx, vy), L_1..L_N (x, y, vx, vy)]."""
        nodes = jnp.concatenate([state.pos, state.vel], axis=-1)  # (2, N, 4)
        return jnp.concatenate([jnp.stack([state.theta, state.omega]), nodes.reshape(-1)])

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """The straight strip at rest (deterministic; `key` unused)."""
        del key, params
        dt = _float()
        pos = jnp.asarray(np.stack([self.rest_upper[1:], self.rest_lower[1:]]), dt)
        state = EnvState(
            theta=jnp.asarray(self.theta0, dt),
            omega=jnp.zeros((), dt),
            pos=pos,
            vel=jnp.zeros_like(pos),
            time=jnp.zeros((), jnp.int32),
        )
        return self.get_obs(state), state

    def all_nodes(self, state: EnvState) -> jax.Array:
        """(2, N+1, 2) positions of all nodes [upper, lower] × j = 0..N, base included."""
        u0x, u0y, _, _ = self.base_nodes(state.theta, state.omega)
        u0 = jnp.stack([u0x, u0y])
        base = jnp.stack([u0, 2.0 * jnp.asarray(self.base_centre, u0.dtype) - u0])
        return jnp.concatenate([base[:, None], state.pos], axis=1)

    def target_inside(self, state: EnvState, target: jax.Array) -> jax.Array:
        """Whether `target` (2,) lies inside any compartment (non-zero winding rule; works for dented quads)."""
        nodes = self.all_nodes(state)
        up, lo = nodes[0], nodes[1]
        quad = jnp.stack([up[:-1], up[1:], lo[1:], lo[:-1]], axis=1)  # (N, 4, 2) corners d, dt, tv, v
        return jnp.any(winding_number(quad, jnp.asarray(target, nodes.dtype)) != 0)

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """One environment step (25 RK4 sub-steps): returns (obs, state, reward, terminated, truncated, info);
        never resets. The target is tested once, after integration (docs/octopus.md).

        info: "invalid_action" (a NaN action inside `jit`, its NaN entries taken as 0), "target_inside" and
        "nonfinite" (the new state holds a NaN or an infinity). Bad input: an action of the wrong shape
        (ValueError) or of a bool or non-real dtype (TypeError), and `params.masses` or `params.target` of the
        wrong shape (ValueError), raise also inside `jit`; a NaN in a concrete action (outside `jit`) raises
        ValueError.
        After `terminated` the step does not stop the arm: stepping on continues the dynamics, the clock counts
        on, and the reward is +100 again at every step at which the target is inside a compartment (−0.01 at the
        others); `truncated` turns True once the clock reaches `max_steps_in_episode` at a step without a hit."""
        del key  # the dynamics are deterministic
        self.check_action(action)
        n = self.n_compartments
        if np.shape(params.masses) != (n + 1,) or np.shape(params.target) != (2,):
            raise ValueError(f"params.masses must have shape ({n + 1},) and params.target (2,), got "
                             f"{np.shape(params.masses)} and {np.shape(params.target)}")
        # one arm (vmap for many): `pack` would flatten a batch of arms into one wrong integrator vector
        chex.assert_shape([state.pos, state.vel], (2, self.n_compartments, 2))
        chex.assert_rank([state.theta, state.omega], 0)
        u, invalid = self.muscle_activations(action)
        act = u.T.astype(state.pos.dtype)  # (3, N)
        y = self._integrator(params.n_substeps)(self.pack(state), act, _phys(params))
        new_state = self.unpack(y, state.time + 1)
        time = new_state.time
        has_target = jnp.asarray(params.has_target)
        hit = self.target_inside(new_state, params.target)
        terminated = has_target & hit
        truncated = has_target & ~terminated & (time >= params.max_steps_in_episode)
        reward = jnp.where(has_target, jnp.where(hit, params.target_reward, params.step_reward), 0.0)
        info = {"invalid_action": invalid, "target_inside": hit, "nonfinite": ~jnp.all(jnp.isfinite(y))}
        return self.get_obs(new_state), new_state, reward.astype(state.pos.dtype), terminated, truncated, info

    # ----------------------------------------------------------------------------------------------- pictures
    def draw(self, ax, state: EnvState, params: EnvParams | None = None, targets=None, **kwargs):
        """Draw the arm (compartments, nodes) and targets (None, (x, y), points, or {label: (x, y)}) into a
        matplotlib axis; see `octopus_render.draw_arm`."""
        from imrl_jax.envs.octopus_render import draw_arm

        return draw_arm(ax, self, state, params, targets=targets, **kwargs)

    def render(self, state: EnvState, params: EnvParams | None = None, size=(6.0, 4.0)) -> np.ndarray:
        """(H, W, 3) uint8 RGB picture of the arm and (in task mode) its target."""
        from imrl_jax.envs.octopus_render import render_rgb

        return render_rgb(self, state, params, size=size)


def winding_number(quad: jax.Array, p: jax.Array) -> jax.Array:
    """Winding number (..., ) of closed polygons quad (..., K, 2) around the point p (2,)."""
    a = quad
    b = jnp.roll(quad, -1, axis=-2)
    is_left = (b[..., 0] - a[..., 0]) * (p[1] - a[..., 1]) - (p[0] - a[..., 0]) * (b[..., 1] - a[..., 1])
    up = (a[..., 1] <= p[1]) & (b[..., 1] > p[1]) & (is_left > 0)
    down = (a[..., 1] > p[1]) & (b[..., 1] <= p[1]) & (is_left < 0)
    return jnp.sum(up.astype(jnp.int32) - down.astype(jnp.int32), axis=-1)


# Observation bounds for the 12-compartment arm, measured with experiments/octopus_targets.py (min and max over
# 209 600 states of constant, held-random-sequence and per-step-random 3-D actions, 100 steps each, widened by 5 %
# of the range and rounded outward to 0.1; docs/octopus.md). Positions per node; one symmetric velocity range.
OBS_BOUNDS_12 = {
    "theta": (-0.4, 3.7),
    "omega": (-0.4, 0.4),
    "upper_x": (
        (-0.7, -0.2, 0.6, 1.5, 2.5, 3.3, 3.9, 4.7, 5.4, 5.6, 5.6, 5.3),
        (1.6, 2.8, 4.2, 5.5, 7.0, 8.4, 9.5, 10.9, 12.2, 13.5, 14.7, 16.1),
    ),
    "upper_y": (
        (-0.7, -1.7, -2.3, -2.5, -2.7, -2.8, -2.6, -2.2, -1.7, -1.4, -2.1, -3.4),
        (2.1, 3.3, 4.4, 4.8, 4.8, 4.8, 4.6, 4.1, 3.6, 3.2, 3.7, 4.6),
    ),
    "lower_x": (
        (-0.6, -0.2, 0.6, 1.6, 2.7, 3.3, 3.9, 4.7, 5.3, 5.7, 5.6, 5.4),
        (1.7, 2.8, 4.2, 5.6, 7.0, 8.3, 9.5, 10.9, 12.2, 13.5, 14.7, 16.1),
    ),
    "lower_y": (
        (-1.1, -2.4, -3.1, -3.4, -3.7, -3.8, -3.6, -3.1, -2.6, -2.4, -2.7, -3.7),
        (1.7, 2.9, 3.7, 4.0, 3.9, 3.8, 3.6, 3.2, 2.8, 2.4, 3.7, 5.0),
    ),
    "speed": 0.2,
}  # fmt: skip
