"""Options on the device: the SkillTable, initiation, termination, outcome and pseudo-reward
(docs/learn.md, paper §3.1 and §4.1.2).

A skill o goes from cluster src[o] to cluster dst[o] of the skill-discovery snapshot. With c(s) the cluster of the
snapshot node nearest to s (in the [0, 1]-scaled state space):
    initiation   o may start in s           iff c(s) == src[o]
    termination  o ends after reaching s'   iff c(s') != src[o]; success iff c(s') == dst[o], failure otherwise
Option slot 0 is the exploration option: always available, ends with probability β per step, never succeeds or
fails (outcome RUNNING).

The table is per seed; stack tables along a leading seed axis (`stack`) and vmap the functions over it.
`build` (host side, numpy) fills a table from a discovery result and keeps an option in its slot while its
(src, dst) identity persists, so its values and memories stay attached to it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from imrl_jax import ops
from imrl_jax.config import check_bool, check_int, check_ints, check_range
from imrl_jax.learn import cmac, qlearning, traces

EXPLORATION = 0  # slot of the exploration option

# Outcome codes of one step of an option.
RUNNING = 0
SUCCESS = 1
FAILURE = 2


@struct.dataclass
class OptionConfig:
    beta: float = 0.05  # paper §4.1.2: exploration option ends with probability 0.05 per step (octopus: 0.1)
    step_reward: float = -1.0  # paper §4.1.2: pseudo-reward per step
    failure_reward: float = -1000.0  # paper §4.1.2: on failure, replacing the −1 (octopus: −100) [D: "replacing"]
    init_value: float = -100.0  # paper §4.1.2: option value functions initialised to −100
    resolutions: tuple[int, ...] = (7, 7, 5, 5)  # paper §4.1.2: 7²·5² tiles, higher resolution for x and y
    n_tilings: int = 10  # paper §4.1.2: 10 independent tilings
    # [D] False = the paper's rule (§4.1.2, docs/learn.md): a skill learns only from the steps it executes.
    # True = intra-option Q-learning (Sutton, Precup & Singh 1999): every skill whose initiation set holds s learns
    # from each transition (s, a, s'), whoever chose a (docs/tasks.md gives the evidence).
    intra_option: bool = struct.field(pytree_node=False, default=False)
    # [D, deviation] The skills' own discount, 0.999 where the paper states γ = 0.99 for every policy (§4.1.2);
    # None = the Q-learning config's shared γ (the paper's reading). With γ = 0.99 and the −1 / −1000
    # pseudo-reward, never leaving the source valley is worth −100, about as much as a success from rest (~−87 at
    # 200 steps) and more than any attempt with a 10 % risk of failure, so skills practised from rest learn to
    # stay; with 0.999 the developmental agent also reaches every valley (docs/tasks.md, docs/ogahc.md).
    gamma: float | None = struct.field(pytree_node=False, default=0.999)
    # [D] 0 = one-step Q-learning (§4.1.2, "Q-Learning"). λ > 0: a running skill learns by naive Q(λ) with
    # replacing traces (imrl_jax.learn.traces), as MMLF's TD agents do; its trace starts empty at each invocation
    # and drops pairs whose eligibility falls below trace_min (MMLF's default 0.1). Not with intra_option.
    trace_lambda: float = struct.field(pytree_node=False, default=0.0, metadata={"added": True})
    trace_min: float = struct.field(pytree_node=False, default=0.1, metadata={"added": True})

    def __post_init__(self):
        # beta, the rewards, resolutions and n_tilings are pytree leaves: tracers and placeholders inside jit and
        # vmap pass unchecked (config.check_range); the other fields are static.
        name = "OptionConfig"
        check_range(name, "beta", self.beta, lo=0.0, hi=1.0, leaf=True)
        for f in ("step_reward", "failure_reward", "init_value"):
            check_range(name, f, getattr(self, f), leaf=True)
        check_ints(name, "resolutions", self.resolutions, lo=1, leaf=True)
        check_int(name, "n_tilings", self.n_tilings, lo=1, leaf=True)
        check_bool(name, "intra_option", self.intra_option)
        check_range(name, "gamma", self.gamma, lo=0.0, hi=1.0, allow_none=True)
        check_range(name, "trace_lambda", self.trace_lambda, lo=0.0, hi=1.0)
        check_range(name, "trace_min", self.trace_min, lo=0.0, hi=1.0, lo_open=True)
        if self.trace_lambda > 0 and self.intra_option:
            raise ValueError(f"{name}.trace_lambda > 0 does not combine with {name}.intra_option")
        if self.gamma is not None:
            trace_length(self, self.gamma)  # lambda * gamma < 1 (the trace must decay)


@struct.dataclass
class SkillTable:
    """Snapshot of the skills of one seed. Shapes: N = node capacity, O = option capacity, d = state dim."""

    nodes: jax.Array  # (N, d) float32, snapshot graph nodes in the scaled state space
    node_cluster: jax.Array  # (N,) int32, cluster id of each node (−1 where invalid)
    node_valid: jax.Array  # (N,) bool
    option_src: jax.Array  # (O,) int32, source cluster (−1 for exploration and empty slots)
    option_dst: jax.Array  # (O,) int32, target cluster (−1 for exploration and empty slots)
    option_valid: jax.Array  # (O,) bool; slot 0 (exploration) is always valid
    # (d,) float32 or None: the graph's coordinates are s ⊙ scale (the multi-valley's per-valley, position-weighted
    # graph, `DevelopmentConfig.graph_scale_vector`); `nodes` are in those coordinates. None: the scaled state itself
    # (the octopus's tables, and a multi-valley run with all factors 1), the same program as before the field.
    scale: jax.Array | None = None

    @staticmethod
    def empty(capacity_nodes: int, capacity_options: int, dim: int, scale=None) -> SkillTable:
        """A table with no nodes and only the exploration option (`scale`: the graph scale it will carry)."""
        if capacity_nodes < 1 or capacity_options < 1 or dim < 1:
            raise ValueError(
                f"capacities and dim must be positive, got capacity_nodes={capacity_nodes}, "
                f"capacity_options={capacity_options}, dim={dim}"
            )
        return SkillTable(
            nodes=jnp.zeros((capacity_nodes, dim), jnp.float32),
            node_cluster=jnp.full((capacity_nodes,), -1, jnp.int32),
            node_valid=jnp.zeros((capacity_nodes,), bool),
            option_src=jnp.full((capacity_options,), -1, jnp.int32),
            option_dst=jnp.full((capacity_options,), -1, jnp.int32),
            option_valid=jnp.zeros((capacity_options,), bool).at[EXPLORATION].set(True),
            scale=_as_scale(scale),
        )

    @property
    def capacity_nodes(self) -> int:
        return int(self.nodes.shape[-2])

    @property
    def capacity_options(self) -> int:
        return int(self.option_src.shape[-1])


def stack(tables: Sequence[SkillTable]) -> SkillTable:
    """Stack per-seed tables of equal capacities along a new leading seed axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *tables)


def _as_scale(scale) -> jax.Array | None:
    """A table's graph scale as stored: None, or a float32 array."""
    return None if scale is None else jnp.asarray(scale, jnp.float32)


def to_graph(s: jax.Array, scale: jax.Array | None) -> jax.Array:
    """A scaled state (..., d) in the graph's coordinates (s ⊙ scale; s itself for scale None)."""
    return s if scale is None else s * scale


def nearest_cluster(table: SkillTable, s: jax.Array) -> jax.Array:
    """Cluster of the valid node nearest to s (d,): () int32; −1 when the table has no nodes."""
    # Feature-major distances (d elementwise terms): XLA's CPU reduction over the minor axis of 4 in (N, d) was
    # ~17 µs per seed and step at N = 1 024, a sixth of a prediction-error agent step (measured in a trace).
    d2 = ops.sq_dist(jnp.moveaxis(table.nodes, -1, 0), to_graph(s, table.scale))
    i = ops.argmin(jnp.where(table.node_valid, d2, jnp.inf))
    return jnp.where(jnp.any(table.node_valid), table.node_cluster[i], -1)


@struct.dataclass
class FrozenNodes:
    """A table's nodes laid out for `nearest_cluster_frozen`, for a phase in which they do not move (the task
    phase). Shapes: d = state dim, N = node capacity, K = candidates per node (0: no local search)."""

    nodes_fm: jax.Array  # (d, N) float32, feature-major
    valid: jax.Array  # (N,) bool
    # (N,) float32: node index · k + cluster + 1. Among the nodes at the smallest distance the smallest key is the
    # first node's, and it carries that node's cluster: the search needs no gather by index.
    key: jax.Array
    k: jax.Array  # () float32, a power of two above every cluster + 1
    # (N, d·K + K + 1) float32, one row per node a for `nearest_near`: the K valid nodes nearest to a (a itself
    # first), feature-major (d rows of K), then their keys (inf where a lane has fewer than K nodes), then r²(a).
    # Within r(a) of a, the nearest node is among these K (see `near_rows`).
    near: jax.Array
    scale: jax.Array | None = None  # (d,) the table's graph scale (`SkillTable.scale`); nodes are in its coordinates

    @property
    def n_near(self) -> int:
        """K, the candidates per node (static)."""
        return (self.near.shape[-1] - 1) // (self.nodes_fm.shape[-2] + 1)


def near_rows(nodes: np.ndarray, valid: np.ndarray, key: np.ndarray, n_near: int) -> np.ndarray:
    """Host side: `FrozenNodes.near` of one table. nodes (N, d), valid (N,), key (N,); returns (N, d·K + K + 1).

    With D(a) the distance from a to its (K+1)-th nearest valid node (a itself the first), r(a) = 0.49·D(a): for
    |s − a| < r(a) the nearest node n* of s has |n* − a| ≤ 2|s − a| < 0.98·D(a), so n* and every node tied with it
    are among the K candidates, and every other node is at least 0.51·D(a) from s, beyond any float rounding of the
    distances. Rows of invalid nodes have r² = −1 (never inside); a table without valid nodes has r² = inf in every
    row and no candidates, so its local search gives (−1, 0) as the full one does, and such a lane does not hold its
    batch to the full search."""
    nodes = np.asarray(nodes, np.float64)
    n, d = nodes.shape
    out = np.full((n, (d + 1) * n_near + 1), np.inf, np.float32)
    out[:, -1] = -1.0
    idx = np.flatnonzero(valid)
    if n_near == 0:
        return out
    if idx.size == 0:
        out[:, -1] = np.inf
        return out
    pts = nodes[idx]
    dist = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    order = np.argsort(dist, axis=1, kind="stable")
    m = min(n_near, idx.size)
    cand = order[:, :m]  # (n_valid, m) positions into idx
    for j in range(d):
        out[idx[:, None], j * n_near + np.arange(m)[None, :]] = pts[cand, j]
    out[idx[:, None], d * n_near + np.arange(m)[None, :]] = np.asarray(key, np.float32)[idx[cand]]
    far = np.take_along_axis(dist, order[:, n_near : n_near + 1], axis=1)[:, 0] if idx.size > n_near else None
    # Fewer valid nodes than K: all are candidates, and the local search is exact everywhere.
    out[idx, -1] = np.float32((0.49 * far) ** 2) if far is not None else np.float32(np.inf)
    return out


def frozen_nodes(table, k: int | None = None, n_near: int = 0) -> FrozenNodes:
    """Host side: `FrozenNodes` of a table (numpy arrays or a SkillTable of one seed). k: the key's power of two
    (None: the smallest above every cluster + 1; give one k to stack tables). n_near: candidates per node for
    `nearest_near` (0: none). Raises when index · k + cluster + 1 could exceed 2²⁴ (float32 would no longer hold
    every key exactly)."""
    nodes = np.asarray(table.nodes, np.float32)
    cluster = np.asarray(table.node_cluster, np.int64)
    valid = np.asarray(table.node_valid, bool)
    n = nodes.shape[0]
    need = int(max(cluster.max(initial=-1), -1)) + 2
    k = int(2 ** int(np.ceil(np.log2(max(need, 2))))) if k is None else int(k)
    if k < need or k & (k - 1):
        raise ValueError(f"k must be a power of two >= max cluster + 2 = {need}, got {k}")
    if n * k > 1 << 24:
        raise ValueError(f"{n} nodes with cluster ids up to {need - 2}: index · {k} exceeds 2**24")
    if n_near < 0:
        raise ValueError(f"n_near must be >= 0, got {n_near}")
    key = (np.arange(n) * k + cluster + 1).astype(np.float32)
    scale = getattr(table, "scale", None)
    return FrozenNodes(nodes_fm=jnp.asarray(nodes.T.copy()), valid=jnp.asarray(valid), key=jnp.asarray(key),
                       k=jnp.float32(k), near=jnp.asarray(near_rows(nodes, valid, key, n_near)),
                       scale=_as_scale(scale))


def _decode(fn: FrozenNodes, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(cluster, node index) of a key; (−1, 0) for inf (no valid node)."""
    node = jnp.floor(key / fn.k)
    cluster = (key - node * fn.k - 1).astype(jnp.int32)
    found = key < jnp.inf
    return jnp.where(found, cluster, -1), jnp.where(found, node, 0.0).astype(jnp.int32)


def nearest_node_frozen(fn: FrozenNodes, s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(cluster, index) of the valid node nearest to s (d,), the first among ties: () int32 each; (−1, 0) for a
    table without valid nodes. A NaN in s gives the first valid node."""
    d2 = jnp.where(fn.valid, ops.sq_dist(fn.nodes_fm, to_graph(s, fn.scale)), jnp.inf)
    m = jnp.min(d2)
    key = jnp.min(jnp.where(fn.valid & ((d2 == m) | jnp.isnan(d2)), fn.key, jnp.inf))
    return _decode(fn, key)


def nearest_cluster_frozen(fn: FrozenNodes, s: jax.Array) -> jax.Array:
    """`nearest_cluster` on a table laid out by `frozen_nodes`: the same answer (ties and NaN included). The second
    reduction yields the cluster itself, with no gather by the nearest node's index; on XLA's CPU backend that made
    the task phase's whole 10-lane step ~1.45× faster, though the two forms cost the same when timed alone
    (docs/tasks.md, 2026-12-17)."""
    return nearest_node_frozen(fn, s)[0]


def near_row(fn: FrozenNodes, anchor: jax.Array) -> jax.Array:
    """The `near` row of node `anchor` (one gather of d·K + K + 1 floats)."""
    return fn.near[anchor]


def near_inside(fn: FrozenNodes, row: jax.Array, s: jax.Array) -> jax.Array:
    """() bool: s is within r(a) of the row's node a, so `nearest_near` is exact there (False for NaN; True
    everywhere for r² = inf, a table with at most K nodes, even an empty one, whose a is at inf)."""
    d, kk = fn.nodes_fm.shape[0], fn.n_near
    a = row[: d * kk].reshape(d, kk)[:, 0]
    return ops.sq_dist(a, to_graph(s, fn.scale)) <= row[-1]


def nearest_near(fn: FrozenNodes, row: jax.Array, s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`nearest_node_frozen` among the K candidates of a `near` row: the same answer wherever `near_inside`."""
    d, kk = fn.nodes_fm.shape[0], fn.n_near
    d2 = ops.sq_dist(row[: d * kk].reshape(d, kk), to_graph(s, fn.scale))
    keys = row[d * kk : d * kk + kk]
    m = ops.min_last(d2)  # jnp.min's answer, in one vectorised loop (docs/tasks.md, 2026-12-21)
    return _decode(fn, ops.min_last(jnp.where(d2 == m, keys, jnp.inf)))


def available_in_cluster(table: SkillTable, cluster: jax.Array) -> jax.Array:
    """(O,) bool: exploration always; skill o iff valid and src[o] == cluster (never when cluster is −1)."""
    skills = table.option_valid & (table.option_src == cluster) & (cluster >= 0)
    return skills.at[EXPLORATION].set(True)


def available(table: SkillTable, s: jax.Array) -> jax.Array:
    """Initiation sets at s (d,): (O,) bool."""
    return available_in_cluster(table, nearest_cluster(table, s))


def outcome_in_cluster(table: SkillTable, o: jax.Array, cluster: jax.Array) -> jax.Array:
    """Outcome code of skill o after a step that ended in a state of `cluster`; exploration and empty slots
    give RUNNING (they neither succeed nor fail)."""
    is_skill = (o != EXPLORATION) & table.option_valid[o]
    left = cluster != table.option_src[o]
    code = jnp.where(cluster == table.option_dst[o], SUCCESS, FAILURE)
    return jnp.where(is_skill & left, code, RUNNING).astype(jnp.int32)


def outcome(table: SkillTable, o: jax.Array, s_next: jax.Array) -> jax.Array:
    """RUNNING / SUCCESS / FAILURE for option o after a step to s_next (d,): () int32."""
    return outcome_in_cluster(table, o, nearest_cluster(table, s_next))


def terminates_in_cluster(table: SkillTable, o, cluster, key: jax.Array, beta: float = 0.05) -> jax.Array:
    """() bool. Exploration: Bernoulli(β). Skill: cluster != src[o]. An empty (invalid) slot ends at once."""
    return terminates_in_cluster_u(table, o, cluster, jax.random.uniform(key), beta)


def terminates_in_cluster_u(table: SkillTable, o, cluster, u: jax.Array, beta: float = 0.05) -> jax.Array:
    """`terminates_in_cluster` with the exploration option's variate given: u () uniform in [0, 1)."""
    explore_ends = u < beta
    skill_ends = (cluster != table.option_src[o]) | ~table.option_valid[o]
    return jnp.where(o == EXPLORATION, explore_ends, skill_ends)


def terminates(table: SkillTable, o, s_next: jax.Array, key: jax.Array, beta: float = 0.05) -> jax.Array:
    """Does option o end after the step to s_next (d,)? () bool (see `terminates_in_cluster`)."""
    return terminates_in_cluster(table, o, nearest_cluster(table, s_next), key, beta)


def discount(config: OptionConfig, gamma: float) -> float:
    """The skills' discount: `config.gamma`, or the shared `gamma` (the Q-learning config's) when that is None."""
    if config.gamma is None:
        check_range("QLearningConfig", "gamma", gamma, lo=0.0, hi=1.0)
        return float(gamma)
    check_range("OptionConfig", "gamma", config.gamma, lo=0.0, hi=1.0)
    return float(config.gamma)


def trace_length(config: OptionConfig, gamma: float) -> int:
    """Entries of a skill's eligibility trace (1 = one-step learning); raises on bad trace settings."""
    if config.trace_lambda > 0 and config.intra_option:
        raise ValueError("OptionConfig.trace_lambda > 0 does not combine with OptionConfig.intra_option")
    return traces.length_for(config.trace_lambda, discount(config, gamma), config.trace_min)


def pseudo_reward(outcome_code, step_reward: float = -1.0, failure_reward: float = -1000.0) -> jax.Array:
    """Skill pseudo-reward of one step: `failure_reward` on FAILURE (replacing the step reward), else
    `step_reward` (paper §4.1.2)."""
    return jnp.where(outcome_code == FAILURE, failure_reward, step_reward).astype(jnp.float32)


def skill_learners(table: SkillTable, cluster: jax.Array, executing: jax.Array, intra_option: bool) -> jax.Array:
    """(O,) bool: the skill slots that learn from a transition out of a state of `cluster` while option
    `executing` runs. Paper rule: only the executing skill. Intra-option: every valid skill that may start there.
    Exploration (slot 0) never learns."""
    o = jnp.arange(table.option_src.shape[0])
    if intra_option:
        mask = table.option_valid & (table.option_src == cluster) & (cluster >= 0)
    else:
        mask = (o == executing) & table.option_valid
    return mask & (o != EXPLORATION)


def skill_update(params, weights: jax.Array, table: SkillTable, s: jax.Array, action: jax.Array, s_next: jax.Array,
                 cluster_next: jax.Array, learners: jax.Array, config: OptionConfig, gamma: float,
                 lr: float) -> jax.Array:
    """One-step Q-learning of every skill in `learners` (O,) bool on the transition (s, action, s_next), with
    s_next (d,) in `cluster_next`: y_o = r_o + γ max Q_o(s') (y_o = r_o where o terminates), r_o its
    pseudo-reward. params/weights: the option codings, one per slot (`imrl_jax.learn.cmac`). Returns new weights."""
    slots = jnp.arange(table.option_src.shape[0])
    outcome = jax.vmap(outcome_in_cluster, in_axes=(None, 0, None))(table, slots, cluster_next)
    ended = (cluster_next != table.option_src) | ~table.option_valid
    r = pseudo_reward(outcome, config.step_reward, config.failure_reward)
    y = qlearning.one_step_target(r, cmac.q_values_all(params, weights, s_next), ended, gamma)  # (O,)
    return cmac.update_all(params, weights, s, action, y, jnp.where(learners, lr, 0.0))


# ---------------------------------------------------------------- host side


def build(
    nodes,
    node_cluster,
    skills: Sequence[tuple[int, int]],
    previous_slots: Mapping[tuple[int, int], int] | None = None,
    capacity_nodes: int = 512,
    capacity_options: int = 32,
    scale=None,
) -> tuple[SkillTable, dict[tuple[int, int], int]]:
    """Fill a SkillTable from a discovery snapshot (numpy, host side).

    nodes (n, d) graph nodes (scaled states, or s ⊙ scale with `scale` (d,) given: `SkillTable.scale`);
    node_cluster (n,) int cluster ids ≥ 0; skills: (src, dst) cluster pairs.
    previous_slots maps (src, dst) -> slot from the last build: a skill that is still there keeps its slot; new
    skills take the lowest free slots ≥ 1; slots of vanished skills are freed. Returns (table, slots).
    Raises ValueError on bad input or when the capacities are too small.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    node_cluster = np.asarray(node_cluster)
    if nodes.ndim != 2 or nodes.shape[0] == 0:
        raise ValueError(f"nodes must have shape (n, d) with n >= 1, got {nodes.shape}")
    if not np.all(np.isfinite(nodes)):
        raise ValueError("nodes contain NaN or inf")
    n, dim = nodes.shape
    if node_cluster.shape != (n,) or not np.issubdtype(node_cluster.dtype, np.integer):
        raise ValueError(f"node_cluster must be an integer array of shape ({n},), got {node_cluster.dtype} "
                         f"{node_cluster.shape}")
    if np.any(node_cluster < 0):
        raise ValueError("node_cluster ids must be >= 0")
    if n > capacity_nodes:
        raise ValueError(f"{n} nodes exceed capacity_nodes={capacity_nodes}; raise the node capacity")
    clusters = set(int(c) for c in np.unique(node_cluster))
    pairs: list[tuple[int, int]] = []
    for sk in skills:
        if len(sk) != 2:
            raise ValueError(f"a skill is a (src, dst) pair, got {sk!r}")
        src, dst = int(sk[0]), int(sk[1])
        if src == dst:
            raise ValueError(f"skill {sk!r}: source and target cluster are the same")
        if src not in clusters or dst not in clusters:
            raise ValueError(f"skill {sk!r} names a cluster that no node belongs to (clusters: {sorted(clusters)})")
        if (src, dst) in pairs:
            raise ValueError(f"skill {sk!r} listed twice")
        pairs.append((src, dst))
    if len(pairs) > capacity_options - 1:
        raise ValueError(f"{len(pairs)} skills need {len(pairs) + 1} option slots (slot 0 is exploration), "
                         f"capacity_options={capacity_options}; raise the option capacity")

    previous = dict(previous_slots or {})
    slots: dict[tuple[int, int], int] = {}
    for p in pairs:
        if p in previous:
            slot = int(previous[p])
            if not 1 <= slot < capacity_options:
                raise ValueError(f"previous slot {slot} of skill {p} is outside 1..{capacity_options - 1}")
            slots[p] = slot
    taken = set(slots.values())
    free = (i for i in range(1, capacity_options) if i not in taken)
    for p in pairs:
        if p not in slots:
            slots[p] = next(free)

    node_arr = np.zeros((capacity_nodes, dim), np.float32)
    node_arr[:n] = nodes
    cl = np.full((capacity_nodes,), -1, np.int32)
    cl[:n] = node_cluster
    nv = np.zeros((capacity_nodes,), bool)
    nv[:n] = True
    src = np.full((capacity_options,), -1, np.int32)
    dst = np.full((capacity_options,), -1, np.int32)
    ov = np.zeros((capacity_options,), bool)
    ov[EXPLORATION] = True
    for (a, b), slot in slots.items():
        src[slot], dst[slot], ov[slot] = a, b, True
    table = SkillTable(nodes=jnp.asarray(node_arr), node_cluster=jnp.asarray(cl), node_valid=jnp.asarray(nv),
                       option_src=jnp.asarray(src), option_dst=jnp.asarray(dst), option_valid=jnp.asarray(ov),
                       scale=_as_scale(scale))
    return table, slots


def fresh_slots(previous_slots: Mapping[tuple[int, int], int] | None,
                slots: Mapping[tuple[int, int], int]) -> list[int]:
    """Slots whose occupant is new since `previous_slots` (their values and memories need re-initialising)."""
    prev = {v: k for k, v in (previous_slots or {}).items()}
    return sorted(s for k, s in slots.items() if prev.get(s) != k)
