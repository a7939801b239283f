"""Impossible inputs raise before anything is compiled or computed, and name what is wrong.

Every config dataclass checks its fields on construction (the class, the field, the value and the rule in the
message; the full dotted path through `with_overrides` and `from_dict`); the domains' parameters too, but only where
they are concrete (inside jit and vmap they are tracers); the domains' steps refuse bad actions and tasks outside
jit; a state with a NaN or an infinity is flagged in `info["nonfinite"]`; stepping on after `terminated` continues
the dynamics. Valid edge values and the paper's defaults construct.
"""

import importlib.util
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.agents.development import DevelopmentConfig, OGAHCConfig
from imrl_jax.agents.flat import FlatConfig
from imrl_jax.agents.protocol import PhaseConfig
from imrl_jax.agents.skill_agent import TaskConfig
from imrl_jax.config import ConfigTypeError, check_range, from_dict, to_dict, with_overrides
from imrl_jax.envs import octopus
from imrl_jax.envs.gym import MultiValleyGym
from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.graph.ifige import IFIGE, IFIGEConfig
from imrl_jax.learn.options import OptionConfig
from imrl_jax.learn.qlearning import QLearningConfig
from imrl_jax.motivation.novelty import NoveltyConfig
from imrl_jax.motivation.prediction_error import PredictionErrorConfig
from imrl_jax.sweep import read_sweep

ROOT = Path(__file__).resolve().parents[1]
NAN, INF = float("nan"), float("inf")
OctParams = octopus.EnvParams

# (config class, keyword arguments, exception, regex of the message)
CONFIG_CASES = [
    # QLearningConfig: gamma, epsilon in [0, 1], lr finite >= 0
    (QLearningConfig, dict(lr=NAN), ValueError, r"^QLearningConfig\.lr must be a finite number >= 0, got nan$"),
    (QLearningConfig, dict(lr=-0.5), ValueError, r"^QLearningConfig\.lr must be a finite number >= 0, got -0\.5$"),
    (QLearningConfig, dict(lr=INF), ValueError, r"QLearningConfig\.lr .* got inf"),
    (QLearningConfig, dict(epsilon=2), ValueError,
     r"^QLearningConfig\.epsilon must be a finite number in \[0, 1\], got 2$"),
    (QLearningConfig, dict(epsilon=-0.01), ValueError, r"QLearningConfig\.epsilon .*\[0, 1\]"),
    (QLearningConfig, dict(gamma=1.5), ValueError,
     r"^QLearningConfig\.gamma must be a finite number in \[0, 1\], got 1\.5$"),
    (QLearningConfig, dict(gamma=NAN), ValueError, r"QLearningConfig\.gamma .* got nan"),
    (QLearningConfig, dict(gamma="high"), TypeError, r"QLearningConfig\.gamma must be .* got 'high'"),
    (TaskConfig, dict(qlearning=QLearningConfig(epsilon=True)), TypeError,
     r"TaskConfig\.qlearning\.epsilon .* got True"),  # a bool leaf passes QLearningConfig (jax puts bools there)
    (DevelopmentConfig, dict(qlearning=QLearningConfig(lr=True)), TypeError, r"DevelopmentConfig\.qlearning\.lr"),
    # OptionConfig
    (OptionConfig, dict(beta=1.5), ValueError, r"^OptionConfig\.beta must be a finite number in \[0, 1\], got 1\.5$"),
    (OptionConfig, dict(beta=NAN), ValueError, r"OptionConfig\.beta .* got nan"),
    (OptionConfig, dict(step_reward=INF), ValueError, r"^OptionConfig\.step_reward must be a finite number, got inf$"),
    (OptionConfig, dict(failure_reward=NAN), ValueError, r"OptionConfig\.failure_reward must be a finite number"),
    (OptionConfig, dict(init_value=-INF), ValueError, r"OptionConfig\.init_value must be a finite number"),
    (OptionConfig, dict(resolutions=(7, 0, 5, 5)), ValueError,
     r"^OptionConfig\.resolutions\[1\] must be an integer >= 1, got 0$"),
    (OptionConfig, dict(resolutions=(7.5, 7, 5, 5)), TypeError, r"OptionConfig\.resolutions\[0\] must be an integer"),
    (OptionConfig, dict(resolutions=()), TypeError, r"OptionConfig\.resolutions must be a non-empty tuple"),
    (OptionConfig, dict(n_tilings=0), ValueError, r"^OptionConfig\.n_tilings must be an integer >= 1, got 0$"),
    (OptionConfig, dict(gamma=1.5), ValueError,
     r"^OptionConfig\.gamma must be None or a finite number in \[0, 1\], got 1\.5$"),
    (OptionConfig, dict(gamma="0.9"), TypeError, r"OptionConfig\.gamma"),
    (OptionConfig, dict(trace_lambda=-0.1), ValueError, r"OptionConfig\.trace_lambda .*\[0, 1\], got -0\.1"),
    (OptionConfig, dict(trace_min=0.0), ValueError,
     r"^OptionConfig\.trace_min must be a finite number in \(0, 1\], got 0\.0$"),
    (OptionConfig, dict(trace_lambda=0.5, intra_option=True), ValueError, r"trace_lambda > 0 does not combine"),
    (OptionConfig, dict(intra_option=1), TypeError, r"^OptionConfig\.intra_option must be True or False, got 1$"),
    (OptionConfig, dict(trace_lambda=1.0, gamma=1.0), ValueError, r"never decays"),
    # NoveltyConfig, PredictionErrorConfig
    (NoveltyConfig, dict(k=0), ValueError, r"^NoveltyConfig\.k must be an integer >= 1, got 0$"),
    (NoveltyConfig, dict(k=2.0), TypeError, r"NoveltyConfig\.k must be an integer >= 1, got 2\.0"),
    (NoveltyConfig, dict(b=0.0), ValueError, r"^NoveltyConfig\.b must be a finite number > 0, got 0\.0$"),
    (NoveltyConfig, dict(b=NAN), ValueError, r"NoveltyConfig\.b .* got nan"),
    (NoveltyConfig, dict(capacity=5), ValueError, r"^NoveltyConfig\.capacity must be >= NoveltyConfig\.k = 10, got 5$"),
    (NoveltyConfig, dict(capacity=0, k=1), ValueError, r"NoveltyConfig\.capacity must be an integer >= 1"),
    (NoveltyConfig, dict(n_candidates=0), ValueError, r"NoveltyConfig\.n_candidates must be an integer >= 1"),
    (NoveltyConfig, dict(exact="yes"), TypeError, r"NoveltyConfig\.exact must be True or False"),
    (PredictionErrorConfig, dict(sigma=0.0), ValueError, r"^PredictionErrorConfig\.sigma must be a finite number > 0"),
    (PredictionErrorConfig, dict(sigma=-1e4), ValueError, r"PredictionErrorConfig\.sigma .* got -10000"),
    (PredictionErrorConfig, dict(sigma=INF), ValueError, r"PredictionErrorConfig\.sigma"),
    (PredictionErrorConfig, dict(k=0), ValueError, r"PredictionErrorConfig\.k must be an integer >= 1, got 0"),
    (PredictionErrorConfig, dict(capacity=3), ValueError, r"PredictionErrorConfig\.capacity must be >= .*k = 10"),
    # IFIGEConfig
    (IFIGEConfig, dict(alpha=0.0), ValueError, r"^IFIGEConfig\.alpha must be a finite number in \(0, 1\], got 0\.0$"),
    (IFIGEConfig, dict(alpha=1.5), ValueError, r"IFIGEConfig\.alpha"),
    (IFIGEConfig, dict(alpha=NAN), ValueError, r"IFIGEConfig\.alpha .* got nan"),
    (IFIGEConfig, dict(zeta=0.0), ValueError, r"^IFIGEConfig\.zeta must be a finite number > 0, got 0\.0$"),
    (IFIGEConfig, dict(zeta=INF), ValueError, r"IFIGEConfig\.zeta"),
    (IFIGEConfig, dict(n_exemplars=1), ValueError, r"^IFIGEConfig\.n_exemplars must be an integer >= 2, got 1$"),
    (IFIGEConfig, dict(n_exemplars=2.5), TypeError, r"IFIGEConfig\.n_exemplars must be an integer"),
    # OGAHCConfig
    (OGAHCConfig, dict(period=0), ValueError, r"^OGAHCConfig\.period must be an integer >= 1, got 0$"),
    (OGAHCConfig, dict(linkage="ward"), ValueError,
     r"^OGAHCConfig\.linkage must be one of \('random_walk', 'mean_shortest_path'\), got 'ward'$"),
    (OGAHCConfig, dict(psi=0.1), ValueError, r"^OGAHCConfig\.psi: .*random_walk.*\[-1, 0\), got 0\.1"),
    (OGAHCConfig, dict(linkage="mean_shortest_path", psi=-0.075), ValueError,
     r"^OGAHCConfig\.psi: .*mean_shortest_path.*> 0, got -0\.075"),
    (OGAHCConfig, dict(psi=NAN), ValueError, r"OGAHCConfig\.psi must be None or a finite number, got nan"),
    (OGAHCConfig, dict(min_cluster_size=0), ValueError, r"OGAHCConfig\.min_cluster_size must be an integer >= 1"),
    (OGAHCConfig, dict(absorb_fragments="no"), TypeError, r"OGAHCConfig\.absorb_fragments must be True or False"),
    # DevelopmentConfig
    (DevelopmentConfig, dict(snapshot_steps=(12_345,)), ValueError,
     r"^DevelopmentConfig\.snapshot_steps must hold multiples of chunk_steps=5000 in \(0, total_steps=150000\]"),
    (DevelopmentConfig, dict(snapshot_steps=(155_000,)), ValueError, r"DevelopmentConfig\.snapshot_steps .*155000"),
    (DevelopmentConfig, dict(snapshot_steps=(0,)), ValueError,
     r"^DevelopmentConfig\.snapshot_steps\[0\] must be an integer >= 1, got 0$"),
    (DevelopmentConfig, dict(graph_steps=(2_500,)), ValueError, r"DevelopmentConfig\.graph_steps must hold multiples"),
    (DevelopmentConfig, dict(snapshot_steps=10_000), TypeError, r"DevelopmentConfig\.snapshot_steps must be a tuple"),
    (DevelopmentConfig, dict(total_steps=152_000), ValueError,
     r"DevelopmentConfig\.total_steps=152000 must be a multiple of chunk_steps=5000"),
    (DevelopmentConfig, dict(total_steps=0), ValueError, r"^DevelopmentConfig\.total_steps must be an integer >= 1"),
    (DevelopmentConfig, dict(total_steps=150_000.0), TypeError, r"DevelopmentConfig\.total_steps must be an integer"),
    (DevelopmentConfig, dict(chunk_steps=3_000), ValueError, r"chunk_steps=3000 must divide the discovery period"),
    (DevelopmentConfig, dict(window=3_000), ValueError, r"DevelopmentConfig\.window=3000 must divide chunk_steps"),
    (DevelopmentConfig, dict(ogahc=OGAHCConfig(period=7_500)), ValueError, r"must divide the discovery period"),
    (DevelopmentConfig, dict(motivation="curiosity"), ValueError, r"unknown motivation 'curiosity'"),
    (DevelopmentConfig, dict(capacity_options=1), ValueError, r"DevelopmentConfig\.capacity_options must be >= 2"),
    (DevelopmentConfig, dict(capacity_nodes=0), ValueError, r"DevelopmentConfig\.capacity_nodes must be an integer"),
    (DevelopmentConfig, dict(n_valleys=0), ValueError, r"DevelopmentConfig\.n_valleys must be an integer >= 1"),
    (DevelopmentConfig, dict(top_resolutions=(5, 5, 3)), ValueError, r"DevelopmentConfig\.top_resolutions must hold 4"),
    (DevelopmentConfig, dict(top_init_value=NAN), ValueError, r"DevelopmentConfig\.top_init_value must be a finite"),
    (DevelopmentConfig, dict(options=OptionConfig(resolutions=(7, 7))), ValueError,
     r"DevelopmentConfig\.options\.resolutions must hold 4"),
    (DevelopmentConfig, dict(qlearning={"gamma": 0.9}), TypeError,
     r"DevelopmentConfig\.qlearning must be a QLearningConfig, got dict"),
    (DevelopmentConfig, dict(options=OptionConfig(trace_lambda=1.0, gamma=None), qlearning=QLearningConfig(gamma=1.0)),
     ValueError, r"DevelopmentConfig\.options: .*never decays"),
    # PhaseConfig, TaskConfig, FlatConfig
    (PhaseConfig, dict(n_episodes=0), ValueError, r"PhaseConfig\.n_episodes must be a positive integer"),
    (PhaseConfig, dict(chunk_steps=0), ValueError, r"PhaseConfig\.chunk_steps"),
    (PhaseConfig, dict(task_subset=(0, 0)), ValueError, r"PhaseConfig\.task_subset must hold distinct"),
    (PhaseConfig, dict(max_total_steps=-1), ValueError, r"PhaseConfig\.max_total_steps"),
    (PhaseConfig, dict(timeout_reset=1), TypeError, r"PhaseConfig\.timeout_reset must be True or False"),
    (PhaseConfig, dict(env={"thrust": 0.001}), TypeError, r"PhaseConfig\.env must be an EnvParams"),
    (PhaseConfig, dict(env=EnvParams(thrust=np.float32(0.001))), TypeError,
     r"PhaseConfig\.env\.thrust must be a finite number > 0"),
    (TaskConfig, dict(top_resolutions=(5, 5, 3)), ValueError, r"TaskConfig\.top_resolutions must hold 4"),
    (TaskConfig, dict(top_init_value=INF), ValueError, r"TaskConfig\.top_init_value must be a finite number"),
    (TaskConfig, dict(learn_options="yes"), TypeError, r"TaskConfig\.learn_options must be True or False"),
    (TaskConfig, dict(primitives=1), TypeError, r"TaskConfig\.primitives must be True or False"),
    (TaskConfig, dict(qlearning=OptionConfig()), TypeError, r"TaskConfig\.qlearning must be a QLearningConfig"),
    (TaskConfig, dict(options=OptionConfig(resolutions=(7, 7, 5))), ValueError,
     r"TaskConfig\.options\.resolutions must hold 4"),
    (TaskConfig, dict(qlearning=QLearningConfig(lr=np.float32(1.0))), TypeError, r"TaskConfig\.qlearning\.lr"),
    (FlatConfig, dict(n_tilings=0), ValueError, r"^FlatConfig\.n_tilings must be an integer >= 1, got 0$"),
    (FlatConfig, dict(init_value=NAN), ValueError, r"FlatConfig\.init_value must be a finite number, got nan"),
    (FlatConfig, dict(resolutions=(7, 7, 5)), ValueError, r"FlatConfig\.resolutions must hold 4"),
    (FlatConfig, dict(trace_lambda=1.2), ValueError, r"FlatConfig\.trace_lambda must be a finite number in \[0, 1\]"),
    (FlatConfig, dict(trace_min=0.0), ValueError, r"FlatConfig\.trace_min .*\(0, 1\]"),
    (FlatConfig, dict(protocol=TaskConfig()), TypeError, r"FlatConfig\.protocol must be a PhaseConfig"),
    # multi-valley EnvParams
    (EnvParams, dict(thrust=0.0), ValueError, r"^EnvParams\.thrust must be a finite number > 0, got 0\.0$"),
    (EnvParams, dict(thrust=-0.001), ValueError, r"EnvParams\.thrust"),
    (EnvParams, dict(thrust="a"), TypeError, r"EnvParams\.thrust must be a finite number > 0, got 'a'"),
    (EnvParams, dict(gravity=-0.004), ValueError, r"^EnvParams\.gravity must be a finite number >= 0, got -0\.004$"),
    (EnvParams, dict(max_speed=NAN), ValueError, r"EnvParams\.max_speed .* got nan"),
    (EnvParams, dict(floor_half_width=0.0), ValueError, r"EnvParams\.floor_half_width must be a finite number > 0"),
    (EnvParams, dict(goal_speed=INF), ValueError, r"EnvParams\.goal_speed .* got inf"),
    (EnvParams, dict(max_steps_in_episode=0), ValueError,
     r"^EnvParams\.max_steps_in_episode must be an integer >= 1, got 0$"),
    (EnvParams, dict(max_steps_in_episode=10.5), TypeError, r"EnvParams\.max_steps_in_episode must be an integer"),
    (EnvParams, dict(thrust=np.array([0.001, -1.0])), ValueError, r"EnvParams\.thrust"),  # concrete arrays: checked
    # octopus EnvParams
    (OctParams, dict(h=0.0), ValueError, r"^EnvParams\.h must be a finite number > 0, got 0\.0$"),
    (OctParams, dict(masses=np.r_[1.0, 0.0, np.ones(11)]), ValueError,
     r"EnvParams\.masses must be a finite number > 0"),
    (OctParams, dict(masses=np.full(13, np.nan)), ValueError, r"EnvParams\.masses"),
    (OctParams, dict(target=np.array([np.nan, 1.0])), ValueError, r"EnvParams\.target must be a finite number"),
    (OctParams, dict(n_substeps=0), ValueError, r"EnvParams\.n_substeps must be an integer >= 1, got 0"),
    (OctParams, dict(max_steps_in_episode=0), ValueError, r"EnvParams\.max_steps_in_episode must be an integer >= 1"),
    (OctParams, dict(has_target="yes"), TypeError, r"EnvParams\.has_target must be True or False"),
    (OctParams, dict(drag_normal=-1.0), ValueError, r"EnvParams\.drag_normal must be a finite number >= 0"),
    (OctParams, dict(pressure=NAN), ValueError, r"EnvParams\.pressure"),
    (OctParams, dict(c_damp=INF), ValueError, r"EnvParams\.c_damp must be a finite number, got inf"),
]


@pytest.mark.parametrize("cls, kwargs, exc, pattern", CONFIG_CASES,
                         ids=[f"{c[0].__module__.split('.')[-1]}.{c[0].__name__}-{sorted(c[1])[0]}-{i}"
                              for i, c in enumerate(CONFIG_CASES)])
def test_impossible_config_value_raises_naming_it(cls, kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        cls(**kwargs)


# (config, overrides, exception, regex): the full dotted path through `with_overrides` (config files, --set)
OVERRIDE_CASES = [
    (DevelopmentConfig(), ["qlearning.gamma=1.5"], ValueError,
     r"^DevelopmentConfig\.qlearning\.gamma must be a finite number in \[0, 1\], got 1\.5$"),
    (DevelopmentConfig(), ["qlearning.lr=NaN"], ValueError, r"^DevelopmentConfig\.qlearning\.lr must be .* got nan$"),
    (DevelopmentConfig(), ["qlearning.epsilon=2"], ValueError, r"DevelopmentConfig\.qlearning\.epsilon"),
    (DevelopmentConfig(), ["novelty.k=0"], ValueError, r"^DevelopmentConfig\.novelty\.k must be an integer >= 1"),
    (DevelopmentConfig(), ["options.beta=1.5"], ValueError, r"^DevelopmentConfig\.options\.beta must be"),
    (DevelopmentConfig(), ["ogahc.period=0"], ValueError, r"^DevelopmentConfig\.ogahc\.period must be an integer"),
    (DevelopmentConfig(), ["ifige.zeta=0"], ValueError, r"^DevelopmentConfig\.ifige\.zeta must be"),
    (DevelopmentConfig(), ["prediction_error.sigma=-1"], ValueError, r"^DevelopmentConfig\.prediction_error\.sigma"),
    (DevelopmentConfig(), ["snapshot_steps=[12345]"], ValueError, r"^DevelopmentConfig\.snapshot_steps must hold"),
    (DevelopmentConfig(), ["total_steps=60000"], ValueError, r"DevelopmentConfig\.snapshot_steps .*100000"),
    (DevelopmentConfig(), ["options.resolutions=[7, 7, 0, 5]"], ValueError,
     r"^DevelopmentConfig\.options\.resolutions\[2\] must be an integer >= 1, got 0$"),
    (DevelopmentConfig(), ["qlearning.gamma=high"], TypeError, r"^DevelopmentConfig\.qlearning\.gamma expects"),
    (TaskConfig(), ["qlearning.gamma=1.5"], ValueError, r"^TaskConfig\.qlearning\.gamma must be a finite number in"),
    (TaskConfig(), ["protocol.env.thrust=0"], ValueError, r"^TaskConfig\.protocol\.env\.thrust must be"),
    (TaskConfig(), ["protocol.env.max_steps_in_episode=0"], ValueError,
     r"^TaskConfig\.protocol\.env\.max_steps_in_episode must be an integer >= 1, got 0$"),
    (TaskConfig(), ["options.gamma=2"], ValueError, r"^TaskConfig\.options\.gamma must be None or"),
    (FlatConfig(), ["qlearning.epsilon=-1"], ValueError, r"^FlatConfig\.qlearning\.epsilon must be"),
    (FlatConfig(), ["trace_min=0"], ValueError, r"^FlatConfig\.trace_min must be"),
]


@pytest.mark.parametrize("config, pairs, exc, pattern", OVERRIDE_CASES,
                         ids=[f"{type(c[0]).__name__}-{c[1][0]}" for c in OVERRIDE_CASES])
def test_override_errors_give_the_dotted_path(config, pairs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        with_overrides(config, pairs)


def test_a_qlearning_gamma_error_names_qlearning_not_options():
    # the skills' discount falls back on qlearning.gamma: its error must name that one, not options.gamma = None
    with pytest.raises(ValueError) as e:
        with_overrides(TaskConfig(options=OptionConfig(gamma=None)), ["qlearning.gamma=1.5"])
    assert "qlearning.gamma" in str(e.value) and "options" not in str(e.value) and "None" not in str(e.value)
    from imrl_jax.learn import options

    with pytest.raises(ValueError, match=r"^QLearningConfig\.gamma must be a finite number in \[0, 1\], got 1\.5$"):
        options.discount(OptionConfig(gamma=None), 1.5)


def test_from_dict_nested_errors_and_type_errors_are_value_errors_too():
    with pytest.raises(ValueError, match=r"^DevelopmentConfig\.ogahc\.period must be an integer >= 1, got 0$"):
        from_dict(DevelopmentConfig, {"ogahc": {"period": 0}})
    with pytest.raises(ValueError, match=r"^DevelopmentConfig\.options: unknown OptionConfig key"):
        from_dict(DevelopmentConfig, {"options": {"betta": 0.1}})
    with pytest.raises(ConfigTypeError) as e:
        QLearningConfig(lr="fast")
    assert isinstance(e.value, TypeError) and isinstance(e.value, ValueError)


def test_known_cases_fail_at_construction_not_later():
    # unchecked, ogahc.period = 0 would run the first chunk and then divide by zero, novelty.k = 0 would give an
    # intrinsic reward of 0 for the whole run, and options.beta = 1.5 or a snapshot step off the chunk grid would
    # run silently
    for pairs in (["ogahc.period=0"], ["novelty.k=0"], ["options.beta=1.5"], ["snapshot_steps=[12500]"],
                  ["qlearning.lr=-1"], ["qlearning.epsilon=2"]):
        with pytest.raises(ValueError):
            with_overrides(DevelopmentConfig(), pairs)


# ----------------------------------------------------------------------------------------------- valid values
def test_paper_defaults_construct_and_round_trip():
    for cls in (QLearningConfig, OptionConfig, NoveltyConfig, PredictionErrorConfig, IFIGEConfig, OGAHCConfig,
                DevelopmentConfig, PhaseConfig, TaskConfig, FlatConfig, EnvParams, OctParams):
        cfg = cls()
        rebuilt = cls(**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__})
        assert cls is OctParams or rebuilt == cfg
    for cls in (DevelopmentConfig, TaskConfig, FlatConfig):
        assert from_dict(cls, to_dict(cls())) == cls()
    assert QLearningConfig() == QLearningConfig(gamma=0.99, epsilon=0.01, lr=1.0)
    arm = octopus.OctopusArm(n_compartments=5)
    assert arm.default_params.masses.shape == (6,)
    assert bool(arm.task_params("B").has_target) and not bool(arm.developmental_params().has_target)


@pytest.mark.parametrize("make", [
    lambda: QLearningConfig(epsilon=0.0), lambda: QLearningConfig(epsilon=1.0), lambda: QLearningConfig(gamma=1.0),
    lambda: QLearningConfig(gamma=0.0), lambda: QLearningConfig(lr=0.0), lambda: QLearningConfig(lr=1),
    lambda: OptionConfig(beta=0.0), lambda: OptionConfig(beta=1.0), lambda: OptionConfig(gamma=1.0),
    lambda: OptionConfig(gamma=0.0), lambda: OptionConfig(trace_lambda=1.0, gamma=0.99),
    lambda: OptionConfig(trace_min=1.0), lambda: OptionConfig(resolutions=(1, 1, 1, 1), n_tilings=1),
    lambda: NoveltyConfig(k=1, capacity=1, n_candidates=1), lambda: NoveltyConfig(k=10, capacity=10),
    lambda: PredictionErrorConfig(k=1, capacity=1), lambda: PredictionErrorConfig(sigma=1e-12),
    lambda: IFIGEConfig(alpha=1.0, n_exemplars=2), lambda: IFIGEConfig(alpha=1e-9, zeta=1e-9),
    lambda: OGAHCConfig(psi=-1.0), lambda: OGAHCConfig(psi=-1e-6), lambda: OGAHCConfig(linkage="mean_shortest_path"),
    lambda: OGAHCConfig(linkage="mean_shortest_path", psi=3.0), lambda: OGAHCConfig(period=1, min_cluster_size=1),
    lambda: DevelopmentConfig(snapshot_steps=(150_000,), graph_steps=()),
    lambda: DevelopmentConfig(total_steps=5_000, snapshot_steps=(5_000,), graph_steps=(5_000,)),
    lambda: DevelopmentConfig(chunk_steps=1_000, window=1_000, ogahc=OGAHCConfig(period=1_000)),
    lambda: DevelopmentConfig(capacity_options=2, capacity_nodes=1),
    lambda: DevelopmentConfig.for_steps(60_000), lambda: DevelopmentConfig.for_steps(5_000),
    lambda: TaskConfig(qlearning=QLearningConfig(gamma=0.0)), lambda: TaskConfig(qlearning=QLearningConfig(gamma=1.0)),
    lambda: TaskConfig(options=OptionConfig(gamma=0.999), qlearning=QLearningConfig(gamma=0.999)),
    lambda: FlatConfig(qlearning=QLearningConfig(gamma=1.0, epsilon=0.0)), lambda: FlatConfig(trace_lambda=1.0),
    lambda: PhaseConfig(env=EnvParams(gravity=0.0, max_steps_in_episode=1)),
    lambda: EnvParams(thrust=1e-9, goal_speed=1.0, floor_half_width=math.pi / 3),
    lambda: OctParams(gravity=0.0, c_act=0.0, has_target=False),
])
def test_valid_edge_values_are_accepted(make):
    assert make() is not None


def test_for_steps_keeps_the_defaults_within_the_run():
    assert DevelopmentConfig.for_steps(150_000) == DevelopmentConfig()
    cfg = DevelopmentConfig.for_steps(60_000, motivation="prediction_error")
    assert cfg.snapshot_steps == (10_000, 30_000, 50_000) and cfg.graph_steps == (20_000, 30_000, 50_000)
    assert cfg.motivation == "prediction_error"
    assert DevelopmentConfig.for_steps(10_000, graph_steps=()).snapshot_steps == (10_000,)


def test_sweep_example_file_constructs():
    spec = read_sweep(ROOT / "experiments" / "configs" / "sweep_example.toml")
    from imrl_jax.sweep import expand

    for d in expand(spec):
        assert from_dict(DevelopmentConfig, d).total_steps == 60_000


# ----------------------------------------------------------------------------------------------- pytree leaves
def test_leaf_checks_pass_tracers_and_placeholders():
    env = MultiValley()
    p = env.default_params
    # jit and vmap rebuild the dataclasses with tracers; eval_shape with ShapeDtypeStructs; tree maps with None
    assert float(jax.jit(lambda q: q.thrust * 2)(p)) == pytest.approx(0.002)
    batch = jax.tree.map(lambda *x: jnp.stack(x), p, p.replace(thrust=0.002))
    assert np.asarray(batch.thrust).shape == (2,)
    out = jax.vmap(lambda q: q.thrust + q.gravity)(batch)
    np.testing.assert_allclose(np.asarray(out), [0.005, 0.006], rtol=1e-6)
    assert jax.eval_shape(lambda q: q, p).thrust.shape == ()
    assert jax.tree.map(lambda x: None, QLearningConfig()).lr is None
    cfg = jax.jit(lambda q: q.replace(lr=q.lr * 0.5))(QLearningConfig())
    assert float(cfg.lr) == 0.5
    with pytest.raises(ValueError, match=r"QLearningConfig\.lr"):
        QLearningConfig(lr=jnp.asarray([1.0, -1.0]))  # a concrete array is checked element by element


def test_check_range_rule_texts():
    for value, kwargs, text in [(-5.0, dict(lo=0.0, hi=1.0), "a finite number in [0, 1], got -5.0"),
                                (0.0, dict(lo=0.0, hi=1.0, lo_open=True), "a finite number in (0, 1], got 0.0"),
                                (0, dict(lo=1, integer=True), "an integer >= 1, got 0"),
                                (NAN, dict(lo=0.0, lo_open=True), "a finite number > 0, got nan"),
                                (0.0, dict(hi=0.0, hi_open=True), "a finite number < 0, got 0.0"),
                                (INF, dict(), "a finite number, got inf"),
                                (NAN, dict(finite=False), "a number, got nan"),
                                (2.0, dict(lo=0.0, hi=1.0, allow_none=True), "None or a finite number in [0, 1]")]:
        with pytest.raises(ValueError) as e:
            check_range("C", "f", value, **kwargs)
        assert str(e.value).startswith("C.f must be ") and text in str(e.value)
    check_range("C", "f", INF, finite=False)  # infinities allowed where asked
    check_range("C", "f", None, allow_none=True)


# ----------------------------------------------------------------------------------------------- environments
def mv_state(pos, vel, task=-1, time=0):
    return EnvState(position=jnp.asarray(pos, jnp.float32), velocity=jnp.asarray(vel, jnp.float32),
                    time=jnp.asarray(time, jnp.int32), task=jnp.asarray(task, jnp.int32))


MV_BAD_ACTIONS = [
    (jnp.array([0, 1]), ValueError, r"batch shape \(\) \(one action per car\), got shape \(2,\)"),
    (np.zeros(4, np.int32), ValueError, r"got shape \(4,\)"),
    (True, ValueError, r"got a bool True"),
    (np.bool_(False), ValueError, r"bool"),
    (1.0, TypeError, r"action must be an integer in 0\.\.3 .*dtype float"),
    (jnp.float32(2), TypeError, r"dtype float32"),
    ("NE", TypeError, r"action must be an integer"),
    (4, ValueError, r"action must be in 0\.\.3 \(NW, NE, SW, SE\), got 4"),
    (np.int64(-1), ValueError, r"action must be in 0\.\.3"),
    (jnp.int32(7), ValueError, r"action must be in 0\.\.3"),  # a concrete jax array outside jit
]


@pytest.mark.parametrize("action, exc, pattern", MV_BAD_ACTIONS, ids=[repr(a[0])[:24] for a in MV_BAD_ACTIONS])
def test_multivalley_step_refuses_bad_actions(action, exc, pattern):
    env = MultiValley()
    with pytest.raises(exc, match=pattern):
        env.step(jax.random.PRNGKey(0), mv_state((0.1, 0.2), (0.0, 0.0)), action, env.default_params)


def test_multivalley_inside_jit_dtype_and_shape_raise_and_values_are_flagged():
    env = MultiValley()
    p, s = env.default_params, mv_state((0.1, 0.2), (0.0, 0.0))
    step = jax.jit(env.step)
    with pytest.raises(TypeError, match="dtype float32"):
        step(jax.random.PRNGKey(0), s, jnp.float32(1), p)
    with pytest.raises(ValueError, match="one action per car"):
        step(jax.random.PRNGKey(0), s, jnp.array([0, 1]), p)
    *_, info = step(jax.random.PRNGKey(0), s, jnp.int32(9), p)  # a value cannot raise inside jit: flagged
    assert bool(info["invalid_action"]) and not bool(info["nonfinite"])
    # a batch of cars under vmap: one action each
    states = jax.tree.map(lambda x: jnp.stack([x, x, x]), s)
    *_, info = jax.vmap(env.step, in_axes=(None, 0, 0, None))(jax.random.PRNGKey(0), states, jnp.array([0, 1, 5]), p)
    np.testing.assert_array_equal(np.asarray(info["invalid_action"]), [False, False, True])


def test_multivalley_refuses_float_and_bad_tasks():
    env = MultiValley()
    p, key, s = env.default_params, jax.random.PRNGKey(0), mv_state((0.1, 0.2), (0.0, 0.0))
    for bad, exc in [(1.0, TypeError), (jnp.float32(1), TypeError), (np.float64(2), TypeError), (True, ValueError),
                     (12, ValueError), (jnp.int32(12), ValueError), (np.int32(-2), ValueError)]:
        with pytest.raises(exc, match="task"):
            env.reset(key, p, bad)
        with pytest.raises(exc, match="task"):
            env.set_task(s, bad)
    with pytest.raises(TypeError, match="task must be an integer"):
        jax.jit(env.reset)(key, p, jnp.float32(1))
    _, st = jax.jit(env.reset)(key, p, jnp.int32(50))  # inside jit: clamped into the task table, as documented
    assert int(st.task) == 50 and env.in_floor(st.position, env.tasks[-1, 0])


def test_nonfinite_state_is_flagged_in_both_domains():
    env = MultiValley()
    p = env.default_params
    *_, info = env.step(jax.random.PRNGKey(0), mv_state((0.1, 0.2), (0.0, 0.0)), 1, p)
    assert info["nonfinite"].dtype == jnp.bool_ and not bool(info["nonfinite"])
    _, st, *_, info = env.step(jax.random.PRNGKey(0), mv_state((0.1, 0.2), (NAN, 0.0)), 1, p)
    assert bool(info["nonfinite"]) and np.isnan(np.asarray(st.velocity)).any()
    _, _, *_, info2 = env.step(jax.random.PRNGKey(0), st, 1, p)
    assert bool(info2["nonfinite"])  # the NaN stays, and stays flagged
    arm = octopus.OctopusArm(n_compartments=2)
    ap = arm.developmental_params().replace(n_substeps=1)
    _, s0 = arm.reset(jax.random.PRNGKey(0), ap)
    step = jax.jit(arm.step)
    *_, info = step(jax.random.PRNGKey(0), s0, jnp.zeros(3), ap)
    assert not bool(info["nonfinite"])
    *_, info = step(jax.random.PRNGKey(0), s0.replace(omega=jnp.asarray(jnp.inf, s0.omega.dtype)), jnp.zeros(3), ap)
    assert bool(info["nonfinite"])


def test_octopus_step_refuses_bad_actions_and_params():
    arm = octopus.OctopusArm(n_compartments=2)
    p = arm.developmental_params().replace(n_substeps=1)
    _, s0 = arm.reset(jax.random.PRNGKey(0), p)
    key = jax.random.PRNGKey(0)
    with pytest.raises(TypeError, match=r"action must be a real array of shape \(3,\)"):
        arm.step(key, s0, np.array([True, False, True]), p)
    with pytest.raises(ValueError, match=r"action must have shape \(3,\), got \(4,\)"):
        arm.step(key, s0, np.zeros(4, np.float32), p)
    with pytest.raises(ValueError, match="NaN"):
        arm.step(key, s0, np.array([0.0, np.nan, 0.0], np.float32), p)
    with pytest.raises(ValueError, match=r"params\.masses must have shape \(3,\)"):
        arm.step(key, s0, np.zeros(3, np.float32), octopus.EnvParams(n_substeps=1))  # 13 masses for 2 compartments
    *_, info = jax.jit(arm.step)(key, s0, jnp.array([0.0, jnp.nan, 0.0]), p)  # inside jit: flagged, as before
    assert bool(info["invalid_action"])


# ----------------------------------------------------------------------------------------------- after terminated
def test_multivalley_stepping_after_terminated_continues_the_dynamics():
    env = MultiValley()
    p = env.default_params.replace(max_steps_in_episode=3)
    target = np.asarray(env.valley_centre(env.tasks[0, 1]))
    s = mv_state(target, (0.0, 0.0), task=0)  # at rest in task 0's target floor
    key = jax.random.PRNGKey(0)
    _, s1, r1, te1, tr1, _ = env.step(key, s, 1, p)
    assert bool(te1) and not bool(tr1) and float(r1) == -1.0
    _, s2, r2, te2, tr2, _ = env.step(key, s1, 1, p)  # on after terminated: the car moves on, the clock counts
    assert int(s2.time) == 2 and float(r2) == -1.0 and bool(te2)
    assert not np.array_equal(np.asarray(s2.position), np.asarray(s1.position))
    # pushed out of the floor it is no longer terminated, and the clock truncates at max_steps_in_episode
    far = mv_state(np.asarray(env.valley_centre(env.tasks[0, 0])), (0.0, 0.0), task=0, time=2)
    _, s3, r3, te3, tr3, _ = env.step(key, far, 1, p)
    assert not bool(te3) and bool(tr3) and int(s3.time) == 3 and float(r3) == -1.0


def test_octopus_stepping_after_terminated_keeps_rewarding_the_hit():
    arm = octopus.OctopusArm(n_compartments=2)
    p = arm.task_params((1.5, 0.5)).replace(n_substeps=1)  # inside the second compartment at rest
    _, s0 = arm.reset(jax.random.PRNGKey(0), p)
    step = jax.jit(arm.step)
    _, s1, r1, te1, _, _ = step(jax.random.PRNGKey(0), s0, jnp.zeros(3), p)
    assert bool(te1) and float(r1) == pytest.approx(100.0)
    _, s2, r2, te2, _, _ = step(jax.random.PRNGKey(0), s1, jnp.zeros(3), p)
    assert bool(te2) and float(r2) == pytest.approx(100.0) and int(s2.time) == 2


def test_gym_adapter_warns_when_stepped_after_the_episode_ended():
    genv = MultiValleyGym(task=0)
    genv.params = genv.params.replace(max_steps_in_episode=2)
    genv.reset(seed=0)
    genv.step(2)
    assert genv.step(2)[3]  # truncated
    with pytest.warns(UserWarning, match=r"after the episode truncated without reset\(\)"):
        obs, r, te, tr, info = genv.step(2)
    assert tr and r == -1.0 and genv._state.time == 3  # the dynamics go on
    genv.reset(seed=1)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        genv.step(2)  # a fresh episode: no warning


# ----------------------------------------------------------------------------------------------- scripts, sweeps
def _script(rel: str):
    spec = importlib.util.spec_from_file_location(Path(rel).stem, ROOT / rel)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("rel, argv", [
    ("experiments/paper/fig5_fig6_development.py", ["--seeds", "0"]),
    ("experiments/paper/fig5_fig6_development.py", ["--steps", "-5"]),
    ("experiments/paper/fig5_fig6_development.py", ["--steps", "12345"]),
    ("experiments/main.py", ["--seeds", "0"]),
    ("experiments/main.py", ["--processes", "0"]),
    ("experiments/main.py", ["--steps", "12345"]),
    ("experiments/paper/fig4_graphs.py", ["--seeds", "0"]),
    ("experiments/paper/fig4_graphs.py", ["--dev-steps", "0"]),
    ("experiments/paper/fig3_domain.py", ["--n-valleys", "0"]),
    ("experiments/paper/fig7_tasks.py", ["--seeds", "0"]),
    ("experiments/paper/fig7_tasks.py", ["--episodes", "-1"]),
    ("experiments/paper/fig7_tasks.py", ["--max-episode-steps", "0"]),
    ("experiments/paper/fig7_tasks.py", ["--pool-batch", "0"]),
    ("experiments/paper/fig7_tasks.py", ["--processes", "0"]),
    ("experiments/paper/fig7_tasks.py", ["--task-set", "qlearning.lr=-1"]),
])
def test_scripts_refuse_bad_arguments_before_any_work(rel, argv, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        _script(rel).main([*argv, "--out", str(out)])
    assert e.value.code == 2 and not out.exists()
    assert "error:" in capsys.readouterr().err


def test_sweep_syntax_errors_name_the_file_and_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('experiment = "development"\nseeds = = [0]\n[base]\n')
    with pytest.raises(ValueError, match=r"sweep file .*bad\.toml is not valid TOML: .*line 2"):
        read_sweep(bad)
    bad_json = tmp_path / "bad.json"
    bad_json.write_text('{"experiment": "development",\n "seeds": [0,]}')
    with pytest.raises(ValueError, match=r"sweep file .*bad\.json is not valid JSON: .*line 2"):
        read_sweep(bad_json)
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(ValueError, match="must hold a table"):
        read_sweep(listed)


def test_ifige_graph_refuses_float_exemplar_counts():
    with pytest.raises(TypeError, match=r"IFIGEConfig\.n_exemplars must be an integer"):
        IFIGE(3, n_exemplars=2.7)  # not truncated to 2
    assert IFIGE(3, n_exemplars=np.int64(5), zeta=1).config == IFIGEConfig(n_exemplars=5, zeta=1.0)
