"""imrl_jax.analysis.skill_energy: the cross-axis energy per skill, on a hand-made log against a scalar reference."""

import math

import jax
import numpy as np
from test_tasks import ADJACENT, SMALL, handmade_snapshot

from imrl_jax.agents import skills as S
from imrl_jax.analysis import skill_energy
from imrl_jax.envs.multivalley import MultiValley

ENV = MultiValley(2)


def test_cross_axis_energy_averages_the_other_axis_while_a_skill_runs_in_its_source_valley():
    # skills: slots 1..8 are ADJACENT, slot 9 a diagonal pair (0 -> 3), which has no single axis
    snap = handmade_snapshot(1, skills=[*ADJACENT, (0, 3)])
    # one lane's table as the script reads it (`main`: a row of the stacked skills)
    table = jax.tree.map(lambda x: np.asarray(x[0]), S.stack_skills([S.skills_from_snapshot(snap, 0, SMALL)]).table)
    rng = np.random.default_rng(0)
    c0, c1 = ENV.centres_1d[0], ENV.centres_1d[1]
    g = ENV.default_params.gravity
    blocks = [  # (choice, n steps, centre of the positions): which steps count and which do not
        (1, 300, (c0, c0)),  # 0 -> 1: x differs, so y is across; counted
        (3, 250, (c0, c0)),  # 0 -> 2: y differs, x across; counted
        (1, 100, (c1, c1)),  # 0 -> 1 but the car is in valley 3, not its source: ignored
        (5, 150, (c1, c0)),  # 1 -> 3: fewer than min_steps in its source valley: ignored
        (9, 400, (c0, c0)),  # the diagonal skill: ignored
        (ENV.n_actions + 20, 300, (c0, c0)),  # a primitive choice: ignored
    ]
    pos, vel, choice = [], [], []
    for o, n, centre in blocks:
        pos.append(np.asarray(centre) + rng.uniform(-0.3, 0.3, (n, 2)))
        vel.append(rng.uniform(-0.03, 0.03, (n, 2)))
        choice.append(np.full(n, o))
    pos, vel, choice = (np.concatenate(x).astype(np.float32) for x in (pos, vel, choice))
    per, mean = skill_energy.cross_axis_energy(ENV, table, pos, vel, choice.astype(np.int32), min_steps=200)

    def energy(p, v):  # scalar reference: ½ v² + (g/3)(sin 3p + 1)
        return 0.5 * v * v + g / 3.0 * (math.sin(3.0 * p) + 1.0)

    want = {}
    for o, axis, (a, b) in ((1, 1, (0, 1)), (3, 0, (0, 2))):
        rows = [i for i in range(len(choice)) if choice[i] == o and ENV.valley_index(pos[i]) == a]
        want[(a, b)] = [energy(float(pos[i, axis]), float(vel[i, axis])) for i in rows]
    assert set(per) == set(want)
    for k, es in want.items():
        assert math.isclose(per[k], sum(es) / len(es), rel_tol=1e-5)
    both = want[(0, 1)] + want[(0, 2)]
    assert math.isclose(mean, sum(both) / len(both), rel_tol=1e-5)
    assert 0.0 < mean < 2 * g / 3  # below a ridge's energy
