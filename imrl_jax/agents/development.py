"""The developmental period on the multi-valley (paper §3.1, §4.1.2): an intrinsically motivated agent that starts
with only the exploration option, grows an IFIGE graph, discovers skills with OGAHC every 5 000 steps, and chooses
between exploring and practising skills by novelty, prediction error or competence progress.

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
  5. the motivation gives the intrinsic reward of (s, o, s') and stores the transition (and the option's ending);
  6. the top level accumulates the option's discounted intrinsic return and, when the option ends, makes an SMDP
     Q-learning update of Q(s_start, o).
"""

from __future__ import annotations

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
from imrl_jax.agents.development_config import DevelopmentConfig, OGAHCConfig
from imrl_jax.agents.development_results import (
    CHECKPOINT_FILE,
    CHUNK_METRICS,
    LEGACY_CHECKPOINT_FILE,
    Results,
    _graph_record,
    _metrics,
    _signature,
    chunk_rate,
    claim_folder,
    load_results,
    run_identity,
    save_results,
    save_snapshot,
)
from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.graph.ifige import IFIGE
from imrl_jax.graph.ogahc import Partition, ogahc
from imrl_jax.graph.transition_graph import action_balanced
from imrl_jax.learn import cmac, options, qlearning, traces
from imrl_jax.learn.options import SkillTable
from imrl_jax.learn.qlearning import SMDPReturn
from imrl_jax.motivation import base as motivation_base

# The developmental period's API in one place (its configs and files live in development_config and
# development_results).
__all__ = [
    "CHECKPOINT_FILE", "DevelopmentAgent", "DevelopmentConfig", "OGAHCConfig", "Results", "chunk_rate", "claim_folder",
    "discover", "load_results", "option_labels", "run_development", "run_identity", "save_results", "save_snapshot",
    "seed_sharding",
]

log = logging.getLogger(__name__)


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
        self._reset_slots = jax.jit(jax.vmap(self._reset_option_slots, in_axes=(0, 0, 0)))

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array) -> AgentState:
        c = self.config
        k_opt, k_top, k_env, k_run = jax.random.split(key, 4)
        o = c.option_capacity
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
        n_o, n_a = c.option_capacity, self.env.n_actions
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

        # 5. Intrinsic reward of the transition under the executing option, then store it (with whether the option
        #    ended at this step and how: competence progress records the skills' outcomes, the others ignore it).
        event = motivation_base.Event(ended=ended, outcome=outcome)
        r_i, memory = self.mechanism.observe(st.memory, option, st.s, s_next, k_mem, c.motivation_config,
                                             event=event)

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
        return st, (log.s, log.action, log.s_next, log.option), self._reduce(log)

    def _reduce(self, log: StepLog) -> dict[str, jax.Array]:
        """Per-window sums of the step flags, reduced on device: (n_windows,) or (n_windows, O)."""
        c = self.config
        w = c.window
        n_win = c.chunk_steps // w

        def win(x):
            return x.reshape((n_win, w) + x.shape[1:]).sum(axis=1)

        onehot = jax.nn.one_hot(log.option, c.option_capacity, dtype=jnp.int32)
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
    def _reset_option_slots(self, st: AgentState, fresh: jax.Array, table: SkillTable) -> AgentState:
        """Re-initialise the values and memories of option slots marked in `fresh` (O,) bool after a discovery call
        that built `table`; end the running option as `config.rechoice` says."""
        c = self.config
        init_o = c.options.init_value / c.options.n_tilings
        init_t = c.top_init_value / c.options.n_tilings
        option_w = jnp.where(fresh[:, None, None, None], init_o, st.option_w)
        top_w = jnp.where(fresh[None, :, None, None], init_t, st.top_w)
        memory = st.memory
        for slot in range(c.option_capacity):  # static loop: a handful of masked resets, only between chunks
            reset = self.mechanism.reset_option(memory, slot)
            memory = jax.tree.map(lambda a, b, f=fresh[slot]: jnp.where(f, a, b), reset, memory)
        if c.rechoice == "always":
            need_choice = jnp.ones_like(st.need_choice)
            cluster = st.cluster
        else:  # "changed": the running option goes on where its slot holds the same skill
            need_choice = st.need_choice | fresh[st.option] | ~table.option_valid[st.option]
            cluster = options.nearest_cluster(table, st.s)  # c(s) under the new partition, for the next choice
        return st.replace(option_w=option_w, top_w=top_w, memory=memory, need_choice=need_choice, cluster=cluster)

    def run_chunk(self, st: AgentState, tables: SkillTable):
        return self._chunk(st, tables)

    def reset_slots(self, st: AgentState, fresh: np.ndarray, tables: SkillTable) -> AgentState:
        return self._reset_slots(st, jnp.asarray(fresh, bool), tables)


# ----------------------------------------------------------------------------------------------- host loop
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
    if oc.balance_actions:
        graph = action_balanced(graph)
    partition = ogahc(
        graph, oc.linkage, psi=oc.psi, previous=previous, zeta=config.ifige.zeta,
        min_cluster_size=oc.min_cluster_size, min_skill_count=oc.min_skill_count, skill_ratio=oc.skill_ratio,
        prune=oc.prune, undo_splits=oc.undo_splits, prune_by=oc.prune_by, core_constraints=oc.core_constraints,
        keep_cores=oc.keep_cores,
    )
    return partition, list(partition.skills)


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
    callback: called after every chunk with {"step", "carry", "graphs" (the IFIGE objects), "partitions",
    "transitions": (s, a, s') of the chunk, numpy (seeds, chunk_steps, ...) in scaled units}.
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
    gscale = c.graph_scale_vector()  # the graph's coordinates are s ⊙ gscale (None: s itself)
    tables = shard(options.stack([SkillTable.empty(c.node_capacity, c.option_capacity, agent.dim, gscale)] * n))
    graphs = [
        IFIGE(agent.dim, c.ifige.alpha, c.ifige.zeta, c.ifige.n_exemplars, capacity=c.node_capacity,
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
        carry, (s, a, s2, executing), sums = agent.run_chunk(carry, tables)
        jax.block_until_ready(sums)
        dt = time.perf_counter() - tc
        timings["compile_s" if chunk == start_chunk else "chunks_s"] += dt
        steps_done = (chunk + 1) * c.chunk_steps
        for k, v in jax.device_get(sums).items():
            win_sums.setdefault(k, []).append(np.asarray(v))

        ti = time.perf_counter()
        s, a, s2 = (np.asarray(x) for x in (s, a, s2))
        if c.graph_transitions == "exploration":
            keep = np.asarray(executing) == options.EXPLORATION
            s, a, s2 = ([x[k][keep[k]] for k in range(n)] for x in (s, a, s2))
        gs, gs2 = (s, s2) if gscale is None else ([x * gscale for x in s], [x * gscale for x in s2])
        # One IFIGE per seed, in threads: each update is a chain of jitted calls that release the GIL
        # (measured: 1.8x on 2 cores; results are identical to running them one after another).
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(IFIGE.update, graphs, gs, a, gs2))
        timings["ifige_s"] += time.perf_counter() - ti

        if steps_done % c.ogahc.period == 0:
            to = time.perf_counter()
            new_tables = []
            fresh = np.zeros((n, c.option_capacity), bool)
            for i, g in enumerate(graphs):
                graph = g.transition_graph()
                if graph.n_nodes < 2:
                    new_tables.append(jax.tree.map(lambda x, i=i: x[i], tables))
                    continue
                partitions[i], skill_lists[i] = discover(graph, partitions[i], c)
                labels = option_labels(partitions[i], graph.nodes, c.ogahc.absorb_fragments)
                table, new_slots = options.build(
                    graph.nodes, labels, skill_lists[i], slots[i], c.node_capacity,
                    c.option_capacity, scale=gscale,
                )
                fresh[i, options.fresh_slots(slots[i], new_slots)] = True
                slots[i] = new_slots
                new_tables.append(table)
                if steps_done in c.graph_steps:
                    graphs_kept.setdefault(steps_done, []).append(_graph_record(env, graph, partitions[i], gscale))
            tables = shard(options.stack(new_tables))
            carry = agent.reset_slots(carry, fresh, tables)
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
            callback({"step": steps_done, "carry": carry, "graphs": graphs, "partitions": partitions,
                      "transitions": (s, a, s2)})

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
