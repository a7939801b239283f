"""The skill agent of the task phase (paper §3.1, §4.1.3): a task policy over the skills found in the developmental
period, learned by SMDP Q-learning on the external reward while the skills keep learning from their pseudo-reward.

`SkillAgent.step` is the definition: one step of one lane (a lane = one development seed's skills × one RNG seed):
  1. where the last choice ended: choose ε-greedily among the choices available at s on the task's own top-level
     CMAC (one (5, 5, 3, 3) × 10 coding per task, init 0 [D]): the skills whose source cluster is c(s); the
     exploration option (slot 0) is removed [P];
  2. the choice acts: a skill ε-greedily on its option CMAC, a primitive fallback (below) its action;
  3. the domain steps, and the protocol (`agents.protocol`) starts the next episode if this one ended; c(s') is
     the step's one nearest-node search (cached for the next step);
  4. the running skill learns from its pseudo-reward only (one-step Q-learning, lr 1, as in the developmental
     period) [P];
  5. the top level accumulates the discounted external reward and makes an SMDP Q-learning update of
     Q_task(s_start, choice) when the choice ends or the episode ends (no bootstrap after a success; a timeout
     bootstraps, it is not a terminal state) [D];
  6. an episode end forces a new choice.
No motivation, no discovery: the graph, clusters and skill table are frozen [D].

`SkillAgent.batch_step` is an optimisation of the same step for a batch of lanes (it skips the top level, the
protocol and the full nearest-node search on steps where no lane needs them, and does them for the few lanes that
do); tests hold it equal to `step` lane by lane, bit for bit. `imrl_jax.runtime` scans it in jitted chunks.

Primitive fallback [D]: a state whose cluster has no skill (a cluster too small to be established, or a valley whose
skills were not discovered yet) offers the 4 primitive actions as one-step choices of the task policy instead; they
exist only where no skill exists, so everywhere else the agent chooses among its skills alone, as in the paper
(`TaskConfig.primitives=True` offers them everywhere, a variant).
Why: the SMDP target bootstraps on max over the choices available at s'; with none available it would use 0 (the
value of a terminal state), which is optimistic next to the true negative values and would lure the task policy
into skill-less regions. A uniform random action would be available, but one-step choices with learned values let
the task policy learn to leave such a region. Their values live in the same per-task top-level coding.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax.agents.protocol import (
    EpisodeRecord,
    PhaseConfig,
    check_qlearning,
    continue_protocol,
    first_task,
    protocol_uniforms,
    record_init,
)
from imrl_jax.agents.skills import Skills
from imrl_jax.config import check_bool, check_choice, check_ints, check_nested, check_range, to_dict
from imrl_jax.envs.multivalley import EnvState, MultiValley
from imrl_jax.envs.scaling import scale
from imrl_jax.learn import cmac, options, qlearning, traces
from imrl_jax.learn.options import OptionConfig, SkillTable
from imrl_jax.learn.qlearning import QLearningConfig, SMDPReturn

FALLBACKS = ("primitives", "nearest_skill")


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """The task phase over discovered skills; defaults are the paper's multi-valley values except where a comment
    says deviation (the table in docs/tasks.md)."""

    protocol: PhaseConfig = dataclasses.field(default_factory=PhaseConfig)  # §4.1.3: episodes, domain, protocol
    top_resolutions: tuple[int, ...] = (5, 5, 3, 3)  # §4.1.2: higher-level policy 5²·3² tiles
    top_init_value: float = 0.0  # §4.1.2: higher-level values initialised to 0
    learn_options: bool = True  # §4.1.3: skills keep improving from their pseudo-reward in the task phase
    # §4.1.3: the task policy chooses among the skills only; True also offers the 4 primitive actions everywhere,
    # as one-step choices beside the skills (the options framework's usual setting, Sutton et al. 1999) [variant]
    primitives: bool = dataclasses.field(default=False, metadata={"added": True})
    # [D] True also offers the 4 primitives in a cluster from which no chain of skills reaches every valley (the
    # agent would be trapped there for good: docs/tasks.md). False = only where no skill is available.
    primitives_where_cut_off: bool = dataclasses.field(default=False, metadata={"added": True})
    # [D] the top level's target: "smdp" = Σ γʲ r + γᵏ max Q (the options framework, Sutton et al. 1999, §3.1's
    # SMDP Q-learning); "sum" = Σ r + γ max Q, raw rewards summed between two decisions and discounted once, as
    # the author's framework MMLF does [variant; docs/tasks.md]
    top_return: str = dataclasses.field(default="smdp", metadata={"added": True})
    # [D] where no skill starts (a node of an unestablished cluster): "primitives" = the 4 primitive actions as
    # one-step choices; "nearest_skill" = skills only, as §4.1.3 says: such a node joins the cluster of the nearest
    # node that has a skill (`skills.relabel_skill_less`), so the task policy never sees a primitive [variant]
    fallback: str = dataclasses.field(default="primitives", metadata={"added": True})
    options: OptionConfig = dataclasses.field(default_factory=OptionConfig)  # §4.1.2 option policies
    # §4.1.2: ε 0.01, lr 1; [D, deviation] γ 0.999 where the paper states 0.99 (docs/tasks.md: under 0.99 the
    # values of states a few hundred steps from the goal all wash out to about −100)
    qlearning: QLearningConfig = dataclasses.field(default_factory=lambda: QLearningConfig(gamma=0.999))

    def __post_init__(self):
        name = "TaskConfig"
        check_nested(name, self, {"protocol": PhaseConfig, "options": OptionConfig, "qlearning": QLearningConfig})
        check_qlearning(self.qlearning, name)
        check_ints(name, "top_resolutions", self.top_resolutions, lo=1, length=MultiValley.obs_dim)
        if len(self.options.resolutions) != MultiValley.obs_dim:
            raise ValueError(f"{name}.options.resolutions must hold {MultiValley.obs_dim} integers >= 1 (one per "
                             f"state dimension), got {self.options.resolutions!r}")
        check_range(name, "top_init_value", self.top_init_value)
        for f in ("learn_options", "primitives", "primitives_where_cut_off"):
            check_bool(name, f, getattr(self, f))
        check_choice(name, "top_return", self.top_return, ("smdp", "sum"))
        check_choice(name, "fallback", self.fallback, FALLBACKS)
        try:
            options.trace_length(self.options, self.qlearning.gamma)  # λγ < 1: the trace must decay
        except ValueError as e:
            raise ValueError(f"{name}.options: {e}") from None

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


@struct.dataclass
class TaskState:
    """What one lane carries through the scan."""

    env_state: EnvState
    s: jax.Array  # (d,) scaled state
    cluster: jax.Array  # () int32 c(s), cached from the previous step's search
    node: jax.Array  # () int32 the node nearest to s, where the next step's search looks first
    choice: jax.Array  # () int32 running choice: skill slot < O, or O + a for the primitive fallback a
    need_choice: jax.Array  # () bool
    s_start: jax.Array  # (d,) where the running choice was made
    smdp: SMDPReturn  # discounted external return of the running choice
    # Both value tables in CMAC's action-last layout (one row of all actions per tile: fewer, larger gathers).
    option_w: jax.Array  # (O, tilings, tiles, n_actions) skill values (keep learning)
    top_cmac: cmac.CMACParams  # one coding per task, action_last
    top_w: jax.Array  # (n_tasks, tilings, tiles, O + n_actions)
    key: jax.Array
    record: EpisodeRecord
    trace: traces.Trace | None = None  # the running skill's eligibility trace, only with options.trace_lambda > 0


# Lanes of a batch whose top-level work (a choice, an update) and full nearest-node search a step does apart from the
# rest (`SkillAgent.few_lanes`; 0: for the whole batch whenever one lane needs it). In Figure 7 the top level works on
# ~1 step in 4 of a 10-lane batch, and then for 1.1 lanes on average (docs/runtime.md).
FEW_LANES = 2


def _lane(tree, i):
    """Lane i of a batch's pytree (leading lane axis): one gather per leaf (XLA drops those not used)."""
    return jax.tree.map(lambda x: x[i], tree)


class SkillAgent:
    """Device side of the skill agent for one config and one option capacity O; all methods are pure."""

    def __init__(self, config: TaskConfig, n_options: int, few_lanes: int = FEW_LANES):
        self.config = config
        self.env = MultiValley(config.protocol.n_valleys)
        self.params = config.protocol.env
        self.bounds = self.env.bounds
        self.n_options = int(n_options)
        self.n_choices = self.n_options + self.env.n_actions
        # One option slot is the exploration slot alone, which is never a choice: no skill can run, every choice
        # is a primitive action, and a step needs neither the skills' values nor c(s') (the lanes
        # without skills batch apart with this capacity: docs/runtime.md).
        self.skill_free = self.n_options == 1
        # A batch step runs the top level, and the search over every node, for the lanes that need them apart from
        # the others where at most `few_lanes` do (docs/runtime.md). Without skills every lane chooses
        # on every step, so there is nothing to set apart.
        if int(few_lanes) != few_lanes or few_lanes < 0:
            raise ValueError(f"few_lanes must be a non-negative integer, got {few_lanes!r}")
        self.few_lanes = 0 if self.skill_free else int(few_lanes)

    def init(self, key: jax.Array, skills: Skills) -> TaskState:
        c = self.config
        k_top, k_env, k_run = jax.random.split(key, 3)
        top_cmac = cmac.make(k_top, c.top_resolutions, c.options.n_tilings, n_codings=self.env.n_tasks,
                             action_last=True)
        obs, env_state = first_task(self.env, k_env, self.params, c.protocol.allowed_tasks())
        s = scale(obs, self.bounds)
        cluster, node = options.nearest_node_frozen(skills.nodes, s)
        return TaskState(
            env_state=env_state, s=s, cluster=cluster, node=node,
            choice=jnp.zeros((), jnp.int32), need_choice=jnp.asarray(True), s_start=s, smdp=qlearning.smdp_start(),
            option_w=cmac.to_action_last(skills.option_w), top_cmac=top_cmac,
            top_w=cmac.init_weights(top_cmac, self.n_choices, c.top_init_value), key=k_run,
            record=record_init(c.protocol.n_episodes), trace=self._empty_trace(),
        )

    def option_cmac(self, skills: Skills) -> cmac.CMACParams:
        """The skills' coding as the lane state holds their values (`TaskState.option_w`, action-last; the
        snapshot's `Skills.option_w` is in CMAC's default layout)."""
        oc = self.config.options
        return cmac.CMACParams(skills.option_offsets, oc.resolutions, oc.n_tilings, action_last=True)

    def _empty_trace(self) -> traces.Trace | None:
        oc = self.config.options
        if oc.trace_lambda <= 0:
            return None
        return traces.empty(options.trace_length(oc, self.config.qlearning.gamma), oc.n_tilings)

    def choices_available(self, table: SkillTable, cluster: jax.Array, cut_off: jax.Array | None = None) -> jax.Array:
        """(O + n_actions,) bool: the skills starting in `cluster` (never exploration); the primitive actions
        only where there is no such skill (everywhere with `config.primitives`; also where `cut_off[cluster]` with
        `config.primitives_where_cut_off`)."""
        skills = options.available_in_cluster(table, cluster).at[options.EXPLORATION].set(False)
        prim = ~jnp.any(skills) | self.config.primitives
        if self.config.primitives_where_cut_off and cut_off is not None:
            c = jnp.clip(cluster, 0, cut_off.shape[0] - 1)
            prim = prim | ((cluster >= 0) & (cluster < cut_off.shape[0]) & cut_off[c])
        return jnp.concatenate([skills, jnp.broadcast_to(prim, (self.env.n_actions,))])

    @property
    def n_uniforms(self) -> int:
        """Uniform variates one step uses: the choice's ε-greedy draw (two, whatever the option capacity), the
        action's, the protocol's."""
        return 2 + self.env.n_actions + 1 + protocol_uniforms(self.env)

    @property
    def n_head(self) -> int:
        """The leading variates of a step that every step uses (the choice's and the action's); the protocol's
        follow, used only on a step where an episode ends (`batch_step` asks for them there alone)."""
        return 2 + self.env.n_actions + 1

    @property
    def chunk_steps(self) -> int:
        return self.config.protocol.chunk_steps

    def step(self, st: TaskState, skills: Skills, u: jax.Array | None = None) -> TaskState:
        """One step of one lane: the definition of the agent (the module docstring's steps 1–6). u: the step's
        (n_uniforms,) uniform variates; None draws them from st.key (and advances it), as a caller stepping by hand
        would; the runtime's chunks draw a block's variates at once and give each step its own."""
        if u is None:
            k_next, k_u = jax.random.split(st.key)
            u = jax.random.uniform(k_u, (self.n_uniforms,))
            st = st.replace(key=k_next)
        u_choice, u_act = self._split_u(u)
        st = self._choose(st, skills, u_choice)
        st, ended, s_next, terminated, cluster_next, task = self._act(st, skills, u_act)
        return st.replace(top_w=self._top_update(st, skills, ended, s_next, terminated, cluster_next, task))

    def _split_u(self, u: jax.Array) -> tuple[jax.Array, jax.Array]:
        return u[..., :2], u[..., 2:]

    def _choose(self, st: TaskState, skills: Skills, u_choice: jax.Array) -> TaskState:
        """1. Where the last choice ended, choose anew (skill or primitive) by the task's top-level values."""
        avail = self.choices_available(skills.table, st.cluster, skills.cut_off)
        q_top = cmac.q_values(st.top_cmac, st.top_w, st.s, st.env_state.task)
        chosen = qlearning.epsilon_greedy_u2(u_choice, q_top, self.config.qlearning.epsilon, avail)
        return st.replace(
            choice=jnp.where(st.need_choice, chosen, st.choice),
            s_start=jnp.where(st.need_choice, st.s, st.s_start),
            smdp=jax.tree.map(lambda a, b: jnp.where(st.need_choice, a, b), qlearning.smdp_start(), st.smdp),
        )

    def _move(self, st: TaskState, skills: Skills, u_act: jax.Array):
        """2.–3. The choice acts and the domain steps: (action, Q of the running skill at s, stepped env state,
        reward, terminated, truncated)."""
        q = self.config.qlearning
        choice = st.choice
        if self.skill_free:  # the first step chooses before it acts, so choice >= n_options here
            q_opt, action = jnp.zeros(self.env.n_actions, jnp.float32), choice - self.n_options
        else:
            is_skill = choice < self.n_options
            opt = jnp.where(is_skill, choice, options.EXPLORATION)
            q_opt = cmac.q_values(self.option_cmac(skills), st.option_w, st.s, opt)
            u_eps = u_act[: self.env.n_actions + 1]
            action = jnp.where(is_skill, qlearning.epsilon_greedy_u(u_eps, q_opt, q.epsilon),
                               choice - self.n_options)
        obs, env_state, reward, terminated, truncated, _ = self.env.step(st.key, st.env_state, action, self.params)
        return action, q_opt, env_state, reward, terminated, truncated

    def _protocol(self, st: TaskState, env_state: EnvState, terminated, truncated, u_act: jax.Array):
        """6. The task protocol after the step: (env state, record)."""
        c = self.config
        env_state, record, _ = continue_protocol(self.env, None, env_state, terminated, truncated, st.record,
                                                 c.protocol.allowed_tasks(), u_act[self.env.n_actions + 1 :],
                                                 c.protocol.timeout_reset, self.params)
        return env_state, record

    def _act(self, st: TaskState, skills: Skills, u_act: jax.Array):
        """2.–4. and 6. for one lane: `_move`, `_protocol`, `_learn`."""
        action, q_opt, stepped, reward, terminated, truncated = self._move(st, skills, u_act)
        env_state, record = self._protocol(st, stepped, terminated, truncated, u_act)
        return self._learn(st, skills, action, q_opt, stepped, env_state, record, reward, terminated, truncated)

    def _after(self, stepped: EnvState, env_state: EnvState, terminated, truncated):
        """(s', the state the next step starts from): they differ after a timeout with `timeout_reset`, where the
        protocol put the car elsewhere."""
        s_next = scale(self.env.get_obs(stepped), self.bounds)
        if not self.config.protocol.timeout_reset:
            return s_next, s_next
        reset = truncated & ~terminated
        return s_next, jnp.where(reset, scale(self.env.get_obs(env_state), self.bounds), s_next)

    def _search_one(self, skills: Skills, st: TaskState, s: jax.Array):
        """(cluster, node) nearest to one lane's s; without skills (`skill_free`) c(s) decides nothing and is not
        searched: the lane keeps the cluster and node of its start."""
        if self.skill_free:
            return st.cluster, st.node
        return options.nearest_node_frozen(skills.nodes, s)

    def search_batch(self, nodes: options.FrozenNodes, s: jax.Array, anchor: jax.Array):
        """(cluster, node) nearest to each lane's s (lane axis first), the answer of `options.nearest_node_frozen`.
        A lane whose s is within the safe radius of its anchor (the node found last) needs to look at the anchor's
        K candidates only (`options.nearest_near`), the others at every node: the batch searches every node for
        those lanes alone where they are at most `few_lanes`, for every lane where more (on ~1 step in 10 some lane
        of 10 is outside, in Figure 7, and then mostly one), and always without candidates (`n_near` 0)."""
        full = jax.vmap(options.nearest_node_frozen)
        if nodes.n_near == 0:
            return full(nodes, s)
        rows = jax.vmap(options.near_row)(nodes, anchor)
        inside = jax.vmap(options.near_inside)(nodes, rows, s)

        def local(*_):
            return jax.vmap(options.nearest_near)(nodes, rows, s)

        def few(idx, *_):
            cluster, node = local()
            fc, fn = jax.vmap(lambda i: options.nearest_node_frozen(_lane(nodes, i), s[i]))(idx)
            return cluster.at[idx].set(fc, mode="drop"), node.at[idx].set(fn, mode="drop")

        return self._by_count(~inside, local, few, lambda *_: full(nodes, s))

    def _first_lanes(self, mask: jax.Array) -> jax.Array:
        """(few_lanes,) int32: the first `few_lanes` lanes where `mask` (L,) holds, in order, then L (out of range:
        a gather there clamps to the last lane and a scatter with mode="drop" leaves it out)."""
        n = mask.shape[0]
        lane = jnp.arange(n, dtype=jnp.int32)
        out = []
        for _ in range(self.few_lanes):
            i = jnp.argmax(mask).astype(jnp.int32)
            out.append(jnp.where(mask[i], i, jnp.int32(n)))
            mask = mask & (lane != i)
        return jnp.stack(out)

    def _by_count(self, mask: jax.Array, none: Callable, few: Callable, full: Callable, *operands):
        """none(*operands) where no lane of `mask` (L,) holds, few(`_first_lanes(mask)`, *operands) where at most
        `few_lanes` do, full(*operands) otherwise: three forms of one answer, at the cost of the lanes they work
        on. For small answers: a table in them would be copied on every step (`_update_by_count`)."""
        n = jnp.sum(mask)
        if self.few_lanes == 0 or mask.shape[0] <= self.few_lanes:
            return jax.lax.cond(n > 0, full, none, *operands)
        return jax.lax.cond(
            n == 0, none,
            lambda *ops: jax.lax.cond(n <= self.few_lanes, lambda *o: few(self._first_lanes(mask), *o), full, *ops),
            *operands)

    def _update_by_count(self, mask: jax.Array, table: jax.Array, few: Callable, full: Callable, *operands):
        """`table` updated by few(`_first_lanes(mask)`, table, *operands) where 1 to `few_lanes` lanes of `mask`
        hold, by full(table, *operands) where more, and as it is where none. Two conditionals in a row, each of
        which either updates the table or passes it on: XLA then updates it in place, where one conditional of
        three branches, or two nested, made it copy the table on every step."""
        n = jnp.sum(mask)

        def keep(t, *_):
            return t

        if self.few_lanes == 0 or mask.shape[0] <= self.few_lanes:
            return jax.lax.cond(n > 0, full, keep, table, *operands)
        table = jax.lax.cond((n > 0) & (n <= self.few_lanes), lambda t, *o: few(self._first_lanes(mask), t, *o),
                             keep, table, *operands)
        return jax.lax.cond(n > self.few_lanes, full, keep, table, *operands)

    def _choose_few(self, st: TaskState, skills: Skills, u_choice: jax.Array, idx: jax.Array) -> TaskState:
        """`_choose` of a batch (lane axis first) where only lanes `idx` (`_first_lanes`) need a choice: their
        top-level values are read from the batch's table, which is not copied."""
        eps = self.config.qlearning.epsilon

        def one(i):
            avail = self.choices_available(_lane(skills.table, i), st.cluster[i], skills.cut_off[i])
            q_top = cmac.q_values(_lane(st.top_cmac, i), st.top_w, st.s[i], st.env_state.task[i], lane=i)
            return qlearning.epsilon_greedy_u2(u_choice[i], q_top, eps, avail)

        def put(x, v):
            return x.at[idx].set(v, mode="drop")

        start = jax.tree.map(lambda x: jnp.broadcast_to(x, idx.shape), qlearning.smdp_start())
        return st.replace(choice=put(st.choice, jax.vmap(one)(idx)), s_start=put(st.s_start, st.s[idx]),
                          smdp=jax.tree.map(put, st.smdp, start))

    def _top_few(self, st: TaskState, skills: Skills, idx: jax.Array, s_next, terminated, cluster_next,
                 task) -> jax.Array:
        """`_top_update` of a batch where only lanes `idx` (`_first_lanes`) ended their choice: their SMDP targets
        from the batch's table, and one scatter of their deltas into it."""
        q = self.config.qlearning

        def one(i):
            avail_next = self.choices_available(_lane(skills.table, i), cluster_next[i], skills.cut_off[i])
            tc = _lane(st.top_cmac, i)
            q_next = cmac.q_values(tc, st.top_w, s_next[i], task[i], lane=i)
            y = qlearning.smdp_target(_lane(st.smdp, i), q_next, terminated[i], avail_next)
            return cmac.update_at(tc, st.top_w, st.s_start[i], st.choice[i], y, q.lr, task[i], lane=i)

        at, delta = jax.vmap(one)(idx)  # at[0] is idx itself: lanes out of range are dropped below
        at = tuple(a[:, None] if a.ndim == 1 else a for a in at)
        return st.top_w.at[at].add(delta[:, None], mode="drop")

    def _learn(self, st: TaskState, skills: Skills, action, q_opt, stepped: EnvState, env_state: EnvState,
               record: EpisodeRecord, reward, terminated, truncated, found=None):
        """4. The running skill learns; the lane state moves on. `stepped` is the domain's state after the step,
        `env_state` the same after the protocol; `found`: ((s', s_after), (cluster, node) of s_after) when the
        caller searched (the chunk does, for the whole batch), else None. Returns the lane state (top-level
        values untouched, `need_choice` = the choice ended) and what the top level's update needs: (state, ended,
        s', terminal (a success, or any episode end with `timeout_terminal`), c(s'), the task this step ran
        under: the protocol may have drawn the next)."""
        c = self.config
        q = c.qlearning
        table = skills.table
        opt_cmac = self.option_cmac(skills)
        choice, task = st.choice, st.env_state.task
        is_skill = choice < self.n_options
        opt = jnp.where(is_skill, choice, options.EXPLORATION)
        terminal = terminated | (truncated & c.protocol.timeout_terminal)  # what the top level's target reads
        # The search runs after the protocol: after a timeout with `timeout_reset` the car is elsewhere, and one
        # search per step serves the state the next step starts from.
        if found is None:
            s_next, s_after = self._after(stepped, env_state, terminated, truncated)
            cluster_after, node_after = self._search_one(skills, st, s_after)
        else:
            (s_next, s_after), (cluster_after, node_after) = found
        if self.skill_free:  # a primitive action is a choice of one step, and no skill learns
            smdp = qlearning.smdp_accumulate(st.smdp, reward, q.gamma, c.top_return == "sum")
            ended = jnp.ones((), bool)
            st = st.replace(env_state=env_state, s=s_after, need_choice=ended, smdp=smdp, record=record)
            return st, ended, s_next, terminal, st.cluster, task
        if c.protocol.timeout_reset:
            # The step that timed out learns as if s' were still in c(s): s' is one step from s, and this is one
            # step in 10⁴.
            cluster_next = jnp.where(truncated & ~terminated, st.cluster, cluster_after)
        else:
            cluster_next = cluster_after

        # 4. The running skill learns from its pseudo-reward only.
        trace = st.trace
        outcome = options.outcome_in_cluster(table, opt, cluster_next)
        skill_ended = cluster_next != table.option_src[opt]
        if c.options.intra_option and c.learn_options:
            # Every skill that may start in s learns from this transition, whichever choice acted.
            learners = options.skill_learners(table, st.cluster, opt, True)
            option_w = options.skill_update(opt_cmac, st.option_w, table, st.s, action, s_next, cluster_next,
                                            learners, c.options, options.discount(c.options, q.gamma), q.lr)
        else:
            r_o = options.pseudo_reward(outcome, c.options.step_reward, c.options.failure_reward)
            q_next = cmac.q_values(opt_cmac, st.option_w, s_next, opt)
            gamma_o = options.discount(c.options, q.gamma)
            y_o = qlearning.one_step_target(r_o, q_next, skill_ended, gamma_o)
            lr_o = jnp.where(is_skill & c.learn_options, q.lr, 0.0)
            if trace is None:
                option_w = cmac.update(opt_cmac, st.option_w, st.s, action, y_o, lr_o, opt, q=q_opt[action])
            else:
                trace = traces.skill_step(trace, opt_cmac, st.s, action, opt, st.need_choice, is_skill,
                                          c.options.trace_lambda * gamma_o, c.options.trace_min)
                option_w = traces.update(opt_cmac, st.option_w, trace, y_o - q_opt[action], lr_o)

        ended = jnp.where(is_skill, skill_ended, True) | terminated | truncated
        smdp = qlearning.smdp_accumulate(st.smdp, reward, q.gamma, c.top_return == "sum")
        st = st.replace(env_state=env_state, s=s_after, cluster=cluster_after, node=node_after,
                        need_choice=ended, smdp=smdp, option_w=option_w, record=record, trace=trace)
        return st, ended, s_next, terminal, cluster_next, task

    def _top_update(self, st: TaskState, skills: Skills, ended, s_next, terminated, cluster_next, task) -> jax.Array:
        """5. Top level: SMDP Q-learning on the external reward of `task` (the one the choice ran under), applied
        where the choice ended; returns the new top-level values."""
        q = self.config.qlearning
        avail_next = self.choices_available(skills.table, cluster_next, skills.cut_off)
        q_top_next = cmac.q_values(st.top_cmac, st.top_w, s_next, task)
        y_top = qlearning.smdp_target(st.smdp, q_top_next, terminated, avail_next)
        return cmac.update(st.top_cmac, st.top_w, st.s_start, st.choice, y_top, jnp.where(ended, q.lr, 0.0), task)

    def batch_step(self, st: TaskState, skills: Skills, u) -> TaskState:
        """`step` for a batch of lanes (leading axis), the same numbers lane by lane, bit for bit (tested): the top
        level's work (a choice, an update) and the protocol are skipped on a step where no lane of the batch needs
        them, which with skills running for tens of steps and episodes for thousands is most steps, and the top
        level works for those lanes alone where they are at most `few_lanes`. u: the step's variates, an object
        whose `cols(start, stop)` gives columns [start, stop) for every lane ((lanes, stop − start)) and `n` their
        number (`imrl_jax.runtime.variates.Variates`): it computes the protocol's only where asked."""
        choose, move, learn = jax.vmap(self._choose), jax.vmap(self._move), jax.vmap(self._learn)
        protocol, top, after = jax.vmap(self._protocol), jax.vmap(self._top_update), jax.vmap(self._after)

        u_choice, u_act = self._split_u(u.cols(0, self.n_head))

        def chosen(s):  # what a choice changes (the tables stay out of the conditional's answer)
            return s.choice, s.s_start, s.smdp

        choice, s_start, smdp = self._by_count(
            st.need_choice, chosen, lambda idx, s: chosen(self._choose_few(s, skills, u_choice, idx)),
            lambda s: chosen(choose(s, skills, u_choice)), st)
        st = st.replace(choice=choice, s_start=s_start, smdp=smdp)
        action, q_opt, stepped, reward, terminated, truncated = move(st, skills, u_act)
        env_state, record = jax.lax.cond(jnp.any(terminated | truncated),
                                         lambda: protocol(st, stepped, terminated, truncated, u.cols(2, u.n)),
                                         lambda: (stepped, st.record))
        states = after(stepped, env_state, terminated, truncated)
        found = (states, (st.cluster, st.node) if self.skill_free else
                  self.search_batch(skills.nodes, states[1], st.node))
        st, ended, s_next, terminated, cluster_next, task = learn(st, skills, action, q_opt, stepped, env_state,
                                                                  record, reward, terminated, truncated, found)

        def top_few(idx, w, s):
            return self._top_few(s.replace(top_w=w), skills, idx, s_next, terminated, cluster_next, task)

        def top_all(w, s):
            return top(s.replace(top_w=w), skills, ended, s_next, terminated, cluster_next, task)

        # The rest of the lane state goes in without the table, which the conditionals update in place.
        top_w = self._update_by_count(ended, st.top_w, top_few, top_all, st.replace(top_w=None))
        return st.replace(top_w=top_w)
