"""The configs of the developmental period (paper §4.1.2): `DevelopmentConfig` with its nested `OGAHCConfig`;
defaults are the paper's multi-valley values, and every field is checked on construction (docs/development.md)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from imrl_jax.agents.protocol import check_qlearning
from imrl_jax.config import (
    ConfigTypeError,
    check_bool,
    check_choice,
    check_int,
    check_ints,
    check_nested,
    check_range,
    from_dict,
    to_dict,
)
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.graph.ifige import IFIGEConfig
from imrl_jax.graph.ogahc import LINKAGES, PRUNE_BY
from imrl_jax.graph.ogahc import _check_psi as check_psi
from imrl_jax.learn import options
from imrl_jax.learn.options import OptionConfig
from imrl_jax.learn.qlearning import QLearningConfig
from imrl_jax.motivation import base as motivation_base
from imrl_jax.motivation.competence_progress import CompetenceProgressConfig
from imrl_jax.motivation.novelty import NoveltyConfig
from imrl_jax.motivation.prediction_error import PredictionErrorConfig


@dataclasses.dataclass(frozen=True)
class OGAHCConfig:
    """Skill discovery by OGAHC (paper §4.1.2)."""

    linkage: str = "random_walk"  # §3.2.2: random-walk crossing probability for the multi-valley
    psi: float | None = None  # §4.1.2: ψ = −0.075; None = the linkage's default in imrl_jax.graph.ogahc
    period: int = 5_000  # §4.1.2: skill discovery every 5 000 steps
    min_cluster_size: int = 40  # [D] 40 rather than 20: more robust (docs/ogahc.md study)
    absorb_fragments: bool = True  # [D] skills see fragment nodes as part of the nearest established cluster
    # [D] the skill rule (docs/ogahc.md): accumulated pooled exemplar transitions >= min_skill_count and
    # >= skill_ratio x the strongest pair of either cluster; `prune`: only relative neighbours (no third cluster
    # joined to both more strongly). 0 and True rather than the earlier 0.15 and False: 8 adjacent skills on
    # 13 of 20 novelty runs instead of 5 on the same graphs
    min_skill_count: float = 10.0
    skill_ratio: float = 0.0
    prune: bool = True
    # [D] splits the current graph contradicts are undone (docs/ogahc.md): a valley split at an earlier call joins
    # again once the agent's graph connects its halves
    undo_splits: bool = True
    # [D] (docs/ogahc.md) relative neighbours judged by the distances of the cluster centres, not by the crossings
    # counted so far (those follow how often the agent practised a pair, and keep contacts of early, ragged
    # partitions); §4.1.1: one skill per pair of adjacent valleys
    prune_by: str = "centres"
    # [D] (docs/ogahc.md) §3.2.2 constraints only from nodes inside a previous cluster: a boundary drawn on an
    # earlier, sparser graph is redrawn on the current one
    core_constraints: bool = True
    # [D] (docs/ogahc.md) §3.2.2's pre-partition as the start of the agglomeration: the constrained nodes of one
    # established cluster start merged, so a cluster, once established, does not split later
    keep_cores: bool = dataclasses.field(default=False, metadata={"added": True})
    # A variant, off (docs/graph.md): each node's exemplar transitions weighted so that every action it holds counts
    # alike (`transition_graph.action_balanced`), the crossing probabilities of a walk under random actions rather
    # than under the skills being practised where the exemplars were gathered; no gain in one-call clusterings
    balance_actions: bool = dataclasses.field(default=False, metadata={"added": True})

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
        check_range(name, "min_skill_count", self.min_skill_count, lo=0.0, lo_open=True)
        check_range(name, "skill_ratio", self.skill_ratio, lo=0.0, hi=1.0)
        check_bool(name, "prune", self.prune)
        check_bool(name, "undo_splits", self.undo_splits)
        check_choice(name, "prune_by", self.prune_by, PRUNE_BY)
        check_bool(name, "core_constraints", self.core_constraints)
        check_bool(name, "keep_cores", self.keep_cores)
        check_bool(name, "balance_actions", self.balance_actions)


RECHOICE = ("always", "changed")  # DevelopmentConfig.rechoice
GRAPH_SCALES = ("valley", "layout")  # DevelopmentConfig.graph_scale
GRAPH_TRANSITIONS = ("all", "exploration")  # DevelopmentConfig.graph_transitions


@dataclasses.dataclass(frozen=True)
class DevelopmentConfig:
    """The developmental period; defaults are the paper's multi-valley values (docs/learn.md) except where a
    comment says deviation (the table in docs/tasks.md)."""

    total_steps: int = 150_000  # §4.1.2 / Fig. 5: 1.5·10⁵ developmental steps
    motivation: str = "novelty"  # §3.3: "novelty", "prediction_error"; "competence_progress" (docs/progress.md)
    n_valleys: int = 2  # §4.1.1: 2 × 2 valleys
    chunk_steps: int = 5_000  # steps per jitted chunk; must divide ogahc.period
    window: int = 1_000  # steps per metric window (must divide chunk_steps)
    top_resolutions: tuple[int, ...] = (5, 5, 3, 3)  # §4.1.2: top-level policy 5²·3² tiles
    top_init_value: float = 0.0  # §4.1.2: top-level values initialised to 0
    # Static capacities per 2 × 2 block of valleys: a layout of n × n valleys gets ⌈value · n² / 4⌉
    # (`node_capacity`, `option_capacity`), so a larger layout is not cut off at the paper's domain's sizes.
    capacity_nodes: int = 1024  # node capacity of the skill table / IFIGE graph
    capacity_options: int = 32  # option slots (slot 0 = exploration)
    snapshot_steps: tuple[int, ...] = (10_000, 30_000, 50_000, 100_000, 150_000)  # for the task phase
    graph_steps: tuple[int, ...] = (20_000, 30_000, 50_000)  # graphs kept for Fig. 4
    # What a discovery call does to the running option (the paper does not say): "always" ends it and the top level
    # chooses anew without updating it; "changed" lets it run on unless its slot got a new skill or lost its skill
    # (then the top level chooses anew at the current state).
    rechoice: str = dataclasses.field(default="always", metadata={"added": True})
    # Which transitions IFIGE sees: "all" (§3.2.2: "for any encountered transition"), or "exploration": only the
    # exploration option's, so the graph's edges follow the domain under random actions, not a practised skill.
    graph_transitions: str = dataclasses.field(default="all", metadata={"added": True})
    # The graph's coordinates (IFIGE, OGAHC, the skills' nearest node): "valley" scales the positions per valley,
    # one valley spacing = ½ unit on every layout (`MultiValley.graph_scale`), so ζ and the node density per valley
    # are the 2 × 2 domain's on any n × n; "layout" uses the agent's [0, 1] view of the whole layout (coarser per
    # valley as n grows). Identical on the paper's 2 × 2 domain.
    graph_scale: str = dataclasses.field(default="valley", metadata={"added": True})
    # [D] factors on top of graph_scale for the (positions, velocities) of the graph's coordinates; (1, 1) is the
    # [0, 1]-scaled 2 × 2 domain. (1.4, 0.7): IFIGE nodes (ζ = 0.3, §4.1.2) 1.4× narrower in position and 1.4×
    # wider in velocity, at 0.96 of the volume, so a node no longer straddles a ridge: the four valleys and their 8
    # skills on 19 / 18 of 20 seeds instead of 17 / 17 (docs/ogahc.md). Runs written before had (1, 1).
    graph_weights: tuple[float, float] = dataclasses.field(default=(1.4, 0.7),
                                                           metadata={"added": True, "legacy": (1.0, 1.0)})
    options: OptionConfig = dataclasses.field(default_factory=OptionConfig)
    qlearning: QLearningConfig = dataclasses.field(default_factory=QLearningConfig)
    novelty: NoveltyConfig = dataclasses.field(default_factory=NoveltyConfig)
    prediction_error: PredictionErrorConfig = dataclasses.field(default_factory=PredictionErrorConfig)
    ifige: IFIGEConfig = dataclasses.field(default_factory=IFIGEConfig)
    ogahc: OGAHCConfig = dataclasses.field(default_factory=OGAHCConfig)
    # Added after runs were cached: at its default it is left out of the config's hash and identity.
    competence_progress: CompetenceProgressConfig = dataclasses.field(default_factory=CompetenceProgressConfig,
                                                                      metadata={"added": True})

    def __post_init__(self):
        name = "DevelopmentConfig"
        nested = {"options": OptionConfig, "qlearning": QLearningConfig, "novelty": NoveltyConfig,
                  "prediction_error": PredictionErrorConfig, "ifige": IFIGEConfig, "ogahc": OGAHCConfig,
                  "competence_progress": CompetenceProgressConfig}
        check_nested(name, self, nested)
        if not isinstance(self.motivation, str):
            raise ConfigTypeError(f"{name}.motivation must be a string, got {self.motivation!r}")
        motivation_base.get(self.motivation)  # raises for an unknown name
        if self.rechoice not in RECHOICE:
            raise ValueError(f"{name}.rechoice must be one of {', '.join(RECHOICE)}, got {self.rechoice!r}")
        if self.graph_transitions not in GRAPH_TRANSITIONS:
            raise ValueError(f"{name}.graph_transitions must be one of {', '.join(GRAPH_TRANSITIONS)}, got "
                             f"{self.graph_transitions!r}")
        if (not isinstance(self.graph_weights, tuple | list) or len(self.graph_weights) != 2
                or not all(isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x) and x > 0
                           for x in self.graph_weights)):
            raise ValueError(f"{name}.graph_weights must be two finite numbers > 0 (positions, velocities), got "
                             f"{self.graph_weights!r}")
        if self.graph_scale not in GRAPH_SCALES:
            raise ValueError(f"{name}.graph_scale must be one of {', '.join(GRAPH_SCALES)}, got {self.graph_scale!r}")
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
    def node_capacity(self) -> int:
        """Node capacity of this layout's graphs and skill tables: ⌈capacity_nodes · n_valleys² / 4⌉, at least
        capacity_nodes."""
        return max(self.capacity_nodes, -(-self.capacity_nodes * self.n_valleys**2 // 4))

    @property
    def option_capacity(self) -> int:
        """Option slots of this layout: ⌈capacity_options · n_valleys² / 4⌉, at least capacity_options."""
        return max(self.capacity_options, -(-self.capacity_options * self.n_valleys**2 // 4))

    def graph_scale_vector(self) -> np.ndarray | None:
        """(4,) float32 per-dimension factors from the agent's scaled state to the graph's coordinates, or None
        where they are all 1 (the 2 × 2 domain, or graph_scale "layout": the graph is the scaled state itself)."""
        pos, vel = self.graph_weights
        w = (np.ones(4, np.float32) if self.graph_scale == "layout" else MultiValley(self.n_valleys).graph_scale)
        w = w * np.array([pos, pos, vel, vel], np.float32)
        return None if np.all(w == 1.0) else w

    @property
    def motivation_config(self):
        """The config of the mechanism named by `motivation` (the nested field of that name)."""
        return {"novelty": self.novelty, "prediction_error": self.prediction_error,
                "competence_progress": self.competence_progress}[self.motivation]

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> DevelopmentConfig:
        return from_dict(DevelopmentConfig, data)
