"""The octopus task phase (paper §4.2.3): reaching a target with the skills of the developmental period.

One lane = one development seed's skills × one target × one RNG seed. A lane runs episodes from the arm's rest
state: reward −0.01 per step, +100 when the target lies inside the arm (the episode ends), at most 1 000 steps.
Its top level is a fresh linear Q(s, o) over the scaled state plus a bias (§4.2.2's form), learned by SMDP
Q-learning on the external reward with the normalised step; ε-greedy over the skills available in the cluster of
s, the exploration option where none is [D]. The skill table is frozen (no discovery, no motivation); the skills
keep learning from their pseudo-reward by their online ES (§4.2.3); with `learn_skills=False` they are frozen
and run their best weights. An episode that ends while a skill runs drops that execution (no evaluation) [D].

    agent = OctopusSkillAgent(config)
    lanes = agent.init_lanes(parts, targets, seeds)      # parts: per lane (table, es state) from `lane_parts`
    lanes = agent.run_chunk(lanes, tables)               # jit(lax.scan(vmap(lane_step))), ES advances batched
    agent.rollout(lanes, tables)                         # Fig. 9: the greedy policy from rest, as one batch

The lane step is vmapped over lanes inside the scan (as the development's), and the arm's parameters are shared
(developmental mode); each lane's target is tested with `OctopusArm.target_inside`, so the step keeps the arm's
batch-last fast path.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from imrl_jax import files
from imrl_jax.agents.octopus_config import OctopusSkillConfig, OctopusTaskConfig
from imrl_jax.agents.octopus_development import DOMAIN, choose, skill_end, skill_weights
from imrl_jax.envs.octopus import TARGETS, EnvState, OctopusArm
from imrl_jax.envs.scaling import scale
from imrl_jax.files import TABLE_FIELDS
from imrl_jax.learn import es, es_online, linear, options, qlearning
from imrl_jax.learn.options import SkillTable
from imrl_jax.learn.qlearning import SMDPReturn


@struct.dataclass
class LaneState:
    """One task lane (stack along a leading lane axis). O option slots, E episodes recorded."""

    env_state: EnvState
    obs: jax.Array  # (98,) raw
    cluster: jax.Array  # () int32
    option: jax.Array  # () int32
    need_choice: jax.Array  # () bool
    s_start: jax.Array  # (98,) scaled
    smdp: SMDPReturn  # discounted external return of the running option
    option_return: jax.Array  # () float32 pseudo-return of the running skill
    option_steps: jax.Array  # () int32
    explore_action: jax.Array  # (3,)
    top_w: jax.Array  # (O, 99)
    es: es_online.OnlineESState  # (O,) stacked
    target: jax.Array  # (2,) the lane's target point
    key: jax.Array
    ep_return: jax.Array  # () float32, undiscounted return of the running episode
    ep_steps: jax.Array  # () int32
    episodes: jax.Array  # () int32, episodes finished
    returns: jax.Array  # (E,) float32, return of each finished episode
    lengths: jax.Array  # (E,) int32
    skill_calls: jax.Array  # (E,) int32, skill invocations per episode


def lane_parts(snapshot: str | Path | Mapping, config_skills: OctopusSkillConfig | None = None):
    """Host side: per development seed of an octopus snapshot, (table: SkillTable, es: OnlineESState) as numpy
    arrays. A snapshot of another domain raises `files.FileFormatError`."""
    snap = files.load_snapshot(snapshot) if not isinstance(snapshot, Mapping) else snapshot
    if "domain" not in snap or str(np.asarray(snap["domain"])) != DOMAIN:
        raise files.FileFormatError(f"{snapshot}: not an octopus development snapshot (no domain entry 'octopus')")
    n = int(snap["table/option_valid"].shape[0])
    es_keys = {k[3:]: np.asarray(v) for k, v in snap.items() if k.startswith("es/")}
    out = []
    for i in range(n):
        table = SkillTable(**{f: np.asarray(snap[f"table/{f}"][i]) for f in TABLE_FIELDS})
        template_es = _es_template(es_keys, i)
        out.append((table, template_es))
    return out


def _es_template(es_keys: dict[str, np.ndarray], i: int) -> es_online.OnlineESState:
    """Seed i's stacked online ES from the snapshot's es/<path> entries (paths as `files.tree_arrays` wrote)."""
    o, lam, n = es_keys[".children"].shape[1:]
    mu = es_keys[".es.parents"].shape[2]
    params = es.ESParams(mu=mu, lam=lam)
    template = jax.vmap(lambda k: es_online.init(k, jnp.zeros(n), params))(jax.random.split(jax.random.PRNGKey(0), o))
    return files.tree_from_arrays(template, {k: v[i] for k, v in es_keys.items()}, name="snapshot es")


class OctopusSkillAgent:
    """Device side of the octopus task phase for one config; all methods are pure."""

    def __init__(self, config: OctopusTaskConfig | None = None, skills: OctopusSkillConfig | None = None):
        self.config = config or OctopusTaskConfig()
        self.skills = skills or OctopusSkillConfig()
        self.env = OctopusArm()
        self.params = self.env.developmental_params()  # shared: the target is each lane's own
        self.bounds = self.env.bounds
        self.target_reward = float(self.params.target_reward)
        self.step_reward = float(self.params.step_reward)
        self._chunk = jax.jit(self._scan_chunk)

    # ------------------------------------------------------------------ lanes
    def init_lane(self, es_state: es_online.OnlineESState, target, key: jax.Array) -> LaneState:
        obs, env_state = self.env.reset(key, self.params)
        o = es_state.child.shape[0]
        e = self.config.n_episodes
        obs = obs.astype(jnp.float32)
        return LaneState(
            env_state=env_state, obs=obs, cluster=jnp.asarray(-1, jnp.int32),
            option=jnp.asarray(options.EXPLORATION, jnp.int32), need_choice=jnp.asarray(True),
            s_start=scale(obs, self.bounds), smdp=qlearning.smdp_start(), option_return=jnp.zeros((), jnp.float32),
            option_steps=jnp.zeros((), jnp.int32), explore_action=jnp.zeros((3,), jnp.float32),
            top_w=linear.init_q(o, self.env.obs_dim), es=es_state, target=jnp.asarray(target, jnp.float32),
            key=key, ep_return=jnp.zeros((), jnp.float32), ep_steps=jnp.zeros((), jnp.int32),
            episodes=jnp.zeros((), jnp.int32), returns=jnp.full((e,), jnp.nan, jnp.float32),
            lengths=jnp.zeros((e,), jnp.int32), skill_calls=jnp.zeros((e,), jnp.int32),
        )

    def init_lanes(self, parts: Sequence, targets: Sequence, seeds: Sequence[int]):
        """Lanes from per-lane (table, es) parts, target names or points, RNG seeds: (LaneState, SkillTable)
        stacked along a leading lane axis. The table's cluster of the rest state is set on the first step."""
        pts = [TARGETS[t] if isinstance(t, str) else t for t in targets]
        lanes = [self.init_lane(jax.tree.map(jnp.asarray, p[1]), pt, jax.random.PRNGKey(int(s)))
                 for p, pt, s in zip(parts, pts, seeds, strict=True)]
        tables = options.stack([jax.tree.map(jnp.asarray, p[0]) for p in parts])
        lanes = jax.tree.map(lambda *a: jnp.stack(a), *lanes)
        clusters = jax.vmap(options.nearest_cluster)(tables, lanes.obs)
        return lanes.replace(cluster=clusters), tables

    # ------------------------------------------------------------------ one step
    def lane_step(self, st: LaneState, table: SkillTable, greedy: bool = False, best: bool = True):
        """One step of one lane; `greedy`: ε = 0 and no learning (the rollout), with the ES's best weights
        (`best`) or the children the task phase executes now."""
        c, sk = self.config, self.skills
        top = c.top
        k_next, k_u = jax.random.split(st.key)
        n_o = st.top_w.shape[0]
        u = jax.random.uniform(k_u, (n_o + 5,))
        u_choice, u_act, u_beta = u[: n_o + 1], u[n_o + 1 : n_o + 4], u[-1]
        s = scale(st.obs, self.bounds)
        done_lane = st.episodes >= c.n_episodes

        eps = 0.0 if greedy else top.epsilon
        chosen, _ = choose(table, st.top_w, s, st.cluster, u_choice, eps)
        new = st.need_choice
        option = jnp.where(new, chosen, st.option)
        s_start = jnp.where(new, s, st.s_start)
        smdp = jax.tree.map(lambda a, b: jnp.where(new, a, b), qlearning.smdp_start(), st.smdp)
        ret = jnp.where(new, 0.0, st.option_return)
        n_steps = jnp.where(new, 0, st.option_steps) + 1
        explore_action = jnp.where(new | (not sk.explore_hold), 2.0 * u_act - 1.0, st.explore_action)
        is_skill = option != options.EXPLORATION
        # frozen skills (learn_skills False) run their best weights: no child is being evaluated
        theta = skill_weights(st.es, option, best=(greedy and best) or not c.learn_skills)
        action = jnp.where(is_skill, linear.policy(theta, s), explore_action)

        obs, env_state, _, _, _, _ = self.env.step(k_next, st.env_state, action, self.params)
        obs = obs.astype(jnp.float32)
        s_next = scale(obs, self.bounds)
        hit = self.env.target_inside(env_state, st.target)
        reward = jnp.where(hit, self.target_reward, self.step_reward)  # §4.2.3: +100 at the target, −0.01 per step
        ep_steps = st.ep_steps + 1
        ep_end = hit | (ep_steps >= c.max_steps)
        cluster_next = options.nearest_cluster(table, obs)
        _, r_o, opt_end, _ = skill_end(table, option, cluster_next, n_steps, u_beta, sk)
        ret = ret + r_o
        learn = c.learn_skills and not greedy
        slots = jnp.arange(n_o)
        es_all = st.es
        if learn:  # an execution cut by the episode's end is dropped [D]
            es_all = jax.vmap(lambda e, a: es_online.record(e, ret, a, sk.n_evals))(
                st.es, (slots == option) & is_skill & opt_end & ~done_lane)

        smdp = qlearning.smdp_accumulate(smdp, reward, top.gamma)
        ended = opt_end | ep_end
        _, avail_next = choose(table, st.top_w, s_next, cluster_next, u_choice, eps)
        y = qlearning.smdp_target(smdp, linear.q_values(st.top_w, s_next), hit, avail_next)
        top_w = st.top_w
        if not greedy:
            top_w = jnp.where(ended & ~done_lane, linear.q_update_normalized(st.top_w, s_start, option, y, top.lr),
                              st.top_w)

        # episode bookkeeping; a finished episode restarts from rest
        ep_return = st.ep_return + reward
        idx = jnp.minimum(st.episodes, c.n_episodes - 1)
        record = ep_end & ~done_lane
        calls = st.skill_calls.at[idx].add((new & is_skill & ~done_lane).astype(jnp.int32))
        arm = env_state  # the arm this step reached (the hit's arm where the episode ends at the target)
        _, rest = self.env.reset(k_next, self.params)
        env_state = jax.tree.map(lambda a, b: jnp.where(ep_end, a, b), rest, env_state)
        obs_rest = self.env.get_obs(rest).astype(jnp.float32)
        obs = jnp.where(ep_end, obs_rest, obs)
        cluster_next = jnp.where(ep_end, options.nearest_cluster(table, obs_rest), cluster_next)
        out = st.replace(
            env_state=env_state, obs=obs, cluster=cluster_next, option=option, need_choice=ended,
            s_start=s_start, smdp=smdp, option_return=ret, option_steps=n_steps, explore_action=explore_action,
            top_w=top_w, es=es_all, key=k_next,
            ep_return=jnp.where(ep_end, 0.0, ep_return), ep_steps=jnp.where(ep_end, 0, ep_steps),
            episodes=st.episodes + record.astype(jnp.int32),
            returns=jnp.where(record, st.returns.at[idx].set(ep_return), st.returns),
            lengths=jnp.where(record, st.lengths.at[idx].set(ep_steps), st.lengths), skill_calls=calls,
        )
        # a lane that has all its episodes idles (its state is kept as it was)
        out = jax.tree.map(lambda a, b: jnp.where(done_lane, b, a), out, st)
        info = {"option": option, "action": action, "hit": hit, "ep_end": ep_end, "new": new, "arm": arm}
        return out, info

    def batch_step(self, st: LaneState, tables: SkillTable):
        st, _ = jax.vmap(self.lane_step)(st, tables)
        if self.config.learn_skills:
            params, n_evals = self.skills.es_params, self.skills.n_evals
            adv = jax.vmap(jax.vmap(lambda e: es_online.advance_where(e, params, n_evals)))
            es_all = jax.lax.cond(jnp.any(jax.vmap(jax.vmap(es_online.due))(st.es)), adv, lambda e: e, st.es)
            st = st.replace(es=es_all)
        return st

    def _scan_chunk(self, st: LaneState, tables: SkillTable) -> LaneState:
        return jax.lax.scan(lambda carry, _: (self.batch_step(carry, tables), None), st, None,
                            length=self.config.chunk_steps)[0]

    def run_chunk(self, st: LaneState, tables: SkillTable) -> LaneState:
        return self._chunk(st, tables)

    def run(self, st: LaneState, tables: SkillTable, progress=None, checkpoint: str | Path | None = None,
            signature=None, checkpoint_every_s: float = 300.0) -> LaneState:
        """Chunks until every lane has its episodes (`progress(lanes)` after each chunk, if given).

        With `checkpoint` (a file path) the lanes are written there at most every `checkpoint_every_s` seconds and
        a call that finds the file continues from it; the chunks are deterministic, so the result equals an
        uninterrupted run's. `signature` (JSON data naming the run) must match the saved one (another run's file
        raises `files.FileFormatError`); the file is deleted when the run finishes."""
        ckpt = Path(checkpoint) if checkpoint is not None else None
        if ckpt is not None and ckpt.exists():
            _, st = files.read_checkpoint(ckpt, signature, template=st)
            st = jax.tree.map(jnp.asarray, st)
        saved = time.perf_counter()
        while int(jnp.min(st.episodes)) < self.config.n_episodes:
            st = self.run_chunk(st, tables)
            if ckpt is not None and time.perf_counter() - saved >= checkpoint_every_s:
                files.write_checkpoint(ckpt, signature, {"episodes": np.asarray(st.episodes)}, tree=st)
                saved = time.perf_counter()
            if progress is not None:
                progress(st)
        if ckpt is not None and ckpt.exists():
            ckpt.unlink()
        return st

    # ------------------------------------------------------------------ Fig. 9
    def rollout(self, lanes: LaneState, tables: SkillTable, max_steps: int | None = None, best: bool = True):
        """The greedy policy of every lane of a batch (stacked) from rest, stepped as the task phase steps them (one
        vmapped program, the arm's batch-last path): (states EnvState stacked (T + 1, lanes), options, hit, new
        (T, lanes)); states[t] is the arm after step t (at a hit, the arm that reached the target, before the
        restart from rest), and the steps after a lane's first hit belong to later episodes. best: the skills' best
        ES weights, else their current children (the policies the top level was learned with). The arm's float32
        trajectories depend on how the program is fused (docs/octopus.md), so a lane's greedy route is replayed in
        the program it was learned in; for one lane, pass a batch of one."""
        t = max_steps or self.config.max_steps

        def from_rest(st, table):
            _, rest = self.env.reset(st.key, self.params)
            obs = self.env.get_obs(rest).astype(jnp.float32)
            return st.replace(env_state=rest, obs=obs, need_choice=jnp.asarray(True),
                              ep_steps=jnp.zeros((), jnp.int32), episodes=jnp.zeros((), jnp.int32),
                              cluster=options.nearest_cluster(table, obs)), rest

        @jax.jit
        def run(lanes, tables):
            lanes, rest = jax.vmap(from_rest)(lanes, tables)

            def body(s, _):
                s2, info = jax.vmap(lambda a, b: self.lane_step(a, b, greedy=True, best=best))(s, tables)
                return s2, (info["arm"], info["option"], info["hit"], info["new"])

            return rest, jax.lax.scan(body, lanes, None, length=t)[1]

        rest, (states, opts, hits, new) = run(lanes, tables)
        states = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), rest, states)
        return states, np.asarray(opts), np.asarray(hits), np.asarray(new)


def lanes_from_snapshot(snapshot: str | Path, targets: Sequence[str], seeds: Sequence[int],
                        config: OctopusTaskConfig):
    """Agent, lanes and tables for every (target, development seed) of an octopus snapshot, targets outer; the
    skills' config is read from the development's summary.json beside the snapshot (default: the paper's). Lane j
    gets RNG seed 1000 + j. Returns (agent, lanes, tables, spec [(target, seed)])."""
    from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig

    snapshot = Path(snapshot)
    parts = lane_parts(snapshot)
    dev_cfg = OctopusDevelopmentConfig()
    summ = snapshot.parent / "summary.json"
    if summ.exists():
        dev_cfg = OctopusDevelopmentConfig.from_dict(files.read_json(summ)["config"])
    agent = OctopusSkillAgent(config, dev_cfg.skills)
    spec = [(t, int(s)) for t in targets for s in seeds]
    lanes, tables = agent.init_lanes([parts[s] for _, s in spec], [t for t, _ in spec],
                                     [1_000 + i for i in range(len(spec))])
    return agent, lanes, tables, spec


def bench_lanes(n: int, steps: int):
    """A jitted scan of `steps` task-lane steps over n lanes with random skills (for bench_octopus_agent)."""
    from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig
    from imrl_jax.agents.octopus_development import OctopusDevelopment

    dev = OctopusDevelopment(OctopusDevelopmentConfig(total_steps=steps, chunk_steps=steps, discovery_period=steps,
                                                      snapshot_steps=()))
    rng = np.random.default_rng(0)
    obs0, _ = dev.env.reset(jax.random.PRNGKey(0), dev.params)
    nodes = np.asarray(obs0)[None] + rng.normal(0, 1.0, (150, dev.dim))
    labels = rng.integers(0, 5, 150)
    skills = [(a, b) for a in range(5) for b in range(5) if a != b][:8]
    table, _ = options.build(nodes, labels, skills, None, 512, dev.config.capacity_options)
    carry = dev.init_batch([0])
    es0 = jax.tree.map(lambda x: x[0], carry.es)
    agent = OctopusSkillAgent(OctopusTaskConfig(chunk_steps=steps, n_episodes=10_000))
    lanes, tables = agent.init_lanes([(table, es0)] * n, ["C"] * n, range(n))
    return agent.run_chunk, (lanes, tables)
