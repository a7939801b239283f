"""An interrupted octopus task phase or flat run continues from its checkpoint and ends with the numbers of an
uninterrupted run; another run's checkpoint is refused."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax import files
from imrl_jax.agents.octopus_config import OctopusSkillConfig, OctopusTaskConfig
from imrl_jax.agents.octopus_flat import OctopusFlatConfig, run_flat
from imrl_jax.agents.octopus_skill_agent import OctopusSkillAgent
from imrl_jax.envs.octopus import OctopusArm
from imrl_jax.learn import es_online, linear, options


class Interrupt(Exception):
    pass


def _stop_after(n):
    calls = []

    def progress(*_):
        calls.append(1)
        if len(calls) >= n:
            raise Interrupt
    return progress


def _lanes():
    """Two lanes on target C over a small hand-made skill table (two clusters, skills both ways)."""
    env = OctopusArm()
    obs, _ = env.reset(jax.random.PRNGKey(0), env.developmental_params())
    rng = np.random.default_rng(0)
    nodes = np.asarray(obs, np.float64)[None] + rng.normal(0.0, 1.0, (12, env.obs_dim))
    table, _ = options.build(nodes, np.repeat([0, 1], 6), [(0, 1), (1, 0)], None, 16, 4)
    params = OctopusSkillConfig().es_params  # the task lanes advance their ES with the skills' config
    n_w = linear.n_policy_params(env.obs_dim, env.action_dim)
    es0 = jax.vmap(lambda k: es_online.init(k, jnp.zeros(n_w), params))(jax.random.split(jax.random.PRNGKey(3), 4))
    agent = OctopusSkillAgent(OctopusTaskConfig(n_episodes=3, max_steps=12, chunk_steps=10, targets=("C",)))
    lanes, tables = agent.init_lanes([(table, es0)] * 2, ["C", "C"], [5, 6])
    return agent, lanes, tables


def test_task_lanes_resume_equals_an_uninterrupted_run(tmp_path):
    agent, lanes, tables = _lanes()
    straight = agent.run(lanes, tables)
    ckpt = tmp_path / "lanes_checkpoint.npz"
    sig = {"run": "test"}
    with pytest.raises(Interrupt):
        agent.run(lanes, tables, progress=_stop_after(2), checkpoint=ckpt, signature=sig, checkpoint_every_s=0.0)
    assert ckpt.exists()
    mid = files.read_checkpoint(ckpt, sig, template=lanes)[1]
    assert int(np.min(mid.episodes)) < 3 <= int(np.min(straight.episodes))  # written part-way
    with pytest.raises(files.FileFormatError, match="another run"):
        agent.run(lanes, tables, checkpoint=ckpt, signature={"run": "other"})
    resumed = agent.run(lanes, tables, checkpoint=ckpt, signature=sig, checkpoint_every_s=0.0)
    assert not ckpt.exists()
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(np.min(resumed.episodes)) == 3


def test_flat_resume_equals_an_uninterrupted_run(tmp_path):
    cfg = OctopusFlatConfig(n_episodes=12, max_steps=4, mu=2, lam=3)
    straight = run_flat(cfg, ["A"], [0, 1])
    ckpt = tmp_path / "flat_checkpoint.npz"
    with pytest.raises(Interrupt):
        run_flat(cfg, ["A"], [0, 1], progress=_stop_after(2), checkpoint=ckpt, checkpoint_every_s=0.0)
    state, _ = files.read_checkpoint(ckpt, None)
    assert state["generations"] == 2
    with pytest.raises(files.FileFormatError, match="another run"):
        run_flat(cfg, ["B"], [0, 1], checkpoint=ckpt)
    resumed = run_flat(cfg, ["A"], [0, 1], checkpoint=ckpt, checkpoint_every_s=0.0)
    assert not ckpt.exists()
    for k in ("returns", "lengths", "best"):
        np.testing.assert_array_equal(straight[k], resumed[k])
    assert resumed["returns"].shape == (2, 12)
