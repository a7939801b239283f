"""The configs of the octopus skill agent (paper §4.2): its skills (`OctopusSkillConfig`), developmental period
(`OctopusDevelopmentConfig`) and task phase (`OctopusTaskConfig`). Defaults are the paper's values (§4.2.2,
§4.2.3) or decisions [D] named in docs/octopus.md; every field is checked on construction."""

from __future__ import annotations

import dataclasses
from typing import Any

from imrl_jax.config import (
    check_bool,
    check_choice,
    check_int,
    check_nested,
    check_range,
    from_dict,
    to_dict,
)
from imrl_jax.envs.octopus import TARGETS
from imrl_jax.graph.ifige import IFIGEConfig
from imrl_jax.learn import es
from imrl_jax.motivation.novelty import NoveltyConfig


@dataclasses.dataclass(frozen=True)
class OctopusSkillConfig:
    """The option learners and the exploration option (paper §4.2.2)."""

    interrupt_steps: int = 10  # §4.2.2: an option is interrupted after 10 steps
    step_reward: float = -1.0  # §4.2.2: pseudo-reward −1 per step
    failure_reward: float = -100.0  # §4.2.2: −100 when the option terminates unsuccessfully (replacing the −1) [D]
    n_evals: int = 10  # §4.2.2: each weight vector evaluated 10 times
    mu: int = 16  # §4.2.2: (16+40)-ES
    lam: int = 40
    sigma_init: float = 1.0  # [D] (docs/octopus.md): the ES's initial standard deviation
    explore_beta: float = 0.1  # §4.2.2: the exploration option ends with probability 0.1 per step
    # [D] one uniform random action held for the whole invocation of the exploration option (mean 10 steps); a new
    # one every step barely moves the arm (2-4 graph nodes in 50 000 steps, docs/octopus.md)
    explore_hold: bool = True

    def __post_init__(self):
        name = "OctopusSkillConfig"
        for f in ("interrupt_steps", "n_evals", "mu", "lam"):
            check_int(name, f, getattr(self, f), lo=1)
        check_range(name, "step_reward", self.step_reward)
        check_range(name, "failure_reward", self.failure_reward)
        check_range(name, "sigma_init", self.sigma_init, lo=0.0, lo_open=True)
        check_range(name, "explore_beta", self.explore_beta, lo=0.0, hi=1.0, lo_open=True)
        check_bool(name, "explore_hold", self.explore_hold)

    @property
    def es_params(self) -> es.ESParams:
        return es.ESParams(sigma_init=self.sigma_init, mu=self.mu, lam=self.lam)


@dataclasses.dataclass(frozen=True)
class TopLevelConfig:
    """The policy over options: linear Q over the scaled state plus a bias (paper §4.2.2)."""

    gamma: float = 0.99  # §4.2.2
    epsilon: float = 0.01  # §4.2.2
    lr: float = 0.1  # §4.2.2; [D] as a normalised (NLMS) step: plain LMS at 0.1 diverges on 99 inputs

    def __post_init__(self):
        name = "TopLevelConfig"
        check_range(name, "gamma", self.gamma, lo=0.0, hi=1.0)
        check_range(name, "epsilon", self.epsilon, lo=0.0, hi=1.0)
        check_range(name, "lr", self.lr, lo=0.0, hi=2.0, lo_open=True)  # NLMS is stable for 0 < lr < 2


@dataclasses.dataclass(frozen=True)
class OctopusDevelopmentConfig:
    """The octopus developmental period (paper §4.2.2)."""

    total_steps: int = 50_000  # §4.2.2: developmental period of 50 000 steps
    chunk_steps: int = 5_000  # steps per jitted chunk (IFIGE runs between chunks); must divide discovery_period
    discovery_period: int = 10_000  # §4.2.2: OGAHC every 10 000 steps
    psi: float = 3.0  # §4.2.2: ψ = 3.0 for the mean-shortest-path linkage
    # [D] clusters of >= 10 nodes are established (make skills, hand on labels): the graph has ~150 nodes at
    # 50 000 steps (the multi-valley's 40 of ~550 leaves two established clusters here; docs/octopus.md)
    min_cluster_size: int = 10
    absorb_fragments: bool = True  # [D] as the multi-valley: fragment nodes count as their nearest established cluster
    capacity_nodes: int = 512  # static node capacity of the skill table and the graph
    capacity_options: int = 24  # static option slots (slot 0 = exploration)
    snapshot_steps: tuple[int, ...] = (10_000, 30_000, 50_000)
    skills: OctopusSkillConfig = dataclasses.field(default_factory=OctopusSkillConfig)
    top: TopLevelConfig = dataclasses.field(default_factory=TopLevelConfig)
    # §4.2.2: novelty with b = 1, in the simulator's raw units [D] (on [0, 1]-scaled states b = 1 rewards every
    # state alike); k = 10 and |S_o| <= 2 500 as §3.3
    novelty: NoveltyConfig = dataclasses.field(default_factory=lambda: NoveltyConfig(b=1.0))
    # §4.2.2: α = 0.25, ζ = 7.5, in raw units [D] (on scaled states ζ = 7.5 never splits the first node)
    ifige: IFIGEConfig = dataclasses.field(default_factory=lambda: IFIGEConfig(alpha=0.25, zeta=7.5))

    def __post_init__(self):
        name = "OctopusDevelopmentConfig"
        check_nested(name, self, {"skills": OctopusSkillConfig, "top": TopLevelConfig, "novelty": NoveltyConfig,
                                  "ifige": IFIGEConfig})
        for f in ("total_steps", "chunk_steps", "discovery_period", "min_cluster_size", "capacity_nodes"):
            check_int(name, f, getattr(self, f), lo=1)
        check_int(name, "capacity_options", self.capacity_options, lo=2)
        check_range(name, "psi", self.psi, lo=0.0, lo_open=True)
        check_bool(name, "absorb_fragments", self.absorb_fragments)
        if self.total_steps % self.chunk_steps:
            raise ValueError(f"{name}.total_steps={self.total_steps} must be a multiple of chunk_steps="
                             f"{self.chunk_steps}")
        if self.discovery_period % self.chunk_steps:
            raise ValueError(f"{name}.chunk_steps={self.chunk_steps} must divide discovery_period="
                             f"{self.discovery_period} (skills change only between chunks)")
        if not isinstance(self.snapshot_steps, tuple | list):
            raise TypeError(f"{name}.snapshot_steps must be a tuple of steps, got {self.snapshot_steps!r}")
        for i, s in enumerate(self.snapshot_steps):
            check_int(name, f"snapshot_steps[{i}]", s, lo=1)
        bad = [s for s in self.snapshot_steps if s % self.chunk_steps or s > self.total_steps]
        if bad:
            raise ValueError(f"{name}.snapshot_steps must hold multiples of chunk_steps={self.chunk_steps} in "
                             f"(0, total_steps={self.total_steps}], got {bad}")

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> OctopusDevelopmentConfig:
        return from_dict(OctopusDevelopmentConfig, data)


@dataclasses.dataclass(frozen=True)
class OctopusTaskConfig:
    """The octopus task phase (paper §4.2.3): reaching targets A, B, C."""

    n_episodes: int = 1_000  # [D] Fig. 10's episode count is not stated
    max_steps: int = 1_000  # §4.2.3: an episode ends at the target or after 1 000 steps
    chunk_steps: int = 2_000  # agent steps per jitted chunk (lanes that are done idle until the batch is)
    targets: tuple[str, ...] = ("A", "B", "C")
    learn_skills: bool = True  # §4.2.3: option policies keep learning from pseudo-reward during tasks
    top: TopLevelConfig = dataclasses.field(default_factory=TopLevelConfig)

    def __post_init__(self):
        name = "OctopusTaskConfig"
        check_nested(name, self, {"top": TopLevelConfig})
        for f in ("n_episodes", "max_steps", "chunk_steps"):
            check_int(name, f, getattr(self, f), lo=1)
        if not isinstance(self.targets, tuple | list) or not self.targets:
            raise TypeError(f"{name}.targets must be a non-empty tuple of target names, got {self.targets!r}")
        for t in self.targets:
            check_choice(name, "targets", t, tuple(TARGETS))
        check_bool(name, "learn_skills", self.learn_skills)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> OctopusTaskConfig:
        return from_dict(OctopusTaskConfig, data)
