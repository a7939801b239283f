"""gymnasium adapters over the pure JAX domains, and their registration.

The adapters wrap the non-resetting functional step, return numpy arrays and Python scalars, validate actions
on the host (the jitted step cannot raise), and render to an RGB array.

After an episode ended (terminated or truncated) gymnasium's contract asks the caller to reset; further steps are
undefined there, not refused. These adapters keep stepping the dynamics (as the functional step does, see its
docstring) and warn once per episode, as gymnasium's own environments do (CartPole).
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium
import jax
import numpy as np
from gymnasium import spaces

from imrl_jax.envs.multivalley import MultiValley


class JaxEnvAdapter(gymnasium.Env):
    """Generic adapter over any env with `reset(key, params, **reset_kwargs) -> (obs, state)`,
    `step(key, state, action, params) -> (obs, state, reward, terminated, truncated, info)` and
    `render(state, params) -> (H, W, 3) uint8`.

    Subclasses set `self.action_space`, `self.observation_space` and implement `_check_action`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, env, params, render_mode: str | None = None, reset_kwargs: dict | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        self.env = env
        self.params = params
        self.render_mode = render_mode
        self._reset_kwargs = dict(reset_kwargs or {})
        # `params` is an argument (not a constant) so that assigning `self.params` takes effect without a
        # recompile; the key is split inside the jitted step so that one step is one dispatch.
        self._reset = jax.jit(lambda k, p: env.reset(k, p, **self._reset_kwargs))

        def step_and_split(key, state, action, p):
            key, sub = jax.random.split(key)
            return key, env.step(sub, state, action, p)

        self._step = jax.jit(step_and_split)
        self._state = None
        self._key = None  # drawn from `np_random` at the first reset unless a seed is given
        self._ended = None  # "terminated" or "truncated" once the episode has ended, until the next reset
        self._warned = False

    def _check_action(self, action) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        elif self._key is None:  # unseeded first reset: gymnasium seeds `np_random` from entropy
            self._key = jax.random.PRNGKey(int(self.np_random.integers(2**31)))
        self._key, sub = jax.random.split(self._key)
        obs, self._state = self._reset(sub, self.params)
        self._ended, self._warned = None, False
        return np.asarray(obs, dtype=np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = self._check_action(action)
        if self._ended and not self._warned:
            warnings.warn(f"step() called after the episode {self._ended} without reset(): the dynamics go on, but "
                          "gymnasium's contract asks for reset() here", stacklevel=2)
            self._warned = True
        self._key, (obs, self._state, reward, terminated, truncated, info) = self._step(
            self._key, self._state, action, self.params
        )
        obs, reward, terminated, truncated, info = jax.device_get((obs, reward, terminated, truncated, info))
        info = {k: (v.item() if np.ndim(v) == 0 else np.asarray(v)) for k, v in info.items()}
        if (terminated or truncated) and not self._ended:
            self._ended, self._warned = "terminated" if terminated else "truncated", False
        return (
            np.asarray(obs, dtype=np.float32),
            float(reward),
            bool(terminated),
            bool(truncated),
            info,
        )

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.env.render(self._state, self.params)


class MultiValleyGym(JaxEnvAdapter):
    """`imrl_jax/MultiValley-v0`: kwargs `n_valleys` (per axis, default 2) and `task` (-1 = developmental
    period, else an index into `env.unwrapped.env.tasks`)."""

    def __init__(self, n_valleys: int = 2, task: int = -1, render_mode: str | None = None, **kwargs):
        if kwargs:
            raise TypeError(
                f"unknown keyword argument(s) for MultiValley-v0: {sorted(kwargs)}; "
                "expected n_valleys, task, render_mode"
            )
        env = MultiValley(n_valleys)
        if isinstance(task, bool) or not isinstance(task, int | np.integer):
            raise ValueError(f"task must be an int (-1 = developmental), got {task!r}")
        env.check_task(task)
        self.task = int(task)
        super().__init__(env, env.default_params, render_mode, reset_kwargs={"task": self.task})
        self.action_space = spaces.Discrete(env.n_actions)
        low, high = env.bounds
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)

    def _check_action(self, action):
        a = np.asarray(action)
        if a.ndim != 0 or a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"MultiValley action must be an integer scalar in 0..3, got {action!r}")
        if not 0 <= int(a) < self.env.n_actions:
            raise ValueError(f"MultiValley action must be in 0..3 (NW, NE, SW, SE), got {int(a)}")
        return np.int32(a)


def register_envs() -> None:
    """Register the gymnasium ids (called on `import imrl_jax`; idempotent)."""
    registry = gymnasium.envs.registration.registry
    if "imrl_jax/MultiValley-v0" not in registry:
        gymnasium.register(id="imrl_jax/MultiValley-v0", entry_point="imrl_jax.envs.gym:MultiValleyGym")
    if "imrl_jax/OctopusArm-v0" not in registry:
        gymnasium.register(id="imrl_jax/OctopusArm-v0", entry_point="imrl_jax.envs.gym:OctopusArmGym")


class OctopusArmGym(JaxEnvAdapter):
    """`imrl_jax/OctopusArm-v0`: kwargs `action_dim` (3 = the paper's (a1, a2, a3) ∈ [−1, 1]³, or 3·N = the
    muscle vector in [0, 1]), `n_compartments` (12), `target` (None = developmental period: reward 0, never
    ends; "A", "B", "C" = the targets of docs/octopus.md; or an (x, y) point). Out-of-box action values are
    clipped by the simulator; a wrong shape or a NaN raises `ValueError`. Episodes end on reaching the target
    or are truncated after 1 000 steps (task mode only)."""

    def __init__(
        self, action_dim: int = 3, n_compartments: int = 12, target=None, render_mode=None, **kwargs
    ):
        from imrl_jax.envs.octopus import OctopusArm

        if kwargs:
            raise TypeError(
                f"unknown keyword argument(s) for OctopusArm-v0: {sorted(kwargs)}; "
                "expected action_dim, n_compartments, target, render_mode"
            )
        env = OctopusArm(n_compartments=n_compartments, action_dim=action_dim)
        params = env.developmental_params() if target is None else env.task_params(target)
        super().__init__(env, params, render_mode)
        self.action_space = spaces.Box(env.action_low, env.action_high, dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (env.obs_dim,), dtype=np.float32)

    def _check_action(self, action):
        a = np.asarray(action)
        if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.number):
            raise ValueError(
                f"OctopusArm action must be a real array of shape ({self.env.action_dim},), got {action!r}"
            )
        if a.shape != (self.env.action_dim,):
            raise ValueError(
                f"OctopusArm action must have shape ({self.env.action_dim},), got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"OctopusArm action must be finite, got {a}")
        return a.astype(np.float32)
