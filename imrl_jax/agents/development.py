"""The developmental period on the multi-valley (paper §3.1, §4.1.2): an intrinsically motivated agent that starts
with only the exploration option, grows an IFIGE graph, discovers skills with OGAHC every 5 000 steps, and chooses
between exploring and practising skills by novelty or prediction error.

The loop (`run_development`, one process; `imrl_jax.runtime.development.develop` splits the seeds over
processes and caches finished runs):

    carry  = init_agent(keys)                          pytree with a leading seed axis (device)
    graphs = [IFIGE(...) for each seed]                host objects
    for chunk:                                         host loop, one line of progress per chunk
        carry, log = run_chunk(carry, tables)          jit(vmap(lax.scan(agent_step)))
        graphs[seed].update(log transitions)           IFIGE on the chunk, in order
        if discovery is due: OGAHC -> skills -> new SkillTable, fresh option slots re-initialised
        metrics.append(log reduced on device)

One agent step, for one seed (all of it inside the scan):
  1. if the last option ended: choose an option ε-greedily among those available at s (top-level CMAC);
  2. the option acts: exploration uniformly at random, a skill ε-greedily on its own CMAC;
  3. the domain steps; the option's outcome and termination are read off the skill table's clusters;
  4. a skill learns from its pseudo-reward (one-step Q-learning, lr 1);
  5. the motivation gives the intrinsic reward of (s, o, s') and stores the transition;
  6. the top level accumulates the option's discounted intrinsic return and, when the option ends, makes an SMDP
     Q-learning update of Q(s_start, o).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy.spatial import cKDTree

from imrl_jax import files
from imrl_jax.agents.protocol import check_qlearning
from imrl_jax.config import (
    ConfigTypeError,
    check_bool,
    check_choice,
    check_int,
    check_ints,
    check_range,
    from_dict,
    to_dict,
)
from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.graph.ifige import IFIGE, IFIGEConfig
from imrl_jax.graph.ogahc import LINKAGES, Partition, ogahc
from imrl_jax.graph.ogahc import _check_psi as check_psi
from imrl_jax.graph.ogahc import skills as ogahc_skills
from imrl_jax.learn import cmac, options, qlearning, traces
from imrl_jax.learn.options import OptionConfig, SkillTable
from imrl_jax.learn.qlearning import QLearningConfig, SMDPReturn
from imrl_jax.motivation import base as motivation_base
from imrl_jax.motivation.novelty import NoveltyConfig
from imrl_jax.motivation.prediction_error import PredictionErrorConfig

log = logging.getLogger(__name__)

# Metric names with a (seed, window) layout in Results.metrics.
WINDOW_METRICS = (
    "success_ratio",
    "n_successes",
    "n_failures",
    "explore_share",
    "explore_time_share",
    "n_choices",
    "intrinsic_reward",
)
CHUNK_METRICS = ("n_nodes", "n_clusters", "n_skills", "n_installed")  # n_installed: slots given a new skill


@dataclasses.dataclass(frozen=True)
class OGAHCConfig:
    """Skill discovery by OGAHC (paper §4.1.2)."""

    linkage: str = "random_walk"  # §3.2.2: random-walk crossing probability for the multi-valley
    psi: float | None = None  # §4.1.2: ψ = −0.075; None = the linkage's default in imrl_jax.graph.ogahc
    period: int = 5_000  # §4.1.2: skill discovery every 5 000 steps
    min_cluster_size: int = 40  # [D] 40 rather than 20: more robust (docs/ogahc.md study)
    absorb_fragments: bool = True  # [D] skills see fragment nodes as part of the nearest established cluster

    def __post_init__(self):
        name = "OGAHCConfig"
        check_choice(name, "linkage", self.linkage, LINKAGES)
        check_range(name, "psi", self.psi, allow_none=True)
        if self.psi is not None:
            try:
                check_psi(self.linkage, self.psi)
            except ValueError as e:
                raise ValueError(f"{name}.psi: {e}") from None
        check_int(name, "period", self.period, lo=1)
        check_int(name, "min_cluster_size", self.min_cluster_size, lo=1)
        check_bool(name, "absorb_fragments", self.absorb_fragments)


@dataclasses.dataclass(frozen=True)
class DevelopmentConfig:
    """The developmental period; defaults are the paper's multi-valley values (docs/learn.md)."""

    total_steps: int = 150_000  # §4.1.2 / Fig. 5: 1.5·10⁵ developmental steps
    motivation: str = "novelty"  # §3.3: "novelty" or "prediction_error"
    n_valleys: int = 2  # §4.1.1: 2 × 2 valleys
    chunk_steps: int = 5_000  # steps per jitted chunk; must divide ogahc.period
    window: int = 1_000  # steps per metric window (must divide chunk_steps)
    top_resolutions: tuple[int, ...] = (5, 5, 3, 3)  # §4.1.2: top-level policy 5²·3² tiles
    top_init_value: float = 0.0  # §4.1.2: top-level values initialised to 0
    capacity_nodes: int = 1024  # static node capacity of the skill table / IFIGE graph
    capacity_options: int = 32  # static option slots (slot 0 = exploration)
    snapshot_steps: tuple[int, ...] = (10_000, 30_000, 50_000, 100_000, 150_000)  # for the task phase
    graph_steps: tuple[int, ...] = (20_000, 30_000, 50_000)  # graphs kept for Fig. 4
    options: OptionConfig = dataclasses.field(default_factory=OptionConfig)
    qlearning: QLearningConfig = dataclasses.field(default_factory=QLearningConfig)
    novelty: NoveltyConfig = dataclasses.field(default_factory=NoveltyConfig)
    prediction_error: PredictionErrorConfig = dataclasses.field(default_factory=PredictionErrorConfig)
    ifige: IFIGEConfig = dataclasses.field(default_factory=IFIGEConfig)
    ogahc: OGAHCConfig = dataclasses.field(default_factory=OGAHCConfig)

    def __post_init__(self):
        name = "DevelopmentConfig"
        nested = {"options": OptionConfig, "qlearning": QLearningConfig, "novelty": NoveltyConfig,
                  "prediction_error": PredictionErrorConfig, "ifige": IFIGEConfig, "ogahc": OGAHCConfig}
        for f, cls in nested.items():
            if not isinstance(getattr(self, f), cls):
                raise ConfigTypeError(f"{name}.{f} must be a {cls.__name__}, got {type(getattr(self, f)).__name__}")
        if not isinstance(self.motivation, str):
            raise ConfigTypeError(f"{name}.motivation must be a string, got {self.motivation!r}")
        motivation_base.get(self.motivation)  # raises for an unknown name
        check_qlearning(self.qlearning, name)  # Python numbers in range (the leaves' own check lets arrays pass)
        for f in ("total_steps", "chunk_steps", "window", "capacity_nodes", "capacity_options", "n_valleys"):
            check_int(name, f, getattr(self, f), lo=1)
        check_ints(name, "top_resolutions", self.top_resolutions, lo=1, length=MultiValley.obs_dim)
        if len(self.options.resolutions) != MultiValley.obs_dim:
            raise ValueError(f"{name}.options.resolutions must hold {MultiValley.obs_dim} integers >= 1 (one per "
                             f"state dimension), got {self.options.resolutions!r}")
        check_range(name, "top_init_value", self.top_init_value)
        if self.total_steps % self.chunk_steps:
            raise ValueError(f"{name}.total_steps={self.total_steps} must be a multiple of chunk_steps="
                             f"{self.chunk_steps}")
        if self.ogahc.period % self.chunk_steps:
            raise ValueError(
                f"{name}.chunk_steps={self.chunk_steps} must divide the discovery period ogahc.period="
                f"{self.ogahc.period} so that options only change between chunks"
            )
        if self.chunk_steps % self.window:
            raise ValueError(f"{name}.window={self.window} must divide chunk_steps={self.chunk_steps}")
        for f in ("snapshot_steps", "graph_steps"):
            steps = getattr(self, f)
            if not isinstance(steps, tuple | list):
                raise ConfigTypeError(f"{name}.{f} must be a tuple of steps, got {steps!r}")
            for i, s in enumerate(steps):
                check_int(name, f"{f}[{i}]", s, lo=1)
            bad = [s for s in steps if s % self.chunk_steps or s > self.total_steps]
            if bad:
                raise ValueError(
                    f"{name}.{f} must hold multiples of chunk_steps={self.chunk_steps} in (0, total_steps="
                    f"{self.total_steps}] (what is written happens between chunks), got {bad} in {tuple(steps)!r}; "
                    f"DevelopmentConfig.for_steps({self.total_steps}, ...) keeps the default steps that fit"
                )
        if self.capacity_options < 2:
            raise ValueError(f"{name}.capacity_options must be >= 2 (slot 0 is the exploration option), got "
                             f"{self.capacity_options}")
        try:
            options.trace_length(self.options, self.qlearning.gamma)  # λγ < 1: the trace must decay
        except ValueError as e:
            raise ValueError(f"{name}.options: {e}") from None

    @staticmethod
    def for_steps(total_steps: int, **kwargs) -> DevelopmentConfig:
        """A config of `total_steps` steps whose default snapshot and graph steps are kept where they fall within
        the run (for runs shorter than the default 150 000 steps); other fields as given in `kwargs`."""
        defaults = {f.name: f.default for f in dataclasses.fields(DevelopmentConfig)}
        for f in ("snapshot_steps", "graph_steps"):
            if f not in kwargs and isinstance(total_steps, int):
                kwargs[f] = tuple(s for s in defaults[f] if s <= total_steps)
        return DevelopmentConfig(total_steps=total_steps, **kwargs)

    @property
    def motivation_config(self):
        return self.novelty if self.motivation == "novelty" else self.prediction_error

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> DevelopmentConfig:
        return from_dict(DevelopmentConfig, data)


# ----------------------------------------------------------------------------------------------- device state
@struct.dataclass
class AgentState:
    """Everything one seed carries through the scan (stack along a leading axis for many seeds)."""

    env_state: EnvState
    s: jax.Array  # (d,) scaled current state
    cluster: jax.Array  # () int32 cluster of NN(s) in the skill table (−1 before the first discovery)
    option: jax.Array  # () int32 running option slot
    need_choice: jax.Array  # () bool, the running option has ended: choose at the next step
    s_start: jax.Array  # (d,) state where the running option was chosen
    smdp: SMDPReturn  # discounted intrinsic return of the running option
    option_cmac: cmac.CMACParams  # offsets of the option codings (one per slot)
    option_w: jax.Array  # (O, n_actions, tilings, tiles)
    top_cmac: cmac.CMACParams  # offsets of the top-level coding
    top_w: jax.Array  # (1, O, tilings, tiles)
    memory: Any  # the motivation's per-option memories
    key: jax.Array
    steps: jax.Array  # () int32 agent steps so far
    trace: traces.Trace | None = None  # the running skill's eligibility trace, only with options.trace_lambda > 0


@struct.dataclass
class StepLog:
    """Per-step record returned by the scan (transitions for IFIGE and flags for the metrics)."""

    s: jax.Array  # (d,)
    action: jax.Array  # () int32
    s_next: jax.Array  # (d,)
    chose: jax.Array  # () bool, an option was chosen at this step
    option: jax.Array  # () int32 option executed at this step
    outcome: jax.Array  # () int32 RUNNING / SUCCESS / FAILURE
    intrinsic: jax.Array  # () float32


class DevelopmentAgent:
    """The device side of the developmental agent for one config; all methods are pure."""

    def __init__(self, config: DevelopmentConfig):
        self.config = config
        self.env = MultiValley(config.n_valleys)
        self.params: EnvParams = self.env.default_params
        self.bounds = self.env.bounds
        self.mechanism = motivation_base.get(config.motivation)
        self.dim = self.env.obs_dim
        self._chunk = jax.jit(jax.vmap(self._scan_chunk, in_axes=(0, 0)))
        self._reset_slots = jax.jit(jax.vmap(self._reset_option_slots, in_axes=(0, 0)))

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array) -> AgentState:
        c = self.config
        k_opt, k_top, k_env, k_run = jax.random.split(key, 4)
        o = c.capacity_options
        option_cmac = cmac.make(k_opt, c.options.resolutions, c.options.n_tilings, n_codings=o)
        top_cmac = cmac.make(k_top, c.top_resolutions, c.options.n_tilings, n_codings=1)
        _, env_state = self.env.reset(k_env, self.params, -1)
        s = scale(self.env.get_obs(env_state), self.bounds)
        return AgentState(
            env_state=env_state,
            s=s,
            cluster=jnp.asarray(-1, jnp.int32),
            option=jnp.asarray(options.EXPLORATION, jnp.int32),
            need_choice=jnp.asarray(True),
            s_start=s,
            smdp=qlearning.smdp_start(),
            option_cmac=option_cmac,
            option_w=cmac.init_weights(option_cmac, self.env.n_actions, c.options.init_value),
            top_cmac=top_cmac,
            top_w=cmac.init_weights(top_cmac, o, c.top_init_value),
            memory=self.mechanism.init(o, self.dim, c.motivation_config),
            key=k_run,
            steps=jnp.asarray(0, jnp.int32),
            trace=None if c.options.trace_lambda <= 0 else traces.empty(
                options.trace_length(c.options, c.qlearning.gamma), c.options.n_tilings),
        )

    def init_batch(self, seeds: Sequence[int]) -> AgentState:
        keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
        return jax.vmap(self.init)(keys)

    # ------------------------------------------------------------------ one step
    def agent_step(self, st: AgentState, table: SkillTable) -> tuple[AgentState, StepLog]:
        c = self.config
        q = c.qlearning
        k_next, k_u, k_mem = jax.random.split(st.key, 3)
        # All of this step's uniform variates in one call (each call is a loop of its own on CPU).
        n_o, n_a = c.capacity_options, self.env.n_actions
        u = jax.random.uniform(k_u, (n_o + n_a + 4,))
        u_choice, u_eps, u_rand, u_beta = u[: n_o + 1], u[n_o + 1 : n_o + n_a + 2], u[-2], u[-1]

        # 1. Choose an option where the last one ended (ε-greedy among the available ones).
        avail = options.available_in_cluster(table, st.cluster)
        q_top = cmac.q_values(st.top_cmac, st.top_w, st.s, 0)
        chosen = qlearning.epsilon_greedy_u(u_choice, q_top, q.epsilon, avail)
        option = jnp.where(st.need_choice, chosen, st.option)
        s_start = jnp.where(st.need_choice, st.s, st.s_start)
        smdp = jax.tree.map(lambda a, b: jnp.where(st.need_choice, a, b), qlearning.smdp_start(), st.smdp)

        # 2. The option acts.
        is_skill = option != options.EXPLORATION
        q_opt = cmac.q_values(st.option_cmac, st.option_w, st.s, option)
        skill_action = qlearning.epsilon_greedy_u(u_eps, q_opt, q.epsilon)
        random_action = qlearning.uniform_int(u_rand, n_a)
        action = jnp.where(is_skill, skill_action, random_action)

        # 3. The domain steps.
        obs, env_state, _, _, _, _ = self.env.step(k_next, st.env_state, action, self.params)
        s_next = scale(obs, self.bounds)
        cluster_next = options.nearest_cluster(table, s_next)
        outcome = options.outcome_in_cluster(table, option, cluster_next)
        ended = options.terminates_in_cluster_u(table, option, cluster_next, u_beta, c.options.beta)

        # 4. The skill learns from its pseudo-reward (the exploration option learns nothing).
        #    With options.intra_option every skill that may start in s learns from this transition instead.
        trace = st.trace
        if c.options.intra_option:
            learners = options.skill_learners(table, st.cluster, option, True)
            option_w = options.skill_update(st.option_cmac, st.option_w, table, st.s, action, s_next, cluster_next,
                                            learners, c.options, options.discount(c.options, q.gamma), q.lr)
        else:
            r_o = options.pseudo_reward(outcome, c.options.step_reward, c.options.failure_reward)
            q_opt_next = cmac.q_values(st.option_cmac, st.option_w, s_next, option)
            gamma_o = options.discount(c.options, q.gamma)
            y_o = qlearning.one_step_target(r_o, q_opt_next, ended, gamma_o)
            lr_o = jnp.where(is_skill, q.lr, 0.0)
            if trace is None:
                option_w = cmac.update(st.option_cmac, st.option_w, st.s, action, y_o, lr_o, option)
            else:
                trace = traces.skill_step(trace, st.option_cmac, st.s, action, option, st.need_choice, is_skill,
                                          c.options.trace_lambda * gamma_o, c.options.trace_min)
                option_w = traces.update(st.option_cmac, st.option_w, trace, y_o - q_opt[action], lr_o)

        # 5. Intrinsic reward of the transition under the executing option, then store it.
        r_i, memory = self.mechanism.observe(st.memory, option, st.s, s_next, k_mem, c.motivation_config)

        # 6. Top level: SMDP Q-learning when the option ends (the developmental period never terminates).
        smdp = qlearning.smdp_accumulate(smdp, r_i, q.gamma)
        avail_next = options.available_in_cluster(table, cluster_next)
        q_top_next = cmac.q_values(st.top_cmac, st.top_w, s_next, 0)
        y_top = qlearning.smdp_target(smdp, q_top_next, False, avail_next)
        top_w = cmac.update(st.top_cmac, st.top_w, s_start, option, y_top, jnp.where(ended, q.lr, 0.0), 0)

        new = st.replace(
            env_state=env_state,
            s=s_next,
            cluster=cluster_next,
            option=option,
            need_choice=ended,
            s_start=s_start,
            smdp=smdp,
            option_w=option_w,
            top_w=top_w,
            memory=memory,
            key=k_next,
            steps=st.steps + 1,
            trace=trace,
        )
        log = StepLog(
            s=st.s, action=action, s_next=s_next, chose=st.need_choice, option=option, outcome=outcome,
            intrinsic=r_i,
        )
        return new, log

    def _scan_chunk(self, st: AgentState, table: SkillTable):
        c = self.config
        st, log = jax.lax.scan(lambda carry, _: self.agent_step(carry, table), st, None, length=c.chunk_steps)
        return st, (log.s, log.action, log.s_next), self._reduce(log)

    def _reduce(self, log: StepLog) -> dict[str, jax.Array]:
        """Per-window sums of the step flags, reduced on device: (n_windows,) or (n_windows, O)."""
        c = self.config
        w = c.window
        n_win = c.chunk_steps // w

        def win(x):
            return x.reshape((n_win, w) + x.shape[1:]).sum(axis=1)

        onehot = jax.nn.one_hot(log.option, c.capacity_options, dtype=jnp.int32)
        success = (log.outcome == options.SUCCESS).astype(jnp.int32)
        failure = (log.outcome == options.FAILURE).astype(jnp.int32)
        chose = log.chose.astype(jnp.int32)
        explore = (log.option == options.EXPLORATION).astype(jnp.int32)
        return {
            "successes": win(onehot * success[:, None]),
            "failures": win(onehot * failure[:, None]),
            "choices": win(onehot * chose[:, None]),
            "explore_steps": win(explore),
            "intrinsic": win(log.intrinsic),
        }

    # ------------------------------------------------------------------ installing skills
    def _reset_option_slots(self, st: AgentState, fresh: jax.Array) -> AgentState:
        """Re-initialise the values and memories of option slots marked in `fresh` (O,) bool; force a new
        option choice (the skill table changed under the running option)."""
        c = self.config
        init_o = c.options.init_value / c.options.n_tilings
        init_t = c.top_init_value / c.options.n_tilings
        option_w = jnp.where(fresh[:, None, None, None], init_o, st.option_w)
        top_w = jnp.where(fresh[None, :, None, None], init_t, st.top_w)
        memory = st.memory
        for slot in range(c.capacity_options):  # static loop: a handful of masked resets, only between chunks
            reset = self.mechanism.reset_option(memory, slot)
            memory = jax.tree.map(lambda a, b, f=fresh[slot]: jnp.where(f, a, b), reset, memory)
        return st.replace(option_w=option_w, top_w=top_w, memory=memory, need_choice=jnp.ones_like(st.need_choice))

    def run_chunk(self, st: AgentState, tables: SkillTable):
        return self._chunk(st, tables)

    def reset_slots(self, st: AgentState, fresh: np.ndarray) -> AgentState:
        return self._reset_slots(st, jnp.asarray(fresh, bool))


# ----------------------------------------------------------------------------------------------- host loop
@dataclasses.dataclass
class Results:
    """What `run_development` returns. metrics[name] has shape (n_seeds, n_windows) for window metrics (steps
    at `steps`) and (n_seeds, n_chunks) for chunk metrics (steps at `chunk_steps`)."""

    config: DevelopmentConfig
    seeds: list[int]
    steps: np.ndarray
    chunk_steps: np.ndarray
    metrics: dict[str, np.ndarray]
    per_skill: dict[str, np.ndarray]  # successes/failures (n_seeds, n_windows, O) by option slot
    graphs: dict[int, list[dict[str, np.ndarray]]]  # step -> per-seed {nodes, counts, labels, valley}
    final_skills: list[list[tuple[int, int]]]
    timings: dict[str, float]
    folder: Path | None = None


def _label_valleys(env: MultiValley, nodes_scaled: np.ndarray) -> np.ndarray:
    low, high = env.bounds
    raw = low + nodes_scaled * (high - low)
    return env.valley_index(np.asarray(raw[:, :2]))  # numpy: no compile per graph size


def _graph_record(env, graph, partition) -> dict[str, np.ndarray]:
    coo = graph.counts.tocoo()
    return {
        "nodes": graph.nodes.astype(np.float32),
        "edges": np.stack([coo.row, coo.col]).astype(np.int32),
        "edge_counts": coo.data.astype(np.float32),
        "labels": (partition.labels if partition is not None else np.full(graph.n_nodes, -1)).astype(np.int32),
        "valley": _label_valleys(env, graph.nodes).astype(np.int32),
    }


def seed_sharding(n_seeds: int):
    """A function that places a pytree with a leading seed axis across the local devices (CPU devices too, see
    `jax_num_cpu_devices`), so the jitted chunk runs the seeds in parallel; identity when there is one device or
    the seeds do not divide evenly. Results do not depend on the placement."""
    devices = jax.local_devices()
    if len(devices) < 2 or n_seeds % len(devices):
        return lambda tree: tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sharding = NamedSharding(Mesh(np.asarray(devices), ("seed",)), PartitionSpec("seed"))
    return lambda tree: jax.device_put(tree, sharding)


def option_labels(partition: Partition, nodes: np.ndarray, absorb: bool = True) -> np.ndarray:
    """Cluster identity of each node (n,) as the options see it (initiation, termination, outcome).

    [D] With `absorb`, nodes of clusters that are not established (transient fragments, docs/ogahc.md) take the
    identity of their nearest node in an established cluster: otherwise a skill "fails" by stepping onto a fragment
    inside its own or its target valley, and no skill is available on a fragment. Without established clusters
    the labels are returned unchanged (there are no skills then)."""
    labels = np.asarray(partition.labels)
    est = np.isin(labels, partition.established)
    if not absorb or est.all() or not est.any():
        return labels
    _, j = cKDTree(np.asarray(nodes, np.float64)[est]).query(np.asarray(nodes, np.float64)[~est])
    out = labels.copy()
    out[~est] = labels[est][j]
    return out


def discover(
    graph, previous: Partition | None, config: DevelopmentConfig
) -> tuple[Partition, list[tuple[int, int]]]:
    """OGAHC on one seed's graph, constrained by its previous partition; returns (partition, skills)."""
    oc = config.ogahc
    partition = ogahc(
        graph, oc.linkage, psi=oc.psi, previous=previous, zeta=config.ifige.zeta,
        min_cluster_size=oc.min_cluster_size,
    )
    return partition, ogahc_skills(partition, graph)


def run_development(
    config: DevelopmentConfig,
    seeds: Sequence[int] = (0,),
    out: str | Path | None = None,
    progress: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
    checkpoint_every: int | None = 25_000,
    label: str | None = None,
) -> Results:
    """Run the developmental period for every seed (vmapped) and return its metrics.

    out: a folder for config.json, metrics.npz and the snapshots (snapshot_<step>.npz) — written atomically.
    checkpoint_every: with `out`, the whole run state is written to out/checkpoint.npz every this many steps
    (rounded to chunks; None or 0: never). A run started again on the same folder with the same config and seeds
    continues from the checkpoint and gives the same results as an uninterrupted run; the checkpoint is deleted
    when the run finishes. It is plain data (npz and JSON, `imrl_jax.files`), never a pickle.
    One process, the seeds vmapped; `imrl_jax.runtime.development.develop` splits them over processes.
    label: the progress lines' tag (default: the motivation).
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must not be empty")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {seeds}")
    tag = label or config.motivation
    c = config
    agent = DevelopmentAgent(c)
    env = agent.env
    n = len(seeds)
    n_chunks = -(-c.total_steps // c.chunk_steps)
    if n_chunks * c.chunk_steps != c.total_steps:
        raise ValueError(f"total_steps={c.total_steps} must be a multiple of chunk_steps={c.chunk_steps}")
    folder = Path(out) if out is not None else None
    if folder is not None:
        claim_folder(folder, c, seeds)  # before any work: a folder of another run is refused
    run_key = files.identity_key(files.read_identity(folder)) if folder is not None else None

    t0 = time.perf_counter()
    shard = seed_sharding(n)
    carry = shard(agent.init_batch(seeds))
    tables = shard(options.stack([SkillTable.empty(c.capacity_nodes, c.capacity_options, agent.dim)] * n))
    graphs = [
        IFIGE(agent.dim, c.ifige.alpha, c.ifige.zeta, c.ifige.n_exemplars, capacity=c.capacity_nodes,
              n_actions=env.n_actions)
        for _ in seeds
    ]
    partitions: list[Partition | None] = [None] * n
    slots: list[dict[tuple[int, int], int]] = [{} for _ in seeds]
    skill_lists: list[list[tuple[int, int]]] = [[] for _ in seeds]
    win_sums: dict[str, list[np.ndarray]] = {}
    chunk_vals: dict[str, list[list[int]]] = {k: [] for k in CHUNK_METRICS}
    graphs_kept: dict[int, list[dict[str, np.ndarray]]] = {}
    timings = {"compile_s": 0.0, "chunks_s": 0.0, "ifige_s": 0.0, "ogahc_s": 0.0}

    workers = max(1, min(n, os.cpu_count() or 1))
    start_chunk = 0
    ckpt_path = folder / CHECKPOINT_FILE if folder is not None else None
    if folder is not None and (folder / LEGACY_CHECKPOINT_FILE).exists():
        log.warning("[development %s] ignoring %s: checkpoints of this format are pickles and are never loaded",
                    tag, folder / LEGACY_CHECKPOINT_FILE)
    if ckpt_path is not None and ckpt_path.exists():
        ck, tree = files.read_checkpoint(ckpt_path, _signature(c, seeds), template={"carry": carry, "tables": tables},
                                         classes={"Partition": Partition})
        start_chunk = ck["steps_done"] // c.chunk_steps
        carry = shard(jax.tree.map(jnp.asarray, tree["carry"]))
        tables = shard(jax.tree.map(jnp.asarray, tree["tables"]))
        graphs = [IFIGE.from_arrays(d) for d in ck["graphs"]]
        partitions, slots, skill_lists = ck["partitions"], ck["slots"], ck["skill_lists"]
        win_sums, chunk_vals, graphs_kept, timings = ck["win_sums"], ck["chunk_vals"], ck["graphs_kept"], ck["timings"]
        if progress:
            log.info("[development %s] resuming %s at step %d", tag, folder, ck["steps_done"])
    for chunk in range(start_chunk, n_chunks):
        installed = np.zeros(n, int)
        tc = time.perf_counter()
        carry, (s, a, s2), sums = agent.run_chunk(carry, tables)
        jax.block_until_ready(sums)
        dt = time.perf_counter() - tc
        timings["compile_s" if chunk == start_chunk else "chunks_s"] += dt
        steps_done = (chunk + 1) * c.chunk_steps
        for k, v in jax.device_get(sums).items():
            win_sums.setdefault(k, []).append(np.asarray(v))

        ti = time.perf_counter()
        s, a, s2 = (np.asarray(x) for x in (s, a, s2))
        # One IFIGE per seed, in threads: each update is a chain of jitted calls that release the GIL
        # (measured: 1.8x on 2 cores; results are identical to running them one after another).
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(IFIGE.update, graphs, s, a, s2))
        timings["ifige_s"] += time.perf_counter() - ti

        if steps_done % c.ogahc.period == 0:
            to = time.perf_counter()
            new_tables = []
            fresh = np.zeros((n, c.capacity_options), bool)
            for i, g in enumerate(graphs):
                graph = g.transition_graph()
                if graph.n_nodes < 2:
                    new_tables.append(jax.tree.map(lambda x, i=i: x[i], tables))
                    continue
                partitions[i], skill_lists[i] = discover(graph, partitions[i], c)
                labels = option_labels(partitions[i], graph.nodes, c.ogahc.absorb_fragments)
                table, new_slots = options.build(
                    graph.nodes, labels, skill_lists[i], slots[i], c.capacity_nodes,
                    c.capacity_options,
                )
                fresh[i, options.fresh_slots(slots[i], new_slots)] = True
                slots[i] = new_slots
                new_tables.append(table)
                if steps_done in c.graph_steps:
                    graphs_kept.setdefault(steps_done, []).append(_graph_record(env, graph, partitions[i]))
            tables = shard(options.stack(new_tables))
            carry = agent.reset_slots(carry, fresh)
            installed = fresh.sum(axis=1)
            timings["ogahc_s"] += time.perf_counter() - to

        for k in CHUNK_METRICS:
            if k == "n_installed":
                chunk_vals[k].append(installed.tolist())
            elif k == "n_nodes":
                chunk_vals[k].append([g.n_nodes for g in graphs])
            elif k == "n_clusters":
                chunk_vals[k].append([p.n_clusters if p is not None else 0 for p in partitions])
            else:
                chunk_vals[k].append([len(x) for x in skill_lists])

        if folder is not None and steps_done in c.snapshot_steps:
            save_snapshot(folder / f"snapshot_{steps_done}.npz", agent, carry, tables, slots, graphs, partitions,
                          steps_done, run_key)
        if progress:
            sr = win_sums["successes"][-1][:, :, 1:].sum() / max(
                1, win_sums["successes"][-1][:, :, 1:].sum() + win_sums["failures"][-1][:, :, 1:].sum()
            )
            log.info("[development %s] step %7d/%d  nodes %6.1f  skills %4.1f  success %4.2f  (%6.1f s)", tag,
                     steps_done, c.total_steps, np.mean(chunk_vals["n_nodes"][-1]),
                     np.mean(chunk_vals["n_skills"][-1]), sr, time.perf_counter() - t0)
        if (ckpt_path is not None and checkpoint_every and steps_done < c.total_steps
                and steps_done % (-(-checkpoint_every // c.chunk_steps) * c.chunk_steps) == 0):
            files.write_checkpoint(ckpt_path, _signature(c, seeds), {
                "steps_done": steps_done, "graphs": [g.to_arrays() for g in graphs], "partitions": partitions,
                "slots": slots, "skill_lists": skill_lists, "win_sums": win_sums, "chunk_vals": chunk_vals,
                "graphs_kept": graphs_kept, "timings": timings,
            }, tree={"carry": carry, "tables": tables})
        if callback is not None:
            callback({"step": steps_done, "carry": carry, "graphs": graphs, "partitions": partitions})

    metrics, per_skill = _metrics(win_sums, chunk_vals, c.window)
    steps = np.arange(1, metrics["success_ratio"].shape[1] + 1) * c.window
    chunk_steps = np.arange(1, n_chunks + 1) * c.chunk_steps
    timings["total_s"] = time.perf_counter() - t0
    res = Results(
        config=c, seeds=seeds, steps=steps, chunk_steps=chunk_steps, metrics=metrics, per_skill=per_skill,
        graphs=graphs_kept, final_skills=skill_lists, timings=timings, folder=folder,
    )
    if folder is not None:
        save_results(res, folder)
        if ckpt_path is not None and ckpt_path.exists():
            ckpt_path.unlink()
    return res


def chunk_rate(res: Results) -> float:
    """Agent steps/s of the jitted chunks after the first (which compiles), summed over the seeds — and over the
    parts of a run split across processes, which run side by side."""
    steps = res.config.total_steps - res.config.chunk_steps
    parts = res.timings.get("parts", [{**res.timings, "n_seeds": len(res.seeds)}])
    return float(sum(p["n_seeds"] * steps / p["chunks_s"] if p["chunks_s"] > 0 else np.nan for p in parts))


CHECKPOINT_FILE = "checkpoint.npz"
LEGACY_CHECKPOINT_FILE = "checkpoint.pkl"  # written by earlier versions; never read


def _signature(config: DevelopmentConfig, seeds: list[int]) -> dict[str, Any]:
    """What a checkpoint must match to be resumed: the config and the seeds."""
    return {"config": config.to_dict(), "seeds": list(seeds)}


RUN_KIND = "development"


def run_identity(config: DevelopmentConfig, seeds: Sequence[int]) -> files.RunIdentity:
    """The identity of a development results folder (its run.json): the config and the seeds."""
    return files.RunIdentity(RUN_KIND, config, seeds)


def claim_folder(folder: str | Path, config: DevelopmentConfig, seeds: Sequence[int]) -> bool:
    """Make `folder` the results folder of (config, seeds) before the run (`files.claim`): refused where it is not
    writable or holds another run, or holds snapshots of a run it does not name. Returns True where the run is
    finished there."""
    folder = Path(folder)
    ident = run_identity(config, seeds)
    if (folder.is_dir() and files.read_identity(folder) is None and not (folder / files.CONFIG_FILE).exists()
            and not (folder / CHECKPOINT_FILE).exists() and any(folder.glob("snapshot_*.npz"))):
        raise files.FileFormatError(f"{folder} holds snapshots of a run that it does not name (no "
                                    f"{files.IDENTITY_FILE}, {files.CONFIG_FILE} or checkpoint); {files.FIX_FOLDER}")
    return files.claim(folder, ident)


def _metrics(win_sums, chunk_vals, window: int):
    cat = {k: np.concatenate(v, axis=1) for k, v in win_sums.items()}  # (S, W, ...) per chunk -> all windows
    succ, fail, choices = cat["successes"], cat["failures"], cat["choices"]
    ns, nf = succ[:, :, 1:].sum(-1), fail[:, :, 1:].sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        success_ratio = np.where(ns + nf > 0, ns / np.maximum(ns + nf, 1), np.nan)
        n_choices = choices.sum(-1)
        explore_share = np.where(n_choices > 0, choices[:, :, 0] / np.maximum(n_choices, 1), np.nan)
    metrics = {
        "success_ratio": success_ratio,
        "n_successes": ns,
        "n_failures": nf,
        "explore_share": explore_share,
        "n_choices": n_choices,
        "intrinsic_reward": cat["intrinsic"],
    }
    metrics["explore_time_share"] = cat["explore_steps"] / window
    for k, v in chunk_vals.items():
        metrics[k] = np.asarray(v).T  # (S, n_chunks)
    per_skill = {"successes": succ, "failures": fail, "choices": choices}
    return metrics, per_skill


def save_results(res: Results, folder: Path) -> None:
    """Write config.json and metrics.npz (last) of a run into `folder`, which must be this run's or hold no run
    (`files.ensure_identity`: its run.json is written first where it has none)."""
    folder = Path(folder)
    ident = run_identity(res.config, res.seeds)
    key = files.ensure_identity(folder, ident)
    files.write_json(folder / files.CONFIG_FILE, {
        "config": res.config.to_dict(), "seeds": res.seeds, "timings": res.timings,
        "final_skills": [[list(p) for p in sk] for sk in res.final_skills], "run": files.run_info(),
        files.RUN_KEY: key,
    })
    arrays = {f"metric/{k}": v for k, v in res.metrics.items()}
    arrays.update({f"per_skill/{k}": v for k, v in res.per_skill.items()})
    arrays["steps"] = res.steps
    arrays["chunk_steps"] = res.chunk_steps
    arrays[files.RUN_KEY] = np.asarray(key)
    for step, recs in res.graphs.items():
        for i, rec in enumerate(recs):
            for k, v in rec.items():
                arrays[f"graph/{step}/{i}/{k}"] = v
    files.write_npz(folder / files.METRICS_FILE, arrays)


def save_snapshot(path, agent, carry, tables, slots, graphs, partitions, step: int | None = None,
                  run: str | None = None) -> None:
    """The agent at one step (for the task phase): skill tables, option and top-level values, CMAC offsets, slot
    map, graphs and partitions — plain arrays with a leading seed axis where they have one (`files.Snapshot`)."""
    arrays: dict[str, np.ndarray] = {}
    host = jax.device_get({
        "option_w": carry.option_w, "option_offsets": carry.option_cmac.offsets,
        "top_w": carry.top_w, "top_offsets": carry.top_cmac.offsets,
    })
    arrays.update({k: np.asarray(v) for k, v in host.items()})
    for k, v in jax.device_get(tables.__dict__).items():
        arrays[f"table/{k}"] = np.asarray(v)
    for i, (g, p, sl) in enumerate(zip(graphs, partitions, slots, strict=True)):
        for k, v in g.to_arrays().items():
            arrays[f"ifige/{i}/{k}"] = v
        if p is not None:
            arrays[f"labels/{i}"] = np.asarray(p.labels)
        arrays[f"slots/{i}"] = np.asarray([[a, b, s] for (a, b), s in sl.items()], np.int32).reshape(-1, 3)
    arrays["n_seeds"] = np.asarray(len(graphs))
    files.save_snapshot(path, arrays, step, run)


def load_results(folder: str | Path, identity: files.RunIdentity | None = None) -> Results:
    """Read a results folder written by `run_development` (plain JSON and npz). Its files must agree with each
    other and with the run they name (`files.verify_results`), and with `identity` where given (`run_identity`):
    else FileFormatError names the file and what differs."""
    folder = Path(folder)
    meta = files.read_json(folder / files.CONFIG_FILE)
    arrays = files.read_npz(folder / files.METRICS_FILE)
    try:
        config, seeds = DevelopmentConfig.from_dict(meta["config"]), [int(s) for s in meta["seeds"]]
    except (KeyError, TypeError, ValueError) as e:
        raise files.FileFormatError(f"{folder / files.CONFIG_FILE}: no development config and seeds ({e}); "
                                    f"{files.FIX_FOLDER}") from None
    files.verify_results(folder, meta, arrays, identity, run_identity(config, seeds))
    _check_metric_shapes(folder / files.METRICS_FILE, arrays, config, len(seeds))
    metrics = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("metric/")}
    per_skill = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("per_skill/")}
    graphs: dict[int, list[dict[str, np.ndarray]]] = {}
    for k, v in arrays.items():
        if k.startswith("graph/"):
            _, step, i, name = k.split("/")
            recs = graphs.setdefault(int(step), [])
            while len(recs) <= int(i):
                recs.append({})
            recs[int(i)][name] = v
    return Results(
        config=config, seeds=seeds, steps=arrays["steps"],
        chunk_steps=arrays["chunk_steps"], metrics=metrics, per_skill=per_skill, graphs=graphs,
        final_skills=[[tuple(p) for p in sk] for sk in meta["final_skills"]], timings=meta["timings"],
        folder=folder,
    )


def _check_metric_shapes(path: Path, arrays: dict[str, np.ndarray], config: DevelopmentConfig, n_seeds: int) -> None:
    """Refuse a metrics file whose arrays do not have the shapes of its run (another run's file, or a damaged one)."""
    n_win, n_chunks = config.total_steps // config.window, config.total_steps // config.chunk_steps
    for key, shape in (("steps", (n_win,)), ("chunk_steps", (n_chunks,))):
        if key not in arrays:
            raise files.FileFormatError(f"{path}: no {key!r} entry; {files.FIX_FOLDER}")
        files.check_shape(path, key, arrays[key], shape)
    for name in WINDOW_METRICS:
        if f"metric/{name}" in arrays:
            files.check_shape(path, f"metric/{name}", arrays[f"metric/{name}"], (n_seeds, n_win))
    for name in CHUNK_METRICS:
        if f"metric/{name}" in arrays:
            files.check_shape(path, f"metric/{name}", arrays[f"metric/{name}"], (n_seeds, n_chunks))
    for k, v in arrays.items():
        if k.startswith("per_skill/"):
            files.check_shape(path, k, v, (n_seeds, n_win, config.capacity_options))
