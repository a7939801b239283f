"""The developmental period on the octopus arm (paper §4.2.2): an intrinsically motivated agent that starts with
only the exploration option, grows an IFIGE graph over the whole 98-D state, clusters it with OGAHC (mean
shortest-path linkage, ψ 3.0) every 10 000 steps, and learns one tanh-linear policy per skill by the online
(16+40)-ES while a linear top level chooses among the options by novelty.

    agent = OctopusDevelopment(config)
    res = run_octopus_development(config, seeds, out=folder)     # host loop below; snapshots in `folder`

One agent step, for one seed (`agent_step`; the scan runs `batch_step`, the step vmapped over seeds, then the ES
generations that are due across all seeds and option slots under one `lax.cond`):
  1. where the last option ended: choose ε-greedily among the options available in the cluster of s (linear Q
     over the scaled state; no skill there: the exploration option); the exploration option draws the uniform
     action it holds for the invocation [D];
  2. the option acts: a skill executes a = tanh(W s + b) with its ES's current child (scaled state);
  3. the arm steps; the skill's outcome is read off the cluster of the nearest skill-table node (raw units);
     a skill that is still in its source cluster after 10 steps is interrupted (no failure);
  4. the skill's pseudo-return (−1 per step, −100 on failure) is the evaluation of its current child when it ends;
  5. novelty of s' (raw units, b 1) in the executing option's memory; the top level's SMDP Q-learning with the
     normalised step when the option ends.
Raw units for the graph, the clusters and novelty, scaled states for the policies and Q [D, docs/octopus.md].

The host loop runs the device in calls of `SUB_STEPS` steps and the seeds' IFIGE updates on one call's transitions
in worker threads while the next call computes; graphs, skills and snapshots are those of a sequential loop. With a
results folder it writes the whole run to its checkpoint.npz at the end of a chunk, at most every 5 minutes, and a
call that finds that file continues from it with the numbers of an uninterrupted run (docs/octopus.md).
"""

from __future__ import annotations

import functools
import json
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

from imrl_jax import files
from imrl_jax.agents.development import option_labels
from imrl_jax.agents.development_results import CHECKPOINT_FILE, skill_arrays
from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig
from imrl_jax.envs.octopus import EnvState, OctopusArm
from imrl_jax.envs.scaling import scale
from imrl_jax.graph.ifige import IFIGE
from imrl_jax.graph.ogahc import Partition, ogahc
from imrl_jax.learn import es_online, linear, options, qlearning
from imrl_jax.learn.options import SkillTable
from imrl_jax.learn.qlearning import SMDPReturn
from imrl_jax.motivation import novelty

log = logging.getLogger(__name__)

RUN_KIND = "octopus_development"
SUB_STEPS = 1_000  # at most this many device steps per jitted call: IFIGE takes in one call's transitions while
# the next call runs, so only the last call before a discovery waits for its IFIGE
DOMAIN = "octopus"  # the snapshot's "domain" entry (the multi-valley's task phase refuses these snapshots)
SUMMARY_FILE = "summary.json"
CHECKPOINT_LAYOUT = 1  # the layout of the host state in a checkpoint; part of its signature


@struct.dataclass
class OctopusAgentState:
    """What one seed carries through the scan (stack along a leading axis for many seeds). O option slots."""

    env_state: EnvState
    obs: jax.Array  # (98,) raw observation of the current state
    cluster: jax.Array  # () int32 cluster of NN(obs) in the skill table (−1 before the first discovery)
    option: jax.Array  # () int32 running option slot
    need_choice: jax.Array  # () bool: the running option has ended, choose at the next step
    s_start: jax.Array  # (98,) scaled state where the running option was chosen
    smdp: SMDPReturn  # discounted intrinsic return of the running option
    option_return: jax.Array  # () float32 pseudo-return of the running skill so far
    option_steps: jax.Array  # () int32 steps of the running option so far
    explore_action: jax.Array  # (3,) the exploration option's held action
    top_w: jax.Array  # (O, 99) linear Q over the scaled state + bias
    es: es_online.OnlineESState  # stacked over the O slots (slot 0, exploration, is never used)
    memory: novelty.NoveltyMemory
    key: jax.Array
    steps: jax.Array  # () int32


@struct.dataclass
class StepLog:
    obs: jax.Array  # (98,) raw s
    obs_next: jax.Array  # (98,) raw s'
    chose: jax.Array  # () bool
    option: jax.Array  # () int32
    outcome: jax.Array  # () int32 RUNNING / SUCCESS / FAILURE (an interruption is RUNNING)
    ended: jax.Array  # () bool
    intrinsic: jax.Array  # () float32
    stored: jax.Array  # () int32 states in the executing option's novelty memory before s' (the distances' work)


def skill_end(table: SkillTable, option, cluster_next, steps_done, u_beta, skills_cfg):
    """Outcome, pseudo-reward and end of one step of `option` (paper §4.2.2): () int32, () float32, () bool,
    () bool interrupted. steps_done counts this step. Exploration: RUNNING, reward 0, ends with probability β."""
    outcome = options.outcome_in_cluster(table, option, cluster_next)
    is_skill = option != options.EXPLORATION
    r_o = jnp.where(is_skill, options.pseudo_reward(outcome, skills_cfg.step_reward, skills_cfg.failure_reward),
                    0.0)
    natural = options.terminates_in_cluster_u(table, option, cluster_next, u_beta, skills_cfg.explore_beta)
    interrupted = is_skill & ~natural & (steps_done >= skills_cfg.interrupt_steps)
    return outcome, r_o, natural | interrupted, interrupted


def choose(table: SkillTable, top_w, s_scaled, cluster, u, epsilon):
    """ε-greedy option among those available in `cluster` (exploration where no skill is): () int32."""
    avail = options.available_in_cluster(table, cluster)
    has_skill = jnp.any(avail.at[options.EXPLORATION].set(False))
    avail = avail.at[options.EXPLORATION].set(~has_skill)
    return qlearning.epsilon_greedy_u(u, linear.q_values(top_w, s_scaled), epsilon, avail), avail


def skill_weights(es_all: es_online.OnlineESState, option, best: bool = False) -> jax.Array:
    """(n,) the weights slot `option` runs: the child its ES evaluates now, or with `best` its best parent (the
    current child while no generation is done). `es_all` is stacked over slots."""
    lam = es_all.children.shape[1]
    child = es_all.children[option, jnp.minimum(es_all.child[option], lam - 1)]
    if not best:
        return child
    return jnp.where(es_all.es.generation[option] > 0, es_all.es.parents[option, 0], child)


class OctopusDevelopment:
    """The device side of the octopus developmental agent for one config; all methods are pure."""

    def __init__(self, config: OctopusDevelopmentConfig):
        self.config = config
        self.env = OctopusArm()
        self.params = self.env.developmental_params()
        self.bounds = self.env.bounds
        self.dim = self.env.obs_dim
        self.n_weights = linear.n_policy_params(self.dim, self.env.action_dim)
        self._chunk = jax.jit(self._scan_chunk)
        self.sub_steps = sub_chunk_steps(config.chunk_steps)
        self._sub = jax.jit(functools.partial(self._scan_chunk, length=self.sub_steps))
        self._reset = jax.jit(jax.vmap(self._reset_option_slots))

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array) -> OctopusAgentState:
        c = self.config
        o = c.capacity_options
        k_es, k_run = jax.random.split(key)
        obs, env_state = self.env.reset(key, self.params)
        s = scale(obs, self.bounds)
        es_all = jax.vmap(lambda k: es_online.init(k, jnp.zeros(self.n_weights), c.skills.es_params))(
            jax.random.split(k_es, o))
        return OctopusAgentState(
            env_state=env_state, obs=obs.astype(jnp.float32), cluster=jnp.asarray(-1, jnp.int32),
            option=jnp.asarray(options.EXPLORATION, jnp.int32), need_choice=jnp.asarray(True), s_start=s,
            smdp=qlearning.smdp_start(), option_return=jnp.zeros((), jnp.float32),
            option_steps=jnp.zeros((), jnp.int32), explore_action=jnp.zeros((3,), jnp.float32),
            top_w=linear.init_q(o, self.dim), es=es_all,
            memory=novelty.init(o, c.novelty.capacity, self.dim), key=k_run, steps=jnp.asarray(0, jnp.int32),
        )

    def init_batch(self, seeds: Sequence[int]) -> OctopusAgentState:
        return jax.vmap(self.init)(jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds]))

    # ------------------------------------------------------------------ one step
    def agent_step(self, st: OctopusAgentState, table: SkillTable) -> tuple[OctopusAgentState, StepLog]:
        """One step of one seed (steps 1-5 of the module docstring)."""
        c = self.config
        st, lg, k_mem, u_choice = self._act(st, table)
        r_i, memory = novelty.observe(st.memory, st.option, st.obs, k_mem, c.novelty.b, c.novelty.k,
                                      c.novelty.n_candidates, c.novelty.exact)
        return self._learn(st.replace(memory=memory), lg, r_i, u_choice, table)

    def _act(self, st: OctopusAgentState, table: SkillTable):
        """Steps 1-4: (state after the arm step, its log without the reward, novelty key, choice variates). The
        state's smdp, top_w and memory are still those before step 5."""
        c = self.config
        sk, top = c.skills, c.top
        k_next, k_u, k_mem = jax.random.split(st.key, 3)
        n_o = c.capacity_options
        u = jax.random.uniform(k_u, (n_o + 5,))
        u_choice, u_act, u_beta = u[: n_o + 1], u[n_o + 1 : n_o + 4], u[-1]
        s = scale(st.obs, self.bounds)

        # 1. choose where the last option ended
        chosen, _ = choose(table, st.top_w, s, st.cluster, u_choice, top.epsilon)
        new = st.need_choice
        option = jnp.where(new, chosen, st.option)
        s_start = jnp.where(new, s, st.s_start)
        smdp = jax.tree.map(lambda a, b: jnp.where(new, a, b), qlearning.smdp_start(), st.smdp)
        ret = jnp.where(new, 0.0, st.option_return)
        n_steps = jnp.where(new, 0, st.option_steps) + 1
        fresh_action = 2.0 * u_act - 1.0
        explore_action = jnp.where(new | (not sk.explore_hold), fresh_action, st.explore_action)

        # 2. the option acts
        is_skill = option != options.EXPLORATION
        action = jnp.where(is_skill, linear.policy(skill_weights(st.es, option), s), explore_action)

        # 3. the arm steps
        obs, env_state, _, _, _, _ = self.env.step(k_next, st.env_state, action, self.params)
        obs = obs.astype(jnp.float32)
        cluster_next = options.nearest_cluster(table, obs)
        outcome, r_o, ended, _ = skill_end(table, option, cluster_next, n_steps, u_beta, sk)

        # 4. the pseudo-return of an ended skill evaluates its ES's current child
        ret = ret + r_o
        slots = jnp.arange(n_o)
        es_all = jax.vmap(lambda e, a: es_online.record(e, ret, a, sk.n_evals))(
            st.es, (slots == option) & is_skill & ended)

        out = st.replace(
            env_state=env_state, obs=obs, cluster=cluster_next, option=option, need_choice=ended, s_start=s_start,
            smdp=smdp, option_return=ret, option_steps=n_steps, explore_action=explore_action, es=es_all,
            key=k_next, steps=st.steps + 1,
        )
        lg = StepLog(obs=st.obs, obs_next=obs, chose=new, option=option, outcome=outcome, ended=ended,
                     intrinsic=jnp.zeros((), jnp.float32), stored=st.memory.count[option])
        return out, lg, k_mem, u_choice

    def _learn(self, st: OctopusAgentState, lg: StepLog, r_i, u_choice, table: SkillTable):
        """Step 5 after `_act` and the novelty r_i of s' (the memory already holds s'): (state, log)."""
        top = self.config.top
        smdp = qlearning.smdp_accumulate(st.smdp, r_i, top.gamma)
        s_next = scale(st.obs, self.bounds)
        _, avail_next = choose(table, st.top_w, s_next, st.cluster, u_choice, top.epsilon)
        y = qlearning.smdp_target(smdp, linear.q_values(st.top_w, s_next), False, avail_next)
        top_w = jnp.where(lg.ended, linear.q_update_normalized(st.top_w, st.s_start, st.option, y, top.lr),
                          st.top_w)
        return st.replace(smdp=smdp, top_w=top_w), lg.replace(intrinsic=r_i)

    def batch_step(self, st: OctopusAgentState, tables: SkillTable):
        """One step of every seed (leading axis), then the ES generations that became due (`es_online.advance`).
        The same as `jax.vmap(agent_step)` then the ES, with novelty's distances computed seed by seed
        (`novelty.observe_seeds`)."""
        c = self.config
        st, lg, k_mem, u_choice = jax.vmap(self._act)(st, tables)
        r_i, memory = novelty.observe_seeds(st.memory, st.option, st.obs, k_mem, c.novelty.b, c.novelty.k,
                                            c.novelty.n_candidates, c.novelty.exact)
        st, lg = jax.vmap(self._learn)(st.replace(memory=memory), lg, r_i, u_choice, tables)
        params, n_evals = c.skills.es_params, c.skills.n_evals
        adv = jax.vmap(jax.vmap(lambda e: es_online.advance_where(e, params, n_evals)))
        es_all = jax.lax.cond(jnp.any(jax.vmap(jax.vmap(es_online.due))(st.es)), adv, lambda e: e, st.es)
        return st.replace(es=es_all), lg

    def _scan_chunk(self, st: OctopusAgentState, tables: SkillTable, length: int | None = None):
        st, lg = jax.lax.scan(lambda carry, _: self.batch_step(carry, tables), st, None,
                              length=length or self.config.chunk_steps)
        return st, (jnp.swapaxes(lg.obs, 0, 1), jnp.swapaxes(lg.obs_next, 0, 1)), self._reduce(lg)

    def _reduce(self, lg: StepLog) -> dict[str, jax.Array]:
        """Per-seed, per-slot counts of the chunk: (S, O) each; the summed intrinsic reward and stored-state counts
    (S,)."""
        onehot = jax.nn.one_hot(lg.option, self.config.capacity_options, dtype=jnp.int32)  # (T, S, O)

        def count(flag):
            return jnp.sum(onehot * flag[..., None].astype(jnp.int32), axis=0)

        return {
            "successes": count(lg.ended & (lg.outcome == options.SUCCESS)),
            "failures": count(lg.ended & (lg.outcome == options.FAILURE)),
            "interruptions": count(lg.ended & (lg.outcome == options.RUNNING) & (lg.option != 0)),
            "choices": count(lg.chose),
            "steps": count(jnp.ones_like(lg.chose)),
            "intrinsic": jnp.sum(lg.intrinsic, axis=0),
            "stored": jnp.sum(lg.stored, axis=0),
        }

    def run_chunk(self, st: OctopusAgentState, tables: SkillTable):
        """`chunk_steps` steps of every seed: (state, (s, s') each (S, T, 98), per-chunk counts `_reduce`)."""
        return self._chunk(st, tables)

    def run_sub_chunk(self, st: OctopusAgentState, tables: SkillTable):
        """`sub_steps` steps (a divisor of chunk_steps), as `run_chunk`: the same scan body, so running a chunk as
        chunk_steps / sub_steps of these gives the same states."""
        return self._sub(st, tables)

    # ------------------------------------------------------------------ installing skills
    def _reset_option_slots(self, st: OctopusAgentState, fresh: jax.Array) -> OctopusAgentState:
        """Fresh ES, top-level row and novelty memory for the slots marked in `fresh` (O,) bool; a new option
        choice (the skill table changed under the running option)."""
        c = self.config
        keys = jax.random.split(jax.random.fold_in(st.key, st.steps), c.capacity_options)
        new_es = jax.vmap(lambda k: es_online.init(k, jnp.zeros(self.n_weights), c.skills.es_params))(keys)
        es_all = jax.tree.map(lambda a, b: jnp.where(fresh.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new_es,
                              st.es)
        top_w = jnp.where(fresh[:, None], 0.0, st.top_w)
        memory = st.memory
        for slot in range(c.capacity_options):  # static loop of masked resets, only between chunks
            reset = novelty.reset_option(memory, slot)
            memory = jax.tree.map(lambda a, b, f=fresh[slot]: jnp.where(f, a, b), reset, memory)
        return st.replace(es=es_all, top_w=top_w, memory=memory, need_choice=jnp.ones_like(st.need_choice))

    def reset_slots(self, st: OctopusAgentState, fresh: np.ndarray) -> OctopusAgentState:
        return self._reset(st, jnp.asarray(fresh, bool))

    def rest_cluster(self, table: SkillTable) -> int:
        """Host side: the cluster of the arm's rest state in one seed's table (−1 without nodes)."""
        obs, _ = self.env.reset(jax.random.PRNGKey(0), self.params)
        return int(options.nearest_cluster(table, obs.astype(jnp.float32)))


def sub_chunk_steps(chunk_steps: int, most: int = SUB_STEPS) -> int:
    """The largest divisor of chunk_steps that is at most `most` (the host loop's steps per device call)."""
    return max(d for d in range(1, min(chunk_steps, most) + 1) if chunk_steps % d == 0)


def discover(graph, previous: Partition | None, config: OctopusDevelopmentConfig):
    """OGAHC on one seed's graph (mean shortest path, ψ), constrained by its previous partition:
    (partition, skills)."""
    part = ogahc(graph, "mean_shortest_path", psi=config.psi, previous=previous, zeta=config.ifige.zeta,
                 min_cluster_size=config.min_cluster_size)
    return part, list(part.skills)


class _IFIGEPipe:
    """The seeds' IFIGE updates in worker threads, one batch of transitions at a time: `submit` (S, T, 98) s and s'
    after `wait` for the previous batch. timings["ifige_s"] sums the updates' own times (over seeds and threads),
    timings["ifige_wait_s"] the time the host loop waited for them."""

    def __init__(self, graphs: list[IFIGE], workers: int, timings: dict[str, float]):
        self.graphs, self.timings = graphs, timings
        self.pool = ThreadPoolExecutor(max_workers=workers)
        self.pending: list = []
        self.counts: list[tuple[list, int]] = []  # (list, index): node counts to record when the batch is done

    def submit(self, s: np.ndarray, s2: np.ndarray) -> None:
        def update(g, a, b):
            t = time.perf_counter()
            g.update(a, None, b)
            return time.perf_counter() - t

        self.pending = [self.pool.submit(update, g, a, b) for g, a, b in zip(self.graphs, s, s2, strict=True)]

    def count_nodes_into(self, target: list, index: int) -> None:
        """target[index] = the node counts once the submitted batch is done."""
        self.counts.append((target, index))
        if not self.pending:
            self.wait()

    def wait(self) -> None:
        t = time.perf_counter()
        self.timings["ifige_s"] += sum(f.result() for f in self.pending)
        self.pending = []
        self.timings["ifige_wait_s"] += time.perf_counter() - t
        for target, index in self.counts:
            target[index] = [g.n_nodes for g in self.graphs]
        self.counts = []

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _discover_all(agent: OctopusDevelopment, graphs, tables: SkillTable, partitions, slots, skill_lists, seeds):
    """Discovery on every seed's graph, updating partitions, slots and skill_lists in place: (new stacked tables,
    fresh (S, O) bool: the slots that received a new skill)."""
    c = agent.config
    new_tables, fresh = [], np.zeros((len(graphs), c.capacity_options), bool)
    for i, g in enumerate(graphs):
        graph = g.transition_graph()
        if graph.n_nodes < 2:
            new_tables.append(jax.tree.map(lambda x, i=i: x[i], tables))
            continue
        partitions[i], skill_lists[i] = discover(graph, partitions[i], c)
        if len(skill_lists[i]) > c.capacity_options - 1:
            log.warning("[octopus development] seed %d: %d skills, %d slots; keeping the first",
                        seeds[i], len(skill_lists[i]), c.capacity_options - 1)
            skill_lists[i] = skill_lists[i][: c.capacity_options - 1]
        labels = option_labels(partitions[i], graph.nodes, c.absorb_fragments)
        table, new_slots = options.build(graph.nodes, labels, skill_lists[i], slots[i], c.capacity_nodes,
                                         c.capacity_options)
        fresh[i, options.fresh_slots(slots[i], new_slots)] = True
        slots[i] = new_slots
        new_tables.append(table)
    return options.stack(new_tables), fresh


def run_identity(config: OctopusDevelopmentConfig, seeds: Sequence[int]) -> files.RunIdentity:
    return files.RunIdentity(RUN_KIND, config, seeds)


def checkpoint_identity(config: OctopusDevelopmentConfig, seeds: Sequence[int], sub_steps: int) -> files.RunIdentity:
    """What a checkpoint must match to be resumed: the run's config and seeds, and what else its numbers depend on:
    the steps per device call (the float32 sums are summed per call) and the layout of the saved state."""
    return files.RunIdentity(RUN_KIND, config, seeds, sub_steps=int(sub_steps), layout=CHECKPOINT_LAYOUT)


def check_checkpoint(path: Path, identity: files.RunIdentity) -> None:
    """Refuse the checkpoint at `path` where it is another run's (FileFormatError naming what differs); reads its
    meta entry alone. A file without a readable signature passes here for `read_checkpoint` to name its fault."""
    raw = files.read_npz(path, keys=(files.META_KEY,)).get(files.META_KEY)
    try:
        saved = json.loads(np.asarray(raw, np.uint8).tobytes().decode())["meta"]["signature"]
    except (TypeError, ValueError, KeyError):
        return
    diffs = identity.differences(saved) if isinstance(saved, dict) else [f"signature {saved!r}"]
    if diffs:
        raise files.FileFormatError(f"{path} is the checkpoint of another run ({'; '.join(diffs)}); delete it or "
                                    "choose another --out")


def read_checkpoint(path: Path, identity: files.RunIdentity, template) -> tuple[dict[str, Any], Any]:
    """(host state, device tree on `template`) of this run's checkpoint at `path` (`check_checkpoint` first); a
    damaged file or one of another kind raises FileFormatError naming the file."""
    check_checkpoint(path, identity)
    return files.read_checkpoint(path, None, template, classes={"Partition": Partition})


def load_finished(folder: Path, identity: files.RunIdentity) -> dict[str, Any]:
    """The summary of this run finished in `folder`: summary.json and metrics.npz must be those of the folder's
    run.json and of `identity` (`files.verify_results`), else FileFormatError names the file."""
    summary = files.read_json(folder / SUMMARY_FILE)
    arrays = files.read_npz(folder / files.METRICS_FILE, keys=(files.RUN_KEY,))
    if not isinstance(summary, dict) or "seeds" not in summary:
        summary = {}  # from_dict below names what is missing
    try:
        found = run_identity(OctopusDevelopmentConfig.from_dict(summary["config"]), summary["seeds"])
    except (KeyError, TypeError, ValueError) as e:
        raise files.FileFormatError(f"{folder / SUMMARY_FILE}: no octopus development config ({e}); "
                                    f"{files.FIX_FOLDER}") from None
    files.verify_results(folder, summary, arrays, identity, found)
    return {k: v for k, v in summary.items() if k != files.RUN_KEY}


def save_snapshot(path, agent: OctopusDevelopment, carry: OctopusAgentState, tables: SkillTable, slots, graphs,
                  partitions, step: int, run: str | None = None) -> None:
    """The agent at one step, in the project's snapshot format (`files.Snapshot`, leading seed axis): the skill
    table (raw-unit nodes), option_w = each slot's best policy weights (S, O, 297), option_offsets empty (S, O, 0)
    (no tile coding), es/<field> the whole online ES per slot, top_w, ifige/i/*, labels/i, slots/i, domain."""
    host = jax.device_get(carry)
    best = np.asarray(jax.vmap(jax.vmap(es_online.best))(carry.es))
    s, o = best.shape[:2]
    arrays: dict[str, np.ndarray] = {"option_w": best, "option_offsets": np.zeros((s, o, 0), np.float32),
                                     "top_w": np.asarray(host.top_w), "domain": np.asarray(DOMAIN),
                                     "n_seeds": np.asarray(s)}
    for k, v in files.tree_arrays(host.es).items():
        arrays[f"es/{k}"] = v
    arrays.update(skill_arrays(tables, graphs, partitions, slots))
    files.save_snapshot(path, arrays, step, run)


def run_octopus_development(config: OctopusDevelopmentConfig, seeds: Sequence[int] = (0,),
                            out: str | Path | None = None, progress: bool = True,
                            callback: Callable[[dict[str, Any]], None] | None = None,
                            checkpoint_every_s: float | None = 300.0) -> dict[str, Any]:
    """Run the developmental period for every seed (vmapped) and return its summary (JSON data: per chunk nodes,
    clusters, skills; per seed the final skills, the rest cluster's skills, ES generations per skill; timings).
    out: a results folder for run.json, summary.json, metrics.npz and snapshot_<step>.npz. With `out` the whole
    state is written to out/checkpoint.npz at the end of a chunk once `checkpoint_every_s` seconds have passed
    since the last write (0: every chunk; None: never); a call that finds it continues from it and ends with the
    numbers of an uninterrupted run, and deletes it at the end. A folder holding this run finished: its summary is
    read and returned, nothing runs. callback: called after every chunk with {"step": steps done}."""
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and not empty, got {seeds}")
    c = config
    agent = OctopusDevelopment(c)
    folder = Path(out) if out is not None else None
    run_key, ckpt = None, None
    if folder is not None:
        ckpt = folder / CHECKPOINT_FILE
        if files.claim(folder, run_identity(c, seeds)):
            if progress:
                log.info("[octopus development] %s holds this run finished: reading it", folder)
            ckpt.unlink(missing_ok=True)  # left by a run stopped between its last file and removing it
            return load_finished(folder, run_identity(c, seeds))
        run_key = files.identity_key(files.read_identity(folder))
    ck_ident = checkpoint_identity(c, seeds, agent.sub_steps)
    resume = ckpt is not None and ckpt.exists()
    if resume:
        check_checkpoint(ckpt, ck_ident)  # before any compile
    n = len(seeds)
    t0 = time.perf_counter()
    carry = agent.init_batch(seeds)
    tables = options.stack([SkillTable.empty(c.capacity_nodes, c.capacity_options, agent.dim)] * n)
    graphs = [IFIGE(agent.dim, c.ifige.alpha, c.ifige.zeta, c.ifige.n_exemplars, capacity=c.capacity_nodes,
                    n_actions=1) for _ in seeds]
    partitions: list[Partition | None] = [None] * n
    slots: list[dict[tuple[int, int], int]] = [{} for _ in seeds]
    skill_lists: list[list[tuple[int, int]]] = [[] for _ in seeds]
    per_chunk: dict[str, list] = {"n_nodes": [], "n_clusters": [], "n_established": [], "n_skills": []}
    sums: dict[str, np.ndarray] = {}
    timings = {"compile_s": 0.0, "chunks_s": 0.0, "ifige_s": 0.0, "ifige_wait_s": 0.0, "ogahc_s": 0.0,
               "checkpoint_s": 0.0}
    n_chunks = c.total_steps // c.chunk_steps
    start, timed_calls = 0, 0  # the first chunk to run; device calls timed in chunks_s
    if resume:
        ck, tree = read_checkpoint(ckpt, ck_ident, {"carry": carry, "tables": tables})
        start, timed_calls = ck["steps_done"] // c.chunk_steps, ck["timed_calls"]
        carry, tables = (jax.tree.map(jnp.asarray, tree[k]) for k in ("carry", "tables"))
        graphs = [IFIGE.from_arrays(d) for d in ck["graphs"]]
        partitions, slots, skill_lists = ck["partitions"], ck["slots"], ck["skill_lists"]
        per_chunk, sums, timings = ck["per_chunk"], ck["sums"], ck["timings"]
        t0 -= ck["elapsed_s"]
        if progress:
            log.info("[octopus development] resuming %s at step %d", folder, ck["steps_done"])
    saved = time.perf_counter()
    # IFIGE (per-seed host objects whose jitted updates release the GIL) runs in worker threads on one device
    # call's transitions while the next call computes. Each graph takes the calls in order and has taken all of them
    # before a discovery, a snapshot or a checkpoint reads it, so graphs, tables and skills are those of a
    # sequential loop.
    pipe = _IFIGEPipe(graphs, max(1, min(n, os.cpu_count() or 1)), timings)
    first = True  # this call's first device call compiles
    try:
        for chunk in range(start, n_chunks):
            for _ in range(c.chunk_steps // agent.sub_steps):
                tc = time.perf_counter()
                carry, (s, s2), red = agent.run_sub_chunk(carry, tables)
                s, s2 = np.asarray(s), np.asarray(s2)  # waits for the device
                timings["compile_s" if first else "chunks_s"] += time.perf_counter() - tc
                timed_calls += not first
                first = False
                for k, v in jax.device_get(red).items():
                    sums[k] = sums.get(k, 0) + np.asarray(v)
                pipe.wait()
                pipe.submit(s, s2)
            steps_done = (chunk + 1) * c.chunk_steps
            per_chunk["n_nodes"].append(None)  # filled in when the graphs have taken this chunk
            pipe.count_nodes_into(per_chunk["n_nodes"], chunk)
            due = (ckpt is not None and checkpoint_every_s is not None and chunk < n_chunks - 1
                   and time.perf_counter() - saved >= checkpoint_every_s)
            if (due or steps_done % c.discovery_period == 0 or steps_done in c.snapshot_steps
                    or chunk == n_chunks - 1):
                pipe.wait()
            if steps_done % c.discovery_period == 0:
                to = time.perf_counter()
                tables, fresh = _discover_all(agent, graphs, tables, partitions, slots, skill_lists, seeds)
                carry = agent.reset_slots(carry, fresh)
                timings["ogahc_s"] += time.perf_counter() - to
            per_chunk["n_clusters"].append([p.n_clusters if p is not None else 0 for p in partitions])
            per_chunk["n_established"].append([len(p.established) if p is not None else 0 for p in partitions])
            per_chunk["n_skills"].append([len(x) for x in skill_lists])
            if folder is not None and steps_done in c.snapshot_steps:
                save_snapshot(folder / f"snapshot_{steps_done}.npz", agent, carry, tables, slots, graphs,
                              partitions, steps_done, run_key)
            if due:
                tw = time.perf_counter()
                files.write_checkpoint(ckpt, ck_ident.document(), {
                    "steps_done": steps_done, "timed_calls": timed_calls, "elapsed_s": tw - t0,
                    "graphs": [g.checkpoint_arrays() for g in graphs], "partitions": partitions, "slots": slots,
                    "skill_lists": skill_lists, "per_chunk": per_chunk, "sums": sums, "timings": timings,
                }, tree={"carry": carry, "tables": tables})
                saved = time.perf_counter()
                timings["checkpoint_s"] += saved - tw
            if progress:
                log.info("[octopus development] step %6d/%d  nodes %5.1f  clusters %4.1f  skills %4.1f  (%6.1f s)",
                         steps_done, c.total_steps, np.mean([g.n_nodes for g in graphs]),
                         np.mean(per_chunk["n_clusters"][-1]), np.mean(per_chunk["n_skills"][-1]),
                         time.perf_counter() - t0)
            if callback is not None:
                callback({"step": steps_done})
    finally:
        pipe.close()
    timings["total_s"] = time.perf_counter() - t0
    summary = _summary(agent, carry, tables, slots, skill_lists, per_chunk, sums, seeds, timings, timed_calls)
    if folder is not None:
        files.write_json(folder / SUMMARY_FILE, {**summary, files.RUN_KEY: run_key})
        files.write_npz(folder / files.METRICS_FILE, {
            **{f"chunk/{k}": np.asarray(v).T for k, v in per_chunk.items()},
            **{f"sum/{k}": v for k, v in sums.items()},
            files.RUN_KEY: np.asarray(run_key),
        })
        if ckpt.exists():
            ckpt.unlink()
    return summary


def _summary(agent, carry, tables, slots, skill_lists, per_chunk, sums, seeds, timings, timed_calls) -> dict[str, Any]:
    c = agent.config
    generations = np.asarray(carry.es.es.generation)  # (S, O)
    evaluations = np.asarray(carry.es.evaluations)
    per_seed = []
    for i, seed in enumerate(seeds):
        table = jax.tree.map(lambda x, i=i: x[i], tables)
        rest = agent.rest_cluster(table)
        sl = slots[i]
        per_seed.append({
            "seed": seed, "skills": [list(p) for p in skill_lists[i]], "n_skills": len(skill_lists[i]),
            "n_clusters": per_chunk["n_clusters"][-1][i], "n_established": per_chunk["n_established"][-1][i],
            "n_nodes": per_chunk["n_nodes"][-1][i], "rest_cluster": rest,
            "rest_skills": sum(1 for a, _ in skill_lists[i] if a == rest),
            "es_generations": {f"{a}->{b}": int(generations[i, s]) for (a, b), s in sl.items()},
            "es_evaluations": {f"{a}->{b}": int(evaluations[i, s]) for (a, b), s in sl.items()},
            "successes": {f"{a}->{b}": int(sums["successes"][i, s]) for (a, b), s in sl.items()},
            "failures": {f"{a}->{b}": int(sums["failures"][i, s]) for (a, b), s in sl.items()},
            "interruptions": {f"{a}->{b}": int(sums["interruptions"][i, s]) for (a, b), s in sl.items()},
            "explore_step_share": float(sums["steps"][i, 0] / max(1, sums["steps"][i].sum())),
            # the mean fill of the novelty memory that each step searched (the share of the distances computed)
            "novelty_fill": float(sums["stored"][i] / max(1, sums["steps"][i].sum()) / c.novelty.capacity),
        })
    # compile_s is the first device call of each call of run_octopus_development (compilation and its sub_steps),
    # chunks_s the timed_calls others
    steps_per_s = len(seeds) * timed_calls * agent.sub_steps / timings["chunks_s"] if timings["chunks_s"] else None
    return {"config": c.to_dict(), "seeds": seeds, "per_seed": per_seed, "per_chunk": per_chunk,
            "timings": timings, "device_steps_per_s": steps_per_s, "run": files.run_info()}
