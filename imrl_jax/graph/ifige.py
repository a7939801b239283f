"""Incremental Force-based Iterative Graph Estimation, IFIGE (paper §3.2.1; decisions in docs/graph.md).

Two layers:

- a pure, jittable and vmappable core on fixed-capacity arrays (`imrl_jax.graph.ifige_core`): `IFIGEState` (a
  `flax.struct.dataclass`), `init_state`, `ifige_update` (one `lax.scan` over a chunk of transitions, strictly in
  order) and `ifige_update_batch` (the same, vmapped over a leading seed axis);
- the host object `IFIGE` that the agent keeps per seed: it validates input, grows the capacity bucket between
  chunks, raises when the node capacity is reached, builds the `TransitionGraph` and saves/loads its state.

Semantics of one transition (s, a, s') (the paper's steps, plus the decisions marked [D]):

1. v = NN_V(s); insert (s, a, s') into v's exemplar buffer; a full buffer drops its oldest exemplar (FIFO).
2. Move v by lines 5-9 of Alg. 1 with T = T_v: v <- v + α · ½ (F_S + F_G).
3. [D] Settle: every exemplar whose nearest node changed because v moved is handed to its new nearest node (the
   paper checks only v's own exemplars; we also hand exemplars of other nodes to v when v moved closer to them, so
   that *every* exemplar is always held by its nearest node). A node keeps the n_v newest exemplars it is
   responsible for; older ones are dropped. Exemplars keep their insertion time when they move.
4. If the farthest pair of S_v is farther apart than ζ, v is replaced by the two centres of a 2-means clustering of
   S_v (seeded with that pair, 10 iterations) [D for seeding]: the first centre keeps v's slot, the second takes the
   next free slot; then settle again for both.

Capacity: the jitted core cannot raise. When a split is needed but every slot is taken it does not split and sets
`overflow`; the host object then discards the chunk's result (the graph stays as it was before the call), retries
with a doubled capacity bucket if the user's `capacity` allows it, and otherwise raises `IFIGECapacityError`.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from imrl_jax.config import check_int, check_range
from imrl_jax.graph.ifige_core import (  # noqa: F401  (the core's names, importable from here as before)
    KMEANS_ITERATIONS,
    NEAR,
    SLACK,
    IFIGEState,
    grow_capacity,
    ifige_update,
    ifige_update_batch,
    init_state,
)
from imrl_jax.graph.transition_graph import TransitionGraph

BLOCK = 512  # transitions per jitted call; a chunk is cut into blocks so that one compiled length serves all
GROW_MARGIN = 32  # free node slots wanted before a block; fewer and the bucket doubles
MIN_BUCKET = 256  # smallest node capacity compiled: each bucket compiles ~4 s, and with the local searches a
# bigger bucket costs a small graph little (measured: the README main job spent 29 s in IFIGE with 64, 13 s with 256)


@dataclasses.dataclass(frozen=True)
class IFIGEConfig:
    """IFIGE parameters (paper §4.1.2 for the multi-valley; §4.2 uses ζ = 7.5 for the octopus)."""

    alpha: float = 0.25  # §4.1.2: greediness α_i = 0.25 (constant in IFIGE)
    zeta: float = 0.3  # §4.1.2: split-node distance ζ = 0.3 (scaled states)
    n_exemplars: int = 25  # §3.2.1: n_v "typically 25" exemplars per node

    def __post_init__(self):
        check_range("IFIGEConfig", "alpha", self.alpha, lo=0.0, hi=1.0, lo_open=True)
        check_range("IFIGEConfig", "zeta", self.zeta, lo=0.0, lo_open=True)
        check_int("IFIGEConfig", "n_exemplars", self.n_exemplars, lo=2)


class IFIGECapacityError(RuntimeError):
    """The graph needs more nodes than the configured capacity."""


def _radii(ex_time, ex_d2) -> np.ndarray:
    """Exact `node_r2` (n,) from saved rows (n, m): the largest cached exemplar distance of each node."""
    return np.max(np.where(np.asarray(ex_time) >= 0, np.asarray(ex_d2, np.float32), 0.0), axis=1).astype(np.float32)


# ----------------------------------------------------------------------------------------------- host object
def _round_capacity(n: int, limit: int) -> int:
    c = MIN_BUCKET
    while c < n:
        c *= 2
    return min(c, limit)


class IFIGE:
    """One incremental transition graph (host object; one per seed).

    dim: state dimension (scaled [0, 1] states). capacity: the most nodes the graph may ever have; reaching it
    raises `IFIGECapacityError` (the graph is left as it was before the failing `update`). Internally arrays are
    sized to a power-of-two bucket >= MIN_BUCKET that doubles as the graph grows, so cost follows the node count.
    n_actions: number of discrete actions (per-action edge counts); pass actions=None for action-free data.
    """

    def __init__(
        self,
        dim: int,
        alpha: float = IFIGEConfig.alpha,
        zeta: float = IFIGEConfig.zeta,
        n_exemplars: int = IFIGEConfig.n_exemplars,
        capacity: int = 4096,
        n_actions: int = 4,
        start_state=None,
    ):
        if not isinstance(dim, int | np.integer) or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        if not isinstance(capacity, int | np.integer) or capacity < 1:
            raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
        if not isinstance(n_actions, int | np.integer) or n_actions < 1:
            raise ValueError(f"n_actions must be a positive integer, got {n_actions!r}")
        # numbers as Python floats and ints (numpy ones from a saved graph); anything else (a bool, a string, a
        # float n_exemplars) reaches the config's checks as given
        real = lambda v: float(v) if isinstance(v, int | float | np.number) and not isinstance(v, bool) else v  # noqa: E731
        self.config = IFIGEConfig(alpha=real(alpha), zeta=real(zeta),
                                  n_exemplars=int(n_exemplars) if isinstance(n_exemplars, np.integer) else n_exemplars)
        self.dim = int(dim)
        self.capacity = int(capacity)
        self.n_actions = int(n_actions)
        self._state = None  # created by the first update (V = {s_0}, the first transition's s) or here
        if start_state is not None:
            self._start(self._check_states(np.asarray(start_state)[None], "start_state")[0])

    def _start(self, s0: np.ndarray) -> None:
        self._state = init_state(s0, _round_capacity(1, self.capacity), self.config.n_exemplars)

    # ------------------------------------------------------------------ input checks
    def _check_states(self, x: np.ndarray, name: str) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"{name} must have shape (T, {self.dim}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} contains NaN or infinite values")
        return x

    # ------------------------------------------------------------------ updates
    @property
    def state(self) -> IFIGEState:
        """The pure core's state (a pytree; for `ifige_update` or saving)."""
        return self._state

    def update(self, states, actions, next_states) -> IFIGE:
        """Process a chunk of transitions (T, dim), (T,), (T, dim) in order (same result as one at a time)."""
        states = self._check_states(states, "states")
        next_states = self._check_states(next_states, "next_states")
        n = states.shape[0]
        if next_states.shape[0] != n:
            raise ValueError(f"states and next_states differ in length: {n} vs {next_states.shape[0]}")
        if actions is None:
            actions = np.zeros(n, np.int32)
        actions = np.asarray(actions)
        if actions.shape != (n,):
            raise ValueError(f"actions must have shape ({n},), got {actions.shape}")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be integers, got dtype {actions.dtype}")
        if n and (actions.min() < 0 or actions.max() >= self.n_actions):
            raise ValueError(f"actions must lie in [0, {self.n_actions}), got range [{actions.min()}, {actions.max()}]")
        actions = actions.astype(np.int32)

        if n == 0:
            return self
        if self._state is None:
            self._start(states[0])
        before = self._state
        st = before
        alpha, zeta = self.config.alpha, self.config.zeta
        for lo in range(0, n, BLOCK):
            hi = min(lo + BLOCK, n)
            pad = BLOCK - (hi - lo)
            blk_s = np.pad(states[lo:hi], ((0, pad), (0, 0)))
            blk_n = np.pad(next_states[lo:hi], ((0, pad), (0, 0)))
            blk_a = np.pad(actions[lo:hi], (0, pad))
            n_valid = np.int32(hi - lo)
            # Keep GROW_MARGIN slots free so that overflow retries (which redo the block) stay rare.
            want = _round_capacity(int(st.n_nodes) + GROW_MARGIN, self.capacity)
            if want > st.capacity:
                st = grow_capacity(st, want)
            while True:
                new = ifige_update(st, blk_s, blk_a, blk_n, n_valid, alpha=alpha, zeta=zeta)
                if not bool(new.overflow):
                    break
                if st.capacity >= self.capacity:
                    self._state = before  # nothing of this chunk is committed
                    raise IFIGECapacityError(
                        f"IFIGE needs more than capacity={self.capacity} nodes (after "
                        f"{int(before.step)} committed transitions); the graph is unchanged by this update. "
                        f"Create the IFIGE with a larger capacity."
                    )
                st = grow_capacity(st, min(2 * st.capacity, self.capacity))
            st = new
        self._state = st
        return self

    # ------------------------------------------------------------------ views
    @property
    def n_nodes(self) -> int:
        return 0 if self._state is None else int(self._state.n_nodes)

    @property
    def n_transitions(self) -> int:
        return 0 if self._state is None else int(self._state.step)

    @property
    def nodes(self) -> np.ndarray:
        """(n, dim) float64 node positions."""
        if self._state is None:
            return np.zeros((0, self.dim))
        return np.asarray(self._state.nodes)[:, : self.n_nodes].T.astype(np.float64)

    def _exemplar_rows(self, i: int):
        if not 0 <= i < self.n_nodes:
            raise IndexError(f"node index {i} out of range for {self.n_nodes} nodes")
        t = np.asarray(self._state.ex_time)[i]
        order = np.argsort(t, kind="stable")
        return order[t[order] >= 0]

    def exemplars(self, i: int) -> np.ndarray:
        """Node i's exemplar states S_i as an (m_i, dim) float64 array, oldest first."""
        rows = self._exemplar_rows(i)
        return np.asarray(self._state.ex_s)[:, i].T.astype(np.float64)[rows]

    def exemplar_transitions(self, i: int):
        """Node i's exemplar transitions T_i as (states (m_i, dim), actions (m_i,), next_states (m_i, dim))."""
        rows = self._exemplar_rows(i)
        return (
            np.asarray(self._state.ex_s)[:, i].T.astype(np.float64)[rows],
            np.asarray(self._state.ex_action)[i][rows],
            np.asarray(self._state.ex_next)[:, i].T.astype(np.float64)[rows],
        )

    def transition_graph(self) -> TransitionGraph:
        """Edges v -> NN_{V∖{v}}(s') for every exemplar transition (s, a, s') of every node v (§3.2.1)."""
        n = self.n_nodes
        if n < 2:  # V∖{v} is empty: no edges
            empty = np.zeros(0, np.int64)
            return TransitionGraph.from_edges(self.nodes, empty, empty, empty, self.n_actions)
        nodes32 = np.asarray(self._state.nodes)[:, :n].T
        t = np.asarray(self._state.ex_time)[:n]
        src, slot = np.nonzero(t >= 0)
        nxt = np.asarray(self._state.ex_next)[:, :n].transpose(1, 2, 0)[src, slot]
        act = np.asarray(self._state.ex_action)[:n][src, slot]
        # The two nearest nodes of each s' (a k-d tree: ~50x faster than a dense search at 500 nodes); the nearest
        # one that is not v itself is the edge's end.
        _, nn2 = cKDTree(nodes32.astype(np.float64)).query(nxt.astype(np.float64), k=2)
        dst = np.where(nn2[:, 0] == src, nn2[:, 1], nn2[:, 0]).astype(np.int64)
        return TransitionGraph.from_edges(self.nodes, src, dst, act, self.n_actions)

    # ------------------------------------------------------------------ persistence
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The whole state as plain numpy arrays (round-trips through `from_arrays`)."""
        n = self.n_nodes
        st = self._state if self._state is not None else init_state(np.zeros(self.dim), 1, self.config.n_exemplars)
        # To numpy first, then slice: slicing the device arrays to a new n each time compiled a slice per call
        # (measured: 0.27 s per graph, 10 s of a 50 000-step development run with snapshots).
        st = jax.device_get(st)
        return {
            "dim": np.asarray(self.dim),
            "alpha": np.asarray(self.config.alpha),
            "zeta": np.asarray(self.config.zeta),
            "n_exemplars": np.asarray(self.config.n_exemplars),
            "capacity": np.asarray(self.capacity),
            "n_actions": np.asarray(self.n_actions),
            "step": np.asarray(st.step),
            "nodes": np.asarray(st.nodes)[:, :n].T,  # (n, dim)
            "ex_s": np.asarray(st.ex_s)[:, :n].transpose(1, 2, 0),  # (n, n_v, dim)
            "ex_next": np.asarray(st.ex_next)[:, :n].transpose(1, 2, 0),
            "ex_action": np.asarray(st.ex_action)[:n],
            "ex_time": np.asarray(st.ex_time)[:n],
            "ex_d2": np.asarray(st.ex_d2)[:n],
        }

    def checkpoint_arrays(self) -> dict[str, np.ndarray]:
        """`to_arrays` plus what makes a graph read back with `from_arrays` continue bit for bit: `node_r2` (n,), the
        nodes' cached radii (upper bounds after hand-overs, which `from_arrays` otherwise recomputes exactly), and
        `bucket` (), the node slots of its arrays."""
        out = self.to_arrays()
        if self._state is not None:
            out["node_r2"] = np.asarray(jax.device_get(self._state.node_r2))[: self.n_nodes]
            out["bucket"] = np.asarray(self._state.capacity)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict) -> IFIGE:
        """The graph `to_arrays` or `checkpoint_arrays` wrote (with their `node_r2` and `bucket` where given)."""
        g = cls(
            int(arrays["dim"]),
            alpha=float(arrays["alpha"]),
            zeta=float(arrays["zeta"]),
            n_exemplars=int(arrays["n_exemplars"]),
            capacity=int(arrays["capacity"]),
            n_actions=int(arrays["n_actions"]),
        )
        nodes = np.asarray(arrays["nodes"], np.float32)
        n = nodes.shape[0]
        if nodes.ndim != 2 or nodes.shape[1] != g.dim or n > g.capacity:
            raise ValueError(f"nodes must have shape (n <= {g.capacity}, {g.dim}), got {nodes.shape}")
        if n == 0:
            return g
        bucket = int(arrays["bucket"]) if "bucket" in arrays else _round_capacity(n, g.capacity)
        if not n <= bucket <= g.capacity:
            raise ValueError(f"bucket must lie in [{n}, {g.capacity}] for {n} nodes, got {bucket}")
        r2 = np.asarray(arrays["node_r2"], np.float32) if "node_r2" in arrays else _radii(arrays["ex_time"],
                                                                                           arrays["ex_d2"])
        st = init_state(nodes[0], bucket, g.config.n_exemplars)
        g._state = st.replace(
            nodes=st.nodes.at[:, :n].set(nodes.T),
            valid=st.valid.at[:n].set(True),
            n_nodes=jnp.asarray(n, jnp.int32),
            ex_s=st.ex_s.at[:, :n].set(np.asarray(arrays["ex_s"], np.float32).transpose(2, 0, 1)),
            ex_next=st.ex_next.at[:, :n].set(np.asarray(arrays["ex_next"], np.float32).transpose(2, 0, 1)),
            ex_action=st.ex_action.at[:n].set(np.asarray(arrays["ex_action"], np.int32)),
            ex_time=st.ex_time.at[:n].set(np.asarray(arrays["ex_time"], np.int32)),
            ex_d2=st.ex_d2.at[:n].set(np.asarray(arrays["ex_d2"], np.float32)),
            node_r2=st.node_r2.at[:n].set(r2),
            step=jnp.asarray(int(arrays["step"]), jnp.int32),
        )
        return g

    def save(self, path: str | os.PathLike) -> None:
        """Write the state to an .npz file (plain arrays; written to a temporary name, then renamed)."""
        path = os.fspath(path)
        tmp = path + ".tmp.npz"
        np.savez(tmp, **self.to_arrays())
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> IFIGE:
        with np.load(os.fspath(path), allow_pickle=False) as f:
            return cls.from_arrays({k: f[k] for k in f.files})
