"""Throughput of the multi-valley domain: JAX (jit, vmap, lax.scan) vs numpy-vectorised vs a gymnasium loop.

Random-action rollouts in the developmental mode at 1, 100, 10 000 and 100 000 parallel environments:

- `env.step`: the public API, `jax.vmap(env.step)` over an `EnvState` batch inside `lax.scan`, actions from
  `env.random_actions` (16 actions per random word) once per scan step for the whole batch; reward and
  termination are summed into the carry so that nothing is dropped.
- `physics`: the lean path, `env.physics` scanned directly over (N, 2) position/velocity arrays (structure of
  arrays), actions from `env.random_actions`.
- `physics 2xN`: the same in the structure-of-arrays layout (2, N) (`env.physics(..., axis=0)`).
- `phys+randint`: `physics` with `jax.random.randint` for the actions (shows what the PRNG use costs).
- `pre-drawn`: `physics 2xN` with the actions drawn before the timed region (as for numpy).
- `2 devices`: pre-drawn, the env axis sharded over two XLA CPU devices (only with at least two cores).
- `numpy`: the same dynamics, vectorised, float32, in place, pre-drawn actions.
- `gym loop`: a plain Python loop over `MultiValleyGym.step` (one environment).

Every timed function returns a reduction of the final state and is blocked on, so XLA cannot drop the
dynamics. Rates are env-steps per second of wall-clock time (best of `--repeats`); a second table gives them
per second of process CPU time, which is less distorted when other jobs load the machine (for `2 devices` it
sums both cores). Run: `python experiments/bench/bench_env.py [--quick] [--sizes 1 100 ...]`.
"""

from __future__ import annotations

import argparse
import logging
import os
import time

# Two XLA CPU devices for the sharded variant; must be set before jax initialises its backend.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
N_DEVICES = 2 if (os.cpu_count() or 1) >= 2 else 1
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={N_DEVICES}"
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402
from tqdm import tqdm  # noqa: E402

from imrl_jax.envs.gym import MultiValleyGym  # noqa: E402
from imrl_jax.envs.multivalley import MultiValley  # noqa: E402


def best_time(fn, repeats: int) -> tuple[float, float]:
    """Best (wall, process CPU) seconds of `repeats` calls, after one warm-up call that also compiles."""
    jax.block_until_ready(fn())
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


# ------------------------------------------------------------------------------------------------- JAX
def make_public(env: MultiValley, n: int, steps: int):
    params = env.default_params
    vstep = jax.vmap(env.step, in_axes=(None, 0, 0, None))

    @jax.jit
    def rollout(key):
        keys = jax.random.split(key, n)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

        def body(carry, t):
            state, acc = carry
            action = env.random_actions(jax.random.fold_in(key, t), (n,))
            _, state, reward, term, trunc, _ = vstep(key, state, action, params)
            return (state, acc + reward.sum() + (term | trunc).sum()), None

        (state, acc), _ = jax.lax.scan(body, (state, jnp.float32(0)), jnp.arange(steps))
        return acc + state.position.sum() + state.velocity.sum()

    key = jax.random.PRNGKey(0)
    return lambda: rollout(key)


def initial_arrays(env: MultiValley, n: int, soa: bool):
    """At rest at valley 0's centre: (N, 2) arrays, or (2, N) in the structure-of-arrays layout."""
    centre = env.valley_centre(0)
    pos = jnp.broadcast_to(centre[:, None], (2, n)) if soa else jnp.broadcast_to(centre, (n, 2))
    return pos, jnp.zeros(pos.shape, jnp.float32)


def make_lean(env: MultiValley, n: int, steps: int, randint: bool = False, soa: bool = False):
    params = env.default_params
    axis = 0 if soa else -1

    @jax.jit
    def rollout(key):
        def body(carry, t):
            k = jax.random.fold_in(key, t)
            action = jax.random.randint(k, (n,), 0, env.n_actions) if randint else env.random_actions(k, (n,))
            pos, vel, _ = env.physics(*carry, action, params, axis=axis)
            return (pos, vel), None

        (pos, vel), _ = jax.lax.scan(body, initial_arrays(env, n, soa), jnp.arange(steps))
        return pos.sum() + vel.sum()

    key = jax.random.PRNGKey(0)
    return lambda: rollout(key)


def make_lean_predrawn(env: MultiValley, n: int, steps: int, actions: jax.Array, sharding=None):
    """(2, N) layout; with `sharding`, the env axis is split over devices."""
    params = env.default_params

    def rollout(actions):
        pos, vel = initial_arrays(env, n, soa=True)
        if sharding is not None:
            pos = jax.lax.with_sharding_constraint(pos, sharding)
            vel = jax.lax.with_sharding_constraint(vel, sharding)

        def body(carry, action):
            pos, vel, _ = env.physics(*carry, action, params, axis=0)
            return (pos, vel), None

        (pos, vel), _ = jax.lax.scan(body, (pos, vel), actions)
        return pos.sum() + vel.sum()

    rollout = jax.jit(rollout)
    return lambda: rollout(actions)


# ------------------------------------------------------------------------------------------------- numpy
def make_numpy(env: MultiValley, n: int, steps: int, actions: np.ndarray, final_state: bool = False):
    p = env.default_params
    thrust, gravity, vmax = np.float32(p.thrust), np.float32(p.gravity), np.float32(p.max_speed)
    low, high = np.float32(env.low), np.float32(env.high)
    kick = (thrust * env.actions).astype(np.float32)  # (4, 2) velocity change per action
    three = np.float32(3.0)

    def rollout():
        pos = np.broadcast_to(np.asarray(env.valley_centre(0)), (n, 2)).astype(np.float32)
        vel = np.zeros((n, 2), np.float32)
        tmp = np.empty_like(pos)
        for t in range(steps):
            np.multiply(pos, three, out=tmp)
            np.cos(tmp, out=tmp)
            tmp *= gravity
            vel -= tmp
            vel += kick[actions[t]]
            np.clip(vel, -vmax, vmax, out=vel)
            pos += vel
            vel[((pos <= low) & (vel < 0)) | ((pos >= high) & (vel > 0))] = 0.0
            np.clip(pos, low, high, out=pos)
        return (pos, vel) if final_state else float(pos.sum() + vel.sum())

    return rollout


# ------------------------------------------------------------------------------------------------- gym
def check_same_dynamics(env: MultiValley, n: int = 256, steps: int = 100) -> float:
    """Largest |JAX - numpy| over the final positions and velocities of the same pre-drawn rollout (short:
    float32 rounding differences grow along chaotic trajectories)."""
    actions = np.random.default_rng(2).integers(0, 4, size=(steps, n)).astype(np.int32)
    pos_np, vel_np = make_numpy(env, n, steps, actions, final_state=True)()

    @jax.jit
    def rollout(actions):
        init = (jnp.broadcast_to(env.valley_centre(0), (n, 2)), jnp.zeros((n, 2), jnp.float32))
        return jax.lax.scan(lambda c, a: (env.physics(*c, a, env.default_params)[:2], None), init, actions)[0]

    pos, vel = rollout(jnp.asarray(actions))
    return float(max(np.abs(np.asarray(pos) - pos_np).max(), np.abs(np.asarray(vel) - vel_np).max()))


def make_gym_loop(steps: int):
    genv = MultiValleyGym()
    genv.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 4, size=steps)

    def rollout():
        total = 0.0
        for a in actions:
            obs, r, *_ = genv.step(int(a))
            total += r
        return total + float(obs.sum())

    return rollout


COLUMNS = ("env.step", "physics", "physics 2xN", "phys+randint", "pre-drawn", "2 devices", "numpy")


def print_table(title: str, results: dict, gym_rate: float) -> None:
    print(f"\n{title}: env-steps/s in millions (gym loop, 1 env: {gym_rate:,.0f} env-steps/s)")
    print(f"{'N':>8} {'steps':>6} | " + " | ".join(f"{h:>12}" for h in COLUMNS) + " | ratios")
    for n, (steps, rates) in results.items():
        best = max(v for k, v in rates.items() if k != "numpy")
        cells = " | ".join(f"{rates[c] / 1e6:>12.3f}" if c in rates else f"{'-':>12}" for c in COLUMNS)
        print(
            f"{n:>8} {steps:>6} | {cells} | jax/numpy: env.step {rates['env.step'] / rates['numpy']:.2f}, "
            f"best {best / rates['numpy']:.2f}; jax/gym: env.step {rates['env.step'] / gym_rate:,.0f}x"
        )


def main(argv=None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short rollouts, small sizes (a smoke run)")
    ap.add_argument("--sizes", type=int, nargs="*", default=None, help="numbers of parallel environments")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    sizes = args.sizes or ([1, 100, 10_000] if args.quick else [1, 100, 10_000, 100_000])
    total_steps = 1_000_000 if args.quick else 10_000_000  # env-steps per measurement at large N
    max_steps = 1000 if args.quick else 10_000
    env = MultiValley(2)
    devices = jax.devices()
    mesh = Mesh(np.array(devices[:N_DEVICES]), ("env",)) if len(devices) >= 2 else None
    print(
        f"jax {jax.__version__}, backend {jax.default_backend()}, {len(devices)} device(s), "
        f"{os.cpu_count()} CPU cores, load averages {tuple(round(x, 1) for x in os.getloadavg())}"
    )

    print(f"same dynamics: max |JAX - numpy| after 100 steps of 256 envs = {check_same_dynamics(env):.1e}")
    gym_steps = 500 if args.quick else 3000
    gym_wall, gym_cpu = best_time(make_gym_loop(gym_steps), 1)
    wall_rates, cpu_rates = {}, {}
    for n in tqdm(sizes, desc="sizes", unit="size"):
        steps = int(min(max_steps, max(20, total_steps // n)))
        actions_np = np.random.default_rng(1).integers(0, 4, size=(steps, n)).astype(np.int32)
        actions = jnp.asarray(actions_np)
        row = {
            "env.step": make_public(env, n, steps),
            "physics": make_lean(env, n, steps),
            "physics 2xN": make_lean(env, n, steps, soa=True),
            "phys+randint": make_lean(env, n, steps, randint=True),
            "pre-drawn": make_lean_predrawn(env, n, steps, actions),
        }
        if mesh is not None and n % N_DEVICES == 0 and n >= 1000:
            sh = NamedSharding(mesh, PartitionSpec(None, "env"))
            sharded = jax.device_put(actions, NamedSharding(mesh, PartitionSpec(None, "env")))
            row["2 devices"] = make_lean_predrawn(env, n, steps, sharded, sharding=sh)
        # numpy's per-step Python overhead dominates at small N: keep its rollouts shorter there.
        np_steps = steps if n >= 1000 else min(steps, 2000)
        row["numpy"] = make_numpy(env, n, np_steps, actions_np)
        wall_rates[n], cpu_rates[n] = (steps, {}), (steps, {})
        for name, fn in row.items():
            w, c = best_time(fn, args.repeats)
            k = np_steps if name == "numpy" else steps
            wall_rates[n][1][name], cpu_rates[n][1][name] = n * k / w, n * k / c
    print_table("wall clock", wall_rates, gym_steps / gym_wall)
    print_table("process CPU time", cpu_rates, gym_steps / gym_cpu)
    return {"wall": wall_rates, "cpu": cpu_rates, "gym_wall": gym_steps / gym_wall}


if __name__ == "__main__":
    main()
