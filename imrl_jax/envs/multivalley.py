"""The 2D multi-valley domain (paper §4.1.1; decisions in docs/multivalley.md).

A car on the surface h(x, y) = sin(3x) + sin(3y): a two-dimensional mountain car with n × n valleys. Pure,
jittable and vmappable: `reset(key, params, task)` and `step(key, state, action, params)`, no auto-reset.

Units: positions in radians of the height field, velocities in position units per step. Observations are the
raw physical state `[x, y, vx, vy]` (float32); the agent scales them to [0, 1] with `env.bounds`.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from imrl_jax.config import check_int, check_range

VALLEY_SPACING = 2.0 * math.pi / 3.0  # period of sin(3p)
FIRST_CENTRE = -math.pi / 6.0  # valley 0 centre on each axis (paper footnote 2)
LOW = -math.pi / 2.0  # outer ridge below valley 0 on each axis

# Action table (paper §4.1.1): NW, NE, SW, SE add (±thrust, ±thrust) to (vx, vy).
ACTIONS = np.array([[-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=np.float32)
ACTION_NAMES = ("NW", "NE", "SW", "SE")


@struct.dataclass
class EnvState:
    position: jax.Array  # (2,) x, y
    velocity: jax.Array  # (2,) vx, vy
    time: jax.Array  # () int32, steps since the episode (or task) began
    task: jax.Array  # () int32, index into `MultiValley.tasks`; -1 = developmental period


@struct.dataclass
class EnvParams:
    thrust: float = 0.001  # §4.1.1: each action adds ±0.001 per axis
    gravity: float = 0.004  # §4.1.1: 0.004 cos(3p) per axis (subtracted, docs/multivalley.md)
    max_speed: float = 0.07  # §4.1.1: |v| ≤ 0.07 per axis
    floor_half_width: float = 2.0 * math.pi / 15.0  # footnote 2: floor = centre ± 2π/15
    goal_speed: float = 0.03  # §4.1.3: task solved when ‖v‖₂ ≤ 0.03 in the target floor
    max_steps_in_episode: int = 10_000  # §4.1.3: tasks interrupted after 10⁴ steps

    def __post_init__(self):
        # Concrete values only (numbers, numpy or jax arrays): inside jit and vmap the fields are tracers or
        # placeholders and pass unchecked, so the traced step is the same program (config.check_range).
        self.check("EnvParams", leaf=True)

    def check(self, name: str = "EnvParams", leaf: bool = False) -> None:
        """Raise unless thrust, max_speed, floor_half_width and goal_speed are finite and > 0, gravity finite and
        >= 0 and max_steps_in_episode an integer >= 1. Without `leaf` only Python numbers pass (what a config
        holds); `name` starts the messages (e.g. "PhaseConfig.env")."""
        for f in ("thrust", "max_speed", "floor_half_width", "goal_speed"):
            check_range(name, f, getattr(self, f), lo=0.0, lo_open=True, leaf=leaf)
        check_range(name, "gravity", self.gravity, lo=0.0, leaf=leaf)
        check_int(name, "max_steps_in_episode", self.max_steps_in_episode, lo=1, leaf=leaf)


def _dtype_kind(x) -> str:
    """numpy's dtype kind of an array, a tracer or a Python scalar ("b", "i", "u", "f", ...)."""
    return x.dtype.kind if hasattr(x, "dtype") else np.asarray(x).dtype.kind


def _dtype_name(x) -> str:
    return str(x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype)


class MultiValley:
    """n × n valleys; `n_valleys` is the number per axis (the paper's domain: 2, i.e. 4 valleys).

    An out-of-range action (outside 0..3) cannot raise inside `jit`: it applies no thrust (gravity only) and
    sets `info["invalid_action"]`. A task index outside [-1, n_tasks) is clamped into the task table inside
    `jit`. Both raise a `ValueError` when given as concrete values (Python, numpy or jax), and in the gymnasium
    adapter. A bool or float action or task, and an action whose shape is not the cars' batch shape, raise
    inside `jit` too (`check_action`, `check_task`). `info["nonfinite"]` flags a state with a NaN or an infinity.
    """

    n_actions = 4
    obs_dim = 4

    def __init__(self, n_valleys: int = 2):
        if isinstance(n_valleys, bool) or not isinstance(n_valleys, int | np.integer) or n_valleys < 1:
            raise ValueError(f"n_valleys must be a positive integer, got {n_valleys!r}")
        self.n_valleys = int(n_valleys)
        self.n_total_valleys = self.n_valleys**2
        self.low = LOW
        self.high = LOW + self.n_valleys * VALLEY_SPACING
        self.centres_1d = np.array(
            [FIRST_CENTRE + k * VALLEY_SPACING for k in range(self.n_valleys)], dtype=np.float32
        )
        # Inner ridges on each axis; valley index per axis = number of ridges strictly below.
        self.ridges_1d = np.array(
            [FIRST_CENTRE + (k + 0.5) * VALLEY_SPACING for k in range(self.n_valleys - 1)], dtype=np.float32
        )
        self.tasks = np.array(
            [(i, j) for i in range(self.n_total_valleys) for j in range(self.n_total_valleys) if i != j],
            dtype=np.int32,
        ).reshape(-1, 2)
        # At least one row so that jitted lookups stay in bounds when there are no tasks (n_valleys = 1).
        self._task_table = self.tasks if len(self.tasks) else np.zeros((1, 2), np.int32)
        self.actions = ACTIONS
        self.action_names = ACTION_NAMES

    # ------------------------------------------------------------------------------------------- properties
    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    @property
    def n_tasks(self) -> int:
        return int(self.tasks.shape[0])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension (low, high) of the observation `[x, y, vx, vy]` for the agent's [0, 1] scaling
        (velocity bounds from the default `max_speed`)."""
        v = EnvParams().max_speed
        low = np.array([self.low, self.low, -v, -v], dtype=np.float32)
        high = np.array([self.high, self.high, v, v], dtype=np.float32)
        return low, high

    @property
    def graph_scale(self) -> np.ndarray:
        """(4,) float32 factors from the [0, 1]-scaled state (`bounds`) to per-valley coordinates: positions × n/2,
        so one valley spacing is ½ unit on every layout, as on the paper's 2 × 2 domain; velocities × 1. All ones on
        2 × 2. The graph works in these coordinates (DevelopmentConfig.graph_scale, docs/ogahc.md)."""
        f = self.n_valleys / 2.0
        return np.array([f, f, 1.0, 1.0], dtype=np.float32)

    def valley_centre(self, valley: jax.Array) -> jax.Array:
        """(2,) centre of valley index `valley` (= i + n·j)."""
        valley = jnp.asarray(valley)
        i = valley % self.n_valleys
        j = valley // self.n_valleys
        c = jnp.asarray(self.centres_1d)
        return jnp.stack([c[i], c[j]], axis=-1)

    def valley_index(self, position: jax.Array) -> jax.Array:
        """Valley index i + n·j of a position (..., 2); a point exactly on a ridge belongs to the lower
        valley. A numpy input is computed in numpy (host-side labelling of graphs of any size without a compile per
        shape)."""
        xp = np if isinstance(position, np.ndarray) else jnp
        position = xp.asarray(position)
        ridges = xp.asarray(self.ridges_1d)
        per_axis = xp.sum(position[..., :, None] > ridges, axis=-1).astype(xp.int32)
        return per_axis[..., 0] + self.n_valleys * per_axis[..., 1]

    def in_floor(self, position: jax.Array, valley: jax.Array, params: EnvParams | None = None) -> jax.Array:
        """Whether `position` (..., 2) lies in the floor (centre ± 2π/15, inclusive) of `valley`."""
        half = (params or self.default_params).floor_half_width
        d = jnp.abs(jnp.asarray(position) - self.valley_centre(valley))
        return jnp.all(d <= half, axis=-1)

    def axis_energy(self, position, velocity, params: EnvParams | None = None):
        """Energy per axis above a valley floor, (..., 2): ½ v² + (g/3)(sin 3p + 1), g the gravity constant (the
        force −g cos 3p is the slope of (g/3) sin 3p). 0 at rest at a valley centre, 2g/3 at rest on a ridge;
        a car stops (‖v‖ ≤ goal_speed) in a floor only with both axes low. Numpy in, numpy out."""
        xp = np if isinstance(position, np.ndarray) else jnp
        g = (params or self.default_params).gravity
        return 0.5 * xp.asarray(velocity) ** 2 + g / 3.0 * (xp.sin(3.0 * xp.asarray(position)) + 1.0)

    def check_task(self, task) -> None:
        """Check of a task index: a bool raises ValueError and a non-integer dtype (a float) TypeError, also inside
        `jit` (the dtype is known when tracing); the range of a concrete index (Python, numpy or jax) raises
        ValueError (tracers pass unchecked: inside `jit` an index outside the table is clamped into it)."""
        if isinstance(task, bool | np.bool_) or _dtype_kind(task) == "b":
            raise ValueError(f"task must be -1 (developmental) or an int in [0, {self.n_tasks}), got {task!r}")
        if _dtype_kind(task) not in "iu":
            raise TypeError(f"task must be an integer (-1 = developmental), got {task!r} of dtype "
                            f"{_dtype_name(task)}")
        concrete = not isinstance(task, jax.core.Tracer)
        if concrete and np.any((np.asarray(task) < -1) | (np.asarray(task) >= self.n_tasks)):
            raise ValueError(
                f"task must be -1 (developmental) or an int in [0, {self.n_tasks}), got {task!r}"
            )

    def check_action(self, action, batch_shape: tuple[int, ...] = ()) -> None:
        """Check of an action for cars of `batch_shape` (what `step` runs first). Raised also inside `jit`: a dtype
        that is not an integer one (TypeError; a bool: ValueError) and a shape other than `batch_shape`
        (ValueError: one action per car, an action vector for one car would broadcast it into a batch of cars).
        Raised only outside `jit`: a concrete value outside 0..3 (ValueError); inside `jit` such an action applies
        no thrust and sets `info["invalid_action"]`."""
        kind = _dtype_kind(action)
        if kind == "b":
            raise ValueError(f"action must be an integer in 0..{self.n_actions - 1} (NW, NE, SW, SE), got a bool "
                             f"{action!r}")
        if kind not in "iu":
            raise TypeError(f"action must be an integer in 0..{self.n_actions - 1} (NW, NE, SW, SE), got {action!r} "
                            f"of dtype {_dtype_name(action)}")
        if tuple(np.shape(action)) != tuple(batch_shape):
            raise ValueError(f"action must have the cars' batch shape {tuple(batch_shape)} (one action per car), got "
                             f"shape {tuple(np.shape(action))}")
        if not isinstance(action, jax.core.Tracer):
            a = np.asarray(action)
            if np.any((a < 0) | (a >= self.n_actions)):
                raise ValueError(f"action must be in 0..{self.n_actions - 1} (NW, NE, SW, SE), got {action!r}")

    def random_actions(self, key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
        """Uniform random actions (int32, `shape`), 16 per 32-bit random word.

        Equivalent in distribution to `jax.random.randint(key, shape, 0, 4)` (each 2-bit field of a uniform
        word is uniform and independent of the others) with 1/16 of a random word per action instead of the
        one or two words of `randint`; drawing actions dominates random-policy rollouts on CPU.
        """
        size = math.prod(shape)
        words = jax.random.bits(key, (-(-size // 16),), jnp.uint32)
        fields = (words[:, None] >> (2 * jnp.arange(16, dtype=jnp.uint32))) & 3
        return fields.reshape(-1)[:size].reshape(shape).astype(jnp.int32)

    # ------------------------------------------------------------------------------------------- dynamics
    def get_obs(self, state: EnvState) -> jax.Array:
        """(..., 4) float32 observation `[x, y, vx, vy]`."""
        return jnp.concatenate([state.position, state.velocity], axis=-1).astype(jnp.float32)

    def reset(
        self, key: jax.Array, params: EnvParams, task: jax.Array | int = -1
    ) -> tuple[jax.Array, EnvState]:
        """Developmental mode (task = -1): at rest at the centre of valley 0. Task mode: at rest at a
        uniformly random point of the start valley's floor."""
        return self.reset_u(jax.random.uniform(key, (2,)), params, task)

    def reset_u(
        self, u: jax.Array, params: EnvParams, task: jax.Array | int = -1
    ) -> tuple[jax.Array, EnvState]:
        """`reset` from two uniform variates u (2,) in [0, 1) in place of a key (hot loops draw theirs in bulk)."""
        self.check_task(task)
        task = jnp.asarray(task, dtype=jnp.int32)
        start_valley = jnp.asarray(self._task_table)[jnp.maximum(task, 0), 0]
        low, high = jnp.float32(-params.floor_half_width), jnp.float32(params.floor_half_width)
        offset = jnp.maximum(low, jnp.asarray(u, jnp.float32) * (high - low) + low)  # as jax.random.uniform scales
        centre = self.valley_centre(start_valley)
        position = jnp.where(task >= 0, centre + offset, self.valley_centre(0))
        state = EnvState(
            position=position.astype(jnp.float32),
            velocity=jnp.zeros(2, jnp.float32),
            time=jnp.zeros((), jnp.int32),
            task=task,
        )
        return self.get_obs(state), state

    def set_task(self, state: EnvState, task: jax.Array | int) -> EnvState:
        """Switch to `task` without moving the car; the episode clock restarts."""
        self.check_task(task)
        return state.replace(task=jnp.asarray(task, jnp.int32), time=jnp.zeros((), jnp.int32))

    def physics(
        self, position: jax.Array, velocity: jax.Array, action: jax.Array, params: EnvParams, axis: int = -1
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """One step of the car; returns (position, velocity, action_valid).

        `position`, `velocity`: arrays with the (x, y) components along `axis` (default last, (..., 2);
        `axis=0` takes the structure-of-arrays layout (2, N), which XLA vectorises better on CPU);
        `action`: int, the shape of the other axes.
        """
        position, velocity, action = jnp.asarray(position), jnp.asarray(velocity), jnp.asarray(action)
        valid = (action >= 0) & (action < self.n_actions)
        # The rows of ACTIONS by bit arithmetic (cheaper than a gather): bit 0 = east (+x), bit 1 = south.
        dx = jnp.where(valid, 2 * (action & 1) - 1, 0)
        dy = jnp.where(valid, 1 - 2 * ((action >> 1) & 1), 0)
        direction = jnp.stack([dx, dy], axis=axis).astype(position.dtype)
        # Mountain-car order: velocity from the old position, then position from the new velocity.
        velocity = velocity + params.thrust * direction - params.gravity * jnp.cos(3.0 * position)
        velocity = jnp.clip(velocity, -params.max_speed, params.max_speed)
        position = position + velocity
        # Inelastic walls at the outer ridges: clip, and stop the outward component at or beyond a bound.
        hit_low = position <= self.low
        hit_high = position >= self.high
        position = jnp.clip(position, self.low, self.high)
        velocity = jnp.where((hit_low & (velocity < 0)) | (hit_high & (velocity > 0)), 0.0, velocity)
        return position, velocity, valid

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """One step: returns (obs, state, reward, terminated, truncated, info); never resets.

        info: "invalid_action" (an action outside 0..3 inside `jit`: no thrust), "valley" (the car's valley index)
        and "nonfinite" (the new state holds a NaN or an infinity). Bad input: see `check_action`.
        After `terminated` the step does not stop the car: stepping on continues the dynamics from the given state,
        the clock counts on, the reward stays −1 per step in task mode, and `terminated` is recomputed from the new
        state (True again while the car is still slow in the target floor); `truncated` turns True once the clock
        reaches `max_steps_in_episode` without a success at that step. Callers reset or switch the task."""
        del key  # the dynamics are deterministic
        self.check_action(action, state.position.shape[:-1])
        position, velocity, valid = self.physics(state.position, state.velocity, action, params)
        time = state.time + 1
        in_task = state.task >= 0
        target = jnp.asarray(self._task_table)[jnp.maximum(state.task, 0), 1]
        speed = jnp.sqrt(jnp.sum(velocity**2, axis=-1))
        solved = self.in_floor(position, target, params) & (speed <= params.goal_speed)
        terminated = in_task & solved
        truncated = in_task & ~terminated & (time >= params.max_steps_in_episode)
        reward = jnp.where(in_task, -1.0, 0.0).astype(jnp.float32)
        new_state = EnvState(position=position, velocity=velocity, time=time, task=state.task)
        # True where the new state holds a NaN or an infinity (from a state or params given so): the clip and the
        # walls do not remove a NaN, which then stays in every later state
        nonfinite = ~(jnp.all(jnp.isfinite(position), axis=-1) & jnp.all(jnp.isfinite(velocity), axis=-1))
        info = {"invalid_action": ~valid, "valley": self.valley_index(position), "nonfinite": nonfinite}
        return self.get_obs(new_state), new_state, reward, terminated, truncated, info

    # ------------------------------------------------------------------------------------------- pictures
    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Surface height h(x, y) = sin(3x) + sin(3y) (gravity is its negative gradient, scaled)."""
        return np.sin(3.0 * x) + np.sin(3.0 * y)

    def render(
        self, state: EnvState | None = None, params: EnvParams | None = None, ax=None, size=(4.0, 4.0)
    ):
        """Draw the height field, valley indices and floors (and the car if `state` is given).

        With `ax` draws into it and returns it; without, returns an (H, W, 3) uint8 RGB array. The array path
        uses an off-screen Agg canvas and never touches pyplot's global backend (safe inside notebooks).
        """
        from matplotlib.patches import Rectangle

        params = params or self.default_params
        own = ax is None
        if own:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            fig = Figure(figsize=size, dpi=80)
            canvas = FigureCanvasAgg(fig)
            ax = fig.add_subplot()
        g = np.linspace(self.low, self.high, 200)
        xx, yy = np.meshgrid(g, g)
        ax.contourf(xx, yy, self.height(xx, yy), levels=20, cmap="terrain")
        for r in self.ridges_1d:  # valley borders
            ax.axvline(r, color="k", lw=0.6, ls=":")
            ax.axhline(r, color="k", lw=0.6, ls=":")
        half = params.floor_half_width
        for v in range(self.n_total_valleys):
            cx, cy = np.asarray(self.valley_centre(v))
            floor = Rectangle((cx - half, cy - half), 2 * half, 2 * half, fill=False, ec="k", lw=1, ls="--")
            ax.add_patch(floor)
            ax.text(cx, cy, str(v), ha="center", va="center", fontsize=12, weight="bold")
        if state is not None:
            p = np.asarray(state.position)
            ax.plot(p[0], p[1], "o", color="red", ms=8, mec="k")
        ax.set_xlim(self.low, self.high)
        ax.set_ylim(self.low, self.high)
        ax.set_aspect("equal")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        if not own:
            return ax
        fig.tight_layout()
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()
