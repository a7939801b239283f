"""The flat octopus learner of Fig. 10 (paper §4.2.3): "a monolithic agent which learns a flat global policy with
the same parametrization as the skill policies": one tanh-linear policy over the scaled 98-D state (297 weights)
evolved by the (16+40)-ES, fitness = the task's return of one episode.

[D] Each child is evaluated on one episode: the arm always starts from the same rest state and the dynamics are
deterministic, so repeated evaluations would give the same return. Every evaluated child is one episode of the
learning curve, in the order evaluated.

    res = run_flat(OctopusFlatConfig(), targets=["A", "B", "C"], seeds=range(10))   # returns (lanes, episodes)

All lanes (target × seed) and their children step as one batch of arms in a `lax.while_loop` that stops when
every episode has ended, with the arm's parameters shared (the target is tested per arm), so the arm's batch-last
fast path serves the whole batch.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax import files
from imrl_jax.config import check_bool, check_int, check_range, from_dict, to_dict
from imrl_jax.envs.octopus import TARGETS, OctopusArm
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import es, linear


@dataclasses.dataclass(frozen=True)
class OctopusFlatConfig:
    n_episodes: int = 2_000  # Fig. 10's flat curve extended "until it catches up or 2 000" [D]
    max_steps: int = 1_000  # §4.2.3: an episode ends at the target or after 1 000 steps
    mu: int = 16  # §4.2.2: the skills' (16+40)-ES
    lam: int = 40
    sigma_init: float = 1.0  # [D] as the skills'
    ties_to_children: bool = True  # [D] es.ESParams: ties in selection go to the children

    def __post_init__(self):
        name = "OctopusFlatConfig"
        for f in ("n_episodes", "max_steps", "mu", "lam"):
            check_int(name, f, getattr(self, f), lo=1)
        check_range(name, "sigma_init", self.sigma_init, lo=0.0, lo_open=True)
        check_bool(name, "ties_to_children", self.ties_to_children)
        if self.n_episodes % self.lam:
            raise ValueError(f"{name}.n_episodes={self.n_episodes} must be a multiple of lam={self.lam} (one "
                             "generation of children is one batch of episodes)")

    @property
    def es_params(self) -> es.ESParams:
        return es.ESParams(sigma_init=self.sigma_init, mu=self.mu, lam=self.lam,
                           ties_to_children=self.ties_to_children)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> OctopusFlatConfig:
        return from_dict(OctopusFlatConfig, data)


def episode_returns(env: OctopusArm, thetas: jax.Array, targets: jax.Array, max_steps: int):
    """Return and length of one episode from rest per arm: thetas (B, 297) tanh-linear policies, targets (B, 2).
    Returns ((B,) float32, (B,) int32). Stops when every episode has ended."""
    params = env.developmental_params()
    b = thetas.shape[0]
    _, st = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(jax.random.PRNGKey(0), b))
    step_r, hit_r = float(params.step_reward), float(params.target_reward)
    key = jax.random.PRNGKey(0)

    def body(c):
        st, ret, done, n, t = c
        a = jax.vmap(linear.policy)(thetas, scale(jax.vmap(env.get_obs)(st), env.bounds))
        _, st2, _, _, _, _ = jax.vmap(env.step, in_axes=(None, 0, 0, None))(key, st, a, params)
        hit = jax.vmap(env.target_inside)(st2, targets)
        st = jax.tree.map(lambda new, old: jnp.where(done.reshape((-1,) + (1,) * (new.ndim - 1)), old, new), st2, st)
        ret = ret + jnp.where(done, 0.0, jnp.where(hit, hit_r, step_r))
        n = n + (~done).astype(jnp.int32)
        done = done | hit | (n >= max_steps)
        return st, ret, done, n, t + 1

    init = (st, jnp.zeros(b, jnp.float32), jnp.zeros(b, bool), jnp.zeros(b, jnp.int32), jnp.int32(0))
    _, ret, _, n, _ = jax.lax.while_loop(lambda c: ~jnp.all(c[2]) & (c[4] < max_steps), body, init)
    return ret, n


def run_flat(config: OctopusFlatConfig, targets: Sequence[str], seeds: Sequence[int],
             progress: Callable[[int, np.ndarray], bool | None] | None = None,
             checkpoint: str | Path | None = None, checkpoint_every_s: float = 300.0) -> dict[str, Any]:
    """The flat learner on every (target, seed) lane at once: returns (lanes, n_episodes) float32 and lengths
    (int32) of the episodes in evaluation order, the lanes' (target, seed), the best parents' fitness per
    generation (lanes, generations) and the wall time. progress(generation, returns so far) after each; True from
    it stops the run there (Fig. 10 extends the flat run only until it catches up).

    With `checkpoint` (a file path) the ES states and the returns so far are written there at most every
    `checkpoint_every_s` seconds and a call that finds the file continues after its last generation (the same
    numbers as an uninterrupted run: generation g's keys depend on g only); another run's file raises
    `files.FileFormatError`. The file is deleted when the run ends."""
    env = OctopusArm()
    esp = config.es_params
    lanes = [(t, int(s)) for t in targets for s in seeds]
    pts = jnp.asarray([TARGETS[t] for t, _ in lanes], jnp.float32)
    n_w = linear.n_policy_params(env.obs_dim, env.action_dim)
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), i) for i, (_, s) in
                      enumerate(lanes)])  # one stream per lane
    states = jax.vmap(lambda k: es.init(k, jnp.zeros(n_w), esp))(keys)
    ask = jax.jit(jax.vmap(lambda k, st: es.ask(k, st, esp)))
    tell = jax.jit(jax.vmap(lambda x, f, st: es.tell(x, f, st, esp)))
    fold = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(0, None)))
    evaluate = jax.jit(lambda th, tg: episode_returns(env, th, tg, config.max_steps))
    n_gen = config.n_episodes // esp.lam
    rets, lens, best = [], [], []
    t0 = time.perf_counter()
    start, before = 0, 0.0
    ckpt = Path(checkpoint) if checkpoint is not None else None
    signature = {"config": config.to_dict(), "lanes": [list(x) for x in lanes]}
    if ckpt is not None and ckpt.exists():
        saved_state, states = files.read_checkpoint(ckpt, signature, template=states)
        states = jax.tree.map(jnp.asarray, states)
        start, before = int(saved_state["generations"]), float(saved_state["wall_s"])
        rets, lens, best = ([np.asarray(saved_state[k])[:, g] for g in range(start)]
                            for k in ("returns", "lengths", "best"))  # (lanes, G, ...) back to per-generation
    saved = time.perf_counter()
    for g in range(start, n_gen):
        x, states = ask(fold(keys, g + 1), states)
        r, n = evaluate(x.reshape(-1, n_w), jnp.repeat(pts, esp.lam, axis=0))
        r, n = r.reshape(len(lanes), esp.lam), n.reshape(len(lanes), esp.lam)
        states = tell(x, r, states)
        rets.append(np.asarray(r))
        lens.append(np.asarray(n))
        best.append(np.asarray(states.fitness[:, 0]))
        if ckpt is not None and time.perf_counter() - saved >= checkpoint_every_s:
            files.write_checkpoint(ckpt, signature, {
                "generations": g + 1, "wall_s": before + time.perf_counter() - t0,
                "returns": np.stack(rets, 1), "lengths": np.stack(lens, 1), "best": np.stack(best, 1)}, tree=states)
            saved = time.perf_counter()
        if progress is not None and progress(g, np.concatenate(rets, axis=1)):
            break
    if ckpt is not None and ckpt.exists():
        ckpt.unlink()
    return {"lanes": lanes, "returns": np.concatenate(rets, axis=1), "lengths": np.concatenate(lens, axis=1),
            "best": np.stack(best, 1), "wall_s": before + time.perf_counter() - t0}
