"""The lane axis of a jitted chunk sharded over the devices gives the numbers of one device, bit for bit: with two
CPU devices (`XLA_FLAGS=--xla_force_host_platform_device_count=2`, set before jax is imported, so in a subprocess)
the task phase's lanes (`runtime.lanes.lane_sharding` in `run_lanes`) are placed on both devices and every array
equals the one-device run's (run in the test process while the two-device child runs; tests/test_kill_resume.py
compiles the same skill-agent programs there). A development run's seeds (`agents.development.seed_sharding`, the
same placement of a vmapped axis) are checked for their placement only: a whole development run in the child cost
more test time than any other part of this module."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

TESTS = Path(__file__).resolve().parent

CHILD = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import test_sharding as T
print("RESULT" + json.dumps(T.results()))
"""


def results() -> dict:
    """The task phase (skill agent, flat agent) and a development run on the devices there are, with the number of
    devices the lanes and seeds were placed on, as JSON data."""
    from configs import flat_config, task_config
    from test_tasks import handmade_snapshot

    from imrl_jax.agents.development import seed_sharding
    from imrl_jax.envs.multivalley import EnvParams
    from imrl_jax.runtime import lanes as L
    from imrl_jax.runtime import tasks as RT

    out = {"devices": len(jax.devices())}
    placed = []
    real = L.lane_sharding

    def spy(n):
        f = real(n)

        def place(tree):
            tree = f(tree)
            placed.append(len({d for x in jax.tree.leaves(tree) for d in x.devices()}))
            return tree
        return place

    L.lane_sharding = spy
    try:
        env = EnvParams(max_steps_in_episode=300)
        sk = RT.run_tasks_batch(task_config(n_episodes=6, env=env, chunk_steps=150),
                                [(handmade_snapshot(2), [0, 1], [0, 1])], ["a"], progress=False)[0]
        fl = RT.run_flat(flat_config(n_episodes=6, env=env, chunk_steps=150), [0, 1, 2, 3], progress=False)
    finally:
        L.lane_sharding = real
    out["lane_devices"] = max(placed)
    out["seed_devices"] = len(seed_sharding(2)(jax.numpy.zeros((2, 3))).devices())
    for name, r in (("skills", sk), ("flat", fl)):
        out[name] = {k: np.asarray(getattr(r, k)).tolist() for k in ("steps_per_episode", "tasks", "solved")}
    return json.loads(json.dumps(out))  # as the child's JSON gives it


def _start(devices: int) -> subprocess.Popen:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices}"])
    return subprocess.Popen([sys.executable, "-c", CHILD, str(TESTS)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def _result(proc: subprocess.Popen) -> dict:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    line = next(x for x in out.splitlines() if x.startswith("RESULT"))
    return json.loads(line[len("RESULT"):])


def test_lanes_and_seeds_sharded_over_two_devices_give_the_numbers_of_one():
    procs = [_start(2)]  # beside the one-device run: each is mostly a single-threaded compile
    try:
        # one device: in this process where it has one (its programs may be compiled already), else a child
        if jax.device_count() == 1:
            one = results()
        else:
            procs.append(_start(1))
            one = _result(procs[-1])
        two = _result(procs[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert one["devices"] == 1 and two["devices"] == 2
    assert one["lane_devices"] == 1 and two["lane_devices"] == 2  # the lanes were placed on both devices
    assert two["seed_devices"] == 2
    for name in ("skills", "flat"):
        assert one[name].keys() == two[name].keys()
        for k in one[name]:
            np.testing.assert_array_equal(np.asarray(one[name][k]), np.asarray(two[name][k]), err_msg=f"{name} {k}")
