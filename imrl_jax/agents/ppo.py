"""PPO in the PureJaxRL style: a deep-RL baseline for the task phase (docs/baselines.md).

One file, top to bottom: the config, the task protocol as a gymnax-style environment (`ProtocolLanes`), the
actor-critic network, generalised advantage estimation, the clipped PPO loss, and `make_train`, whose update is a
rollout of `n_steps` steps on `n_envs` environments in `lax.scan`, GAE, then `update_epochs` passes of
`n_minibatches` minibatch steps in `lax.scan`. Any environment with gymnax 1.1's functional API trains unchanged
(`reset(key, params) -> (obs, state)`, `step(key, state, action, params) -> (obs, state, reward, terminated,
truncated, info)` with `info["final_observation"]`, `action_space(params).n`, `observation_space(params).shape`):
the gymnax views of `imrl_jax.envs.gymnax_view` and `ProtocolLanes`, Figure 7's continuing protocol. Seeds are
vmapped: `jax.vmap(init)`, `jax.vmap(update)` in one jitted call (`train`).

    from imrl_jax.agents.ppo import PPOConfig, ProtocolLanes, train, protocol_results
    lanes = ProtocolLanes(PhaseConfig(n_episodes=5_000))
    runner, metrics = train(PPOConfig(), lanes, lanes.default_params, seeds=range(10), total_steps=15_000_000)
    steps_per_episode, tasks, solved, env_steps = protocol_results(runner.env_state, n_episodes=5_000)
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from flax.linen.initializers import constant

from imrl_jax import files
from imrl_jax.agents.protocol import EpisodeRecord, PhaseConfig, continue_protocol, first_task, record_init
from imrl_jax.config import check_bool, check_choice, check_int, check_range, to_dict
from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.envs.scaling import scale


# ----------------------------------------------------------------------------------------------- config
@struct.dataclass
class PPOConfig:
    """PureJaxRL's PPO defaults (its MinAtar/CartPole settings), per seed. All fields static."""

    n_envs: int = struct.field(pytree_node=False, default=16)  # parallel environments (lanes) per seed
    n_steps: int = struct.field(pytree_node=False, default=128)  # rollout steps per environment per update
    update_epochs: int = struct.field(pytree_node=False, default=4)  # passes over each rollout
    n_minibatches: int = struct.field(pytree_node=False, default=4)  # minibatches per pass
    lr: float = struct.field(pytree_node=False, default=2.5e-4)  # Adam step size (eps 1e-5, as PureJaxRL)
    anneal_lr: bool = struct.field(pytree_node=False, default=True)  # linear decay to 0 over the run
    gamma: float = struct.field(pytree_node=False, default=0.99)  # discount (the flat agent's too)
    gae_lambda: float = struct.field(pytree_node=False, default=0.95)
    clip_eps: float = struct.field(pytree_node=False, default=0.2)  # policy and value clipping
    ent_coef: float = struct.field(pytree_node=False, default=0.01)  # entropy bonus (the only exploration aid)
    vf_coef: float = struct.field(pytree_node=False, default=0.5)
    max_grad_norm: float = struct.field(pytree_node=False, default=0.5)
    hidden: int = struct.field(pytree_node=False, default=64)  # two hidden layers each for actor and critic
    activation: str = struct.field(pytree_node=False, default="tanh")  # "tanh" or "relu"
    # [variant, off] a count bonus β / √N(cell) added to the reward PPO learns from (not to what is recorded), N the
    # seed's visits of the cell of s' (`env.count_cell`: the scaled state in count_bins per dimension, per task)
    count_bonus: float = struct.field(pytree_node=False, default=0.0)
    count_bins: int = struct.field(pytree_node=False, default=8)

    def __post_init__(self):
        name = "PPOConfig"
        for f in ("n_envs", "n_steps", "update_epochs", "n_minibatches", "hidden", "count_bins"):
            check_int(name, f, getattr(self, f), lo=1)
        check_range(name, "lr", self.lr, lo=0.0, lo_open=True)
        for f in ("gamma", "gae_lambda"):
            check_range(name, f, getattr(self, f), lo=0.0, hi=1.0)
        for f in ("clip_eps", "ent_coef", "vf_coef", "max_grad_norm", "count_bonus"):
            check_range(name, f, getattr(self, f), lo=0.0)
        check_bool(name, "anneal_lr", self.anneal_lr)
        check_choice(name, "activation", self.activation, ("tanh", "relu"))
        if (self.n_envs * self.n_steps) % self.n_minibatches:
            raise ValueError(f"{name}.n_minibatches must divide n_envs × n_steps = {self.n_envs * self.n_steps}, "
                             f"got {self.n_minibatches}")

    @property
    def batch_size(self) -> int:
        """Environment steps per update (per seed)."""
        return self.n_envs * self.n_steps

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


# ----------------------------------------------------------------------------------------------- the protocol
@struct.dataclass
class LaneState:
    """One lane of the continuing task protocol: the car, its episode record and when each episode ended."""

    env_state: EnvState
    record: EpisodeRecord  # (E,) lengths, tasks, solved of the lane's first E episodes; count
    end_step: jax.Array  # (E,) int32 lane step at which each recorded episode ended
    t: jax.Array  # () int32 steps this lane ran


class ProtocolLanes:
    """Figure 7's task protocol (docs/tasks.md) with gymnax's functional API but no auto-reset: after a success the
    car stays and the next task is drawn among those starting in its valley, after a timeout as `PhaseConfig`
    says (`protocol.continue_protocol`, the flat agent's own protocol). Observation: the scaled state (4) then the
    one-hot task (n_tasks). `info["final_observation"]` is the observation of the new state under the task that
    just ended (the value a timeout bootstraps on, as the flat agent does); `terminated` = success, `truncated` =
    10⁴ steps without one. Each lane records its first `phase.n_episodes` episodes (`protocol_results`)."""

    def __init__(self, phase: PhaseConfig):
        if not isinstance(phase, PhaseConfig):
            raise TypeError(f"ProtocolLanes needs a PhaseConfig, got {type(phase).__name__}")
        self.phase = phase
        self.env = MultiValley(phase.n_valleys)
        self.bounds = self.env.bounds
        self.allowed = phase.allowed_tasks()

    @property
    def default_params(self) -> EnvParams:
        return self.phase.env

    def action_space(self, params=None):
        from imrl_jax.envs.gymnax_view import Discrete

        return Discrete(self.env.n_actions)

    def observation_space(self, params=None):
        from imrl_jax.envs.gymnax_view import Box

        d = self.env.obs_dim + self.env.n_tasks
        return Box(jnp.zeros(d), jnp.ones(d), (d,), jnp.float32)

    def obs(self, env_state: EnvState, task=None) -> jax.Array:
        """(4 + n_tasks,) float32: scaled state, one-hot task (`task`, default the state's)."""
        task = env_state.task if task is None else task
        x = scale(self.env.get_obs(env_state), self.bounds)
        return jnp.concatenate([x, jax.nn.one_hot(task, self.env.n_tasks, dtype=jnp.float32)])

    def n_count_cells(self, bins: int) -> int:
        return self.env.n_tasks * bins**self.env.obs_dim

    def count_cell(self, obs: jax.Array, bins: int) -> jax.Array:
        """() int32 cell of an observation for the count bonus: the scaled state in `bins` per dimension (clipped
        into [0, 1]), per task."""
        d = self.env.obs_dim
        idx = jnp.clip((obs[:d] * bins).astype(jnp.int32), 0, bins - 1)
        cell = jnp.sum(idx * bins ** jnp.arange(d, dtype=jnp.int32))
        return jnp.argmax(obs[d:]).astype(jnp.int32) * bins**d + cell

    def reset(self, key: jax.Array, params: EnvParams):
        """The phase's start: a uniformly random (allowed) task, the car at rest in its start floor."""
        _, es = first_task(self.env, key, params, self.allowed)
        n = self.phase.n_episodes
        lane = LaneState(env_state=es, record=record_init(n), end_step=jnp.zeros((n,), jnp.int32),
                         t=jnp.zeros((), jnp.int32))
        return self.obs(es), lane

    def step(self, key: jax.Array, lane: LaneState, action, params: EnvParams):
        _, es, reward, terminated, truncated, info = self.env.step(key, lane.env_state, action, params)
        final_obs = self.obs(es)  # s' under the task that was running
        t = lane.t + 1
        rec = lane.record
        i = jnp.minimum(rec.count, rec.lengths.shape[0] - 1)
        ended = terminated | truncated
        end_step = lane.end_step.at[i].set(jnp.where(ended & (rec.count < rec.lengths.shape[0]), t,
                                                     lane.end_step[i]))
        es, rec, _ = continue_protocol(self.env, key, es, terminated, truncated, rec, self.allowed,
                                       reset_after_timeout=self.phase.timeout_reset, params=params)
        info = {**info, "final_observation": final_obs}
        return self.obs(es), LaneState(es, rec, end_step, t), reward, terminated, truncated, info


def protocol_results(lanes: LaneState, n_episodes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per seed, its lanes' episodes merged in the order they ended (ties by lane), the first `n_episodes` kept.

    lanes: leaves (n_seeds, n_envs, ...). Returns steps_per_episode (n_seeds, n_episodes) float64 (NaN where the
    seed finished fewer episodes), tasks int32 (−1 there), solved bool, and env_steps float64: the seed's environment
    steps when the episode ended (lane step × n_envs, every lane stepping at once)."""
    rec = jax.device_get(lanes.record)
    end = np.asarray(jax.device_get(lanes.end_step))
    lengths, tasks, solved = (np.asarray(a) for a in (rec.lengths, rec.tasks, rec.solved))
    n_seeds, n_envs, e = lengths.shape
    out_len = np.full((n_seeds, n_episodes), np.nan)
    out_task = np.full((n_seeds, n_episodes), -1, np.int32)
    out_solved = np.zeros((n_seeds, n_episodes), bool)
    out_steps = np.full((n_seeds, n_episodes), np.nan)
    for s in range(n_seeds):
        done = lengths[s] > 0  # (n_envs, E)
        lane = np.broadcast_to(np.arange(n_envs)[:, None], (n_envs, e))[done]
        order = np.lexsort((lane, end[s][done]))[:n_episodes]
        k = order.size
        out_len[s, :k] = lengths[s][done][order]
        out_task[s, :k] = tasks[s][done][order]
        out_solved[s, :k] = solved[s][done][order]
        out_steps[s, :k] = end[s][done][order].astype(np.float64) * n_envs
    return out_len, out_task, out_solved, out_steps


# ----------------------------------------------------------------------------------------------- network
def orthogonal(scale: float = 1.0, iters: int = 40):
    """A uniformly random (semi-)orthogonal (n_in, n_out) matrix times `scale`, as `flax...orthogonal` draws it, but
    as the polar factor G (GᵀG)^(-1/2) of a Gaussian G by Newton–Schulz iterations (matmuls only): XLA's QR takes
    4–7 s to compile on a CPU, more than a small training run. Columns (or rows) orthonormal to ~1e-6."""

    def init(key, shape, dtype=jnp.float32):
        n_in, n_out = shape
        g = jax.random.normal(key, (max(n_in, n_out), min(n_in, n_out)), jnp.float32)
        x = g / jnp.linalg.norm(g)  # singular values in (0, 1]: the iteration converges
        x = jax.lax.fori_loop(0, iters, lambda _, x: 1.5 * x - 0.5 * x @ (x.T @ x), x)
        return (scale * (x if n_in >= n_out else x.T)).astype(dtype)

    return init


class ActorCritic(nn.Module):
    """PureJaxRL's discrete actor-critic: separate 2-layer MLPs, orthogonal init (√2 hidden, 0.01 policy head,
    1 value head), zero biases. obs (..., d) -> (logits (..., n_actions), value (...))."""

    n_actions: int
    hidden: int = 64
    activation: str = "tanh"

    @nn.compact
    def __call__(self, x):
        act = nn.tanh if self.activation == "tanh" else nn.relu
        dense = lambda n, s: nn.Dense(n, kernel_init=orthogonal(s), bias_init=constant(0.0))  # noqa: E731
        a = act(dense(self.hidden, math.sqrt(2))(x))
        a = act(dense(self.hidden, math.sqrt(2))(a))
        logits = dense(self.n_actions, 0.01)(a)
        c = act(dense(self.hidden, math.sqrt(2))(x))
        c = act(dense(self.hidden, math.sqrt(2))(c))
        return logits, jnp.squeeze(dense(1, 1.0)(c), axis=-1)


def log_prob(logits: jax.Array, action: jax.Array) -> jax.Array:
    return jnp.take_along_axis(jax.nn.log_softmax(logits), action[..., None], axis=-1)[..., 0]


def entropy(logits: jax.Array) -> jax.Array:
    logp = jax.nn.log_softmax(logits)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


# ----------------------------------------------------------------------------------------------- GAE and loss
@struct.dataclass
class Transition:
    """One rollout step of every environment: leaves (n_envs, ...), stacked (n_steps, n_envs, ...) by the scan."""

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array  # s' of the episode that ran (a truncated episode's value bootstraps on it)


def gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalised advantage estimation over time-major arrays (T, N): rewards, values V(s_t), dones (the episode
    ended at step t: no bootstrap across it), last_value V(s_T) (N,). Returns (advantages, value targets) (T, N)."""

    def body(carry, x):
        adv, next_value = carry
        r, v, d = x
        delta = r + gamma * next_value * (1.0 - d) - v
        adv = delta + gamma * lam * (1.0 - d) * adv
        return (adv, v), adv

    _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True)
    return adv, adv + values


def ppo_loss(params, apply_fn, batch: Transition, adv, targets, c: PPOConfig):
    """The clipped surrogate, the clipped value loss and the entropy bonus of one minibatch (PureJaxRL's)."""
    logits, value = apply_fn(params, batch.obs)
    v_clipped = batch.value + jnp.clip(value - batch.value, -c.clip_eps, c.clip_eps)
    v_loss = 0.5 * jnp.maximum((value - targets) ** 2, (v_clipped - targets) ** 2).mean()
    ratio = jnp.exp(log_prob(logits, batch.action) - batch.log_prob)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - c.clip_eps, 1.0 + c.clip_eps) * adv).mean()
    ent = entropy(logits).mean()
    return pg + c.vf_coef * v_loss - c.ent_coef * ent, (v_loss, pg, ent)


def count_bonus(counts: jax.Array, cells: jax.Array, beta: float) -> tuple[jax.Array, jax.Array]:
    """Visit counts (C,) int32 after the visits of `cells` (N,) int32 (repeats counted), and each visit's bonus
    β / √N(cell) with N after this step's visits: (counts, bonus (N,) float32)."""
    counts = counts.at[cells].add(1)
    return counts, beta / jnp.sqrt(counts[cells].astype(jnp.float32))


# ----------------------------------------------------------------------------------------------- training
@struct.dataclass
class Runner:
    """One seed's training state."""

    params: Any
    opt_state: Any
    env_state: Any  # (n_envs, ...) environment states
    obs: jax.Array  # (n_envs, d)
    ep_len: jax.Array  # (n_envs,) int32 steps of each environment's running episode
    key: jax.Array
    updates: jax.Array  # () int32 updates done
    counts: jax.Array  # (cells,) int32 visits for the count bonus ((1,) unused when it is off)


def make_train(c: PPOConfig, env, env_params, total_updates: int):
    """(init, update) for one seed: init(key) -> Runner; update(runner) -> (runner, metrics) is one PPO update
    (n_envs × n_steps environment steps). The learning rate anneals linearly over `total_updates`. metrics: mean
    reward per step, episodes ended, summed steps of the ended episodes, successes, losses."""
    check_int("make_train", "total_updates", total_updates, lo=1)
    n_actions = env.action_space(env_params).n
    net = ActorCritic(n_actions, c.hidden, c.activation)
    grad_steps = total_updates * c.update_epochs * c.n_minibatches
    lr = optax.linear_schedule(c.lr, 0.0, grad_steps) if c.anneal_lr else c.lr
    tx = optax.chain(optax.clip_by_global_norm(c.max_grad_norm), optax.adam(lr, eps=1e-5))
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    bonus_on = c.count_bonus > 0
    if bonus_on and not hasattr(env, "count_cell"):
        raise ValueError(f"PPOConfig.count_bonus > 0 needs an environment with count_cell(obs, bins) and "
                         f"n_count_cells(bins); {type(env).__name__} has none")
    n_cells = env.n_count_cells(c.count_bins) if bonus_on else 1

    def init(key: jax.Array) -> Runner:
        k_net, k_env, key = jax.random.split(key, 3)
        obs, env_state = v_reset(jax.random.split(k_env, c.n_envs), env_params)
        params = net.init(k_net, obs[0])
        return Runner(params, tx.init(params), env_state, obs, jnp.zeros((c.n_envs,), jnp.int32), key,
                      jnp.zeros((), jnp.int32), jnp.zeros((n_cells,), jnp.int32))

    def env_step(carry, _):
        r: Runner = carry
        key, k_act, k_env = jax.random.split(r.key, 3)
        logits, value = net.apply(r.params, r.obs)
        action = jax.random.categorical(k_act, logits).astype(jnp.int32)
        obs, env_state, reward, term, trunc, info = v_step(jax.random.split(k_env, c.n_envs), r.env_state, action,
                                                           env_params)
        reward, counts = reward.astype(jnp.float32), r.counts
        if bonus_on:  # the cell of s' under the task that ran
            cells = jax.vmap(lambda o: env.count_cell(o, c.count_bins))(info["final_observation"])
            counts, bonus = count_bonus(counts, cells, c.count_bonus)
            reward = reward + bonus
        tr = Transition(r.obs, action, log_prob(logits, action), value, reward, term, trunc,
                        info["final_observation"])
        ep_len = r.ep_len + 1
        ended = term | trunc
        ep = (ended.sum(), jnp.where(ended, ep_len, 0).sum(), term.sum())
        return r.replace(env_state=env_state, obs=obs, ep_len=jnp.where(ended, 0, ep_len), key=key,
                         counts=counts), (tr, ep)

    def update(r: Runner):
        r, (traj, (n_ended, ended_steps, n_solved)) = jax.lax.scan(env_step, r, None, c.n_steps)
        # A truncated episode is not over for the value: its last reward gets γ V(s') of the task that ran, and the
        # episode boundary cuts the GAE chain (the next observation belongs to another episode).
        _, v_final = net.apply(r.params, traj.final_obs)
        boot = traj.truncated & ~traj.terminated
        rewards = traj.reward + jnp.where(boot, c.gamma * v_final, 0.0)
        dones = (traj.terminated | traj.truncated).astype(jnp.float32)
        _, last_value = net.apply(r.params, r.obs)
        adv, targets = gae(rewards, traj.value, dones, last_value, c.gamma, c.gae_lambda)

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            flat = jax.tree.map(lambda x: x.reshape((c.batch_size,) + x.shape[2:]), (traj, adv, targets))
            perm = jax.random.permutation(k_perm, c.batch_size)
            mbs = jax.tree.map(lambda x: x[perm].reshape((c.n_minibatches, -1) + x.shape[1:]), flat)

            def minibatch(carry, mb):
                params, opt_state = carry
                batch, a, t = mb
                (loss, aux), grads = jax.value_and_grad(ppo_loss, has_aux=True)(params, net.apply, batch, a, t, c)
                updates, opt_state = tx.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), (loss, *aux)

            (params, opt_state), losses = jax.lax.scan(minibatch, (params, opt_state), mbs)
            return (params, opt_state, key), losses

        key, k_upd = jax.random.split(r.key)
        (params, opt_state, _), losses = jax.lax.scan(epoch, (r.params, r.opt_state, k_upd), None, c.update_epochs)
        loss, v_loss, pg, ent = (x.mean() for x in losses)
        metrics = {"reward": traj.reward.mean(), "episodes": n_ended.sum(), "episode_steps": ended_steps.sum(),
                   "solved": n_solved.sum(), "loss": loss, "value_loss": v_loss, "policy_loss": pg, "entropy": ent}
        return r.replace(params=params, opt_state=opt_state, key=key, updates=r.updates + 1), metrics

    return init, update


def train(c: PPOConfig, env, env_params, seeds: Sequence[int], total_steps: int, chunk_updates: int = 50,
          progress: bool = True, checkpoint: str | os.PathLike | None = None, signature: Any = None,
          checkpoint_every_s: float = 60.0) -> tuple[Runner, dict[str, np.ndarray]]:
    """PPO for every seed (vmapped) for `total_steps` environment steps per seed, rounded down to whole updates
    (n_envs × n_steps each). The updates run in jitted chunks of `chunk_updates` (a progress line between
    chunks). Returns the runners (leaves with a leading seed axis) and the metrics (n_seeds, n_updates) plus
    "timings" (compile_s, run_s, env_steps_per_s after the first chunk, counting every seed's steps).

    checkpoint: a file that holds the runners and the metrics so far, written after a chunk when
    `checkpoint_every_s` have passed since the last write, and read at the start: an interrupted run goes on from
    its last write and ends with the same result as an uninterrupted one (the chunks are deterministic). Its
    signature is (the config, the seeds, the total steps, the chunk size, `signature`); another run's file raises
    FileFormatError. The file is left in place; delete it when the results are saved."""
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and non-empty, got {seeds}")
    check_int("train", "total_steps", total_steps, lo=c.batch_size)
    check_int("train", "chunk_updates", chunk_updates, lo=1)
    n_updates = total_steps // c.batch_size
    init, update = make_train(c, env, env_params, n_updates)

    def chunk(runners, n: int):
        return jax.lax.scan(lambda r, _: jax.vmap(update)(r), runners, None, n)

    run = jax.jit(chunk, static_argnums=1, donate_argnums=0)
    t0 = time.perf_counter()
    runners = jax.jit(jax.vmap(init))(jnp.stack([jax.random.PRNGKey(s) for s in seeds]))
    parts, done, t_first, t_after, steps_after = [], 0, None, 0.0, 0
    sig = {"ppo": to_dict(c), "seeds": seeds, "n_updates": n_updates, "chunk_updates": int(chunk_updates),
           "env": type(env).__name__, "extra": signature}
    if checkpoint is not None and Path(checkpoint).exists():
        state, runners = files.read_checkpoint(checkpoint, sig, runners)
        done, parts = int(state["done"]), [state["metrics"]]
        t_after, steps_after = float(state["t_after"]), int(state["steps_after"])
        t_first = float(state["t_first"])
        if progress:
            print(f"  ppo: resumed from {checkpoint} at {done}/{n_updates} updates", flush=True)
    t_saved, compiled = time.perf_counter(), False
    while done < n_updates:
        n = min(chunk_updates, n_updates - done)
        t1 = time.perf_counter()
        runners, m = run(runners, n)
        m = jax.device_get(m)
        dt = time.perf_counter() - t1
        if not compiled:  # this process's first chunk holds the compile
            compiled, t_first = True, dt if t_first is None else t_first
        else:
            t_after, steps_after = t_after + dt, steps_after + n * c.batch_size * len(seeds)
        parts.append(m)
        done += n
        if checkpoint is not None and done < n_updates and time.perf_counter() - t_saved >= checkpoint_every_s:
            parts = [{k: np.concatenate([np.asarray(p[k]) for p in parts], axis=0) for k in parts[0]}]
            files.write_checkpoint(checkpoint, sig, {"done": done, "metrics": parts[0], "t_first": t_first,
                                                     "t_after": t_after, "steps_after": steps_after}, runners)
            t_saved = time.perf_counter()
        if progress:
            ep = max(int(np.sum(m["episodes"])), 1)
            print(f"  ppo {done}/{n_updates} updates ({done * c.batch_size:,} steps per seed): reward/step "
                  f"{float(np.mean(m['reward'])):.3f}, {int(np.sum(m['episodes']))} episodes, "
                  f"{float(np.sum(m['episode_steps'])) / ep:.0f} steps each, solved "
                  f"{float(np.sum(m['solved'])) / ep:.2f}, {dt:.1f} s", flush=True)
    metrics = {k: np.concatenate([np.asarray(p[k]) for p in parts], axis=0).T for k in parts[0]}  # (seeds, updates)
    timings = {"total_s": time.perf_counter() - t0, "first_chunk_s": t_first,
               "env_steps_per_s": steps_after / t_after if steps_after else float("nan"),
               "n_updates": n_updates, "env_steps_per_seed": n_updates * c.batch_size}
    metrics["timings"] = timings
    return runners, metrics
