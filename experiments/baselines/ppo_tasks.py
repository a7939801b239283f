"""PPO (PureJaxRL style, imrl_jax/agents/ppo.py) on Figure 7's task phase, beside the flat agent and the skill agents.

    python experiments/baselines/ppo_tasks.py --bench                 # env-steps/s of the training loop, then exit
    python experiments/baselines/ppo_tasks.py --seeds 10 --episodes 1000 --fig7 results/fidelity/sum_g099
    python experiments/baselines/ppo_tasks.py --set gamma=0.999 --out results/baselines/ppo_g999
    python experiments/baselines/ppo_tasks.py --seeds 10 --episodes 1000 --out results/baselines/ppo_e1000_s10 \
        --beside results/fidelity/paper/novelty_50000=skills_paper --beside results/fidelity/sum_g099/novelty_50000

Protocol (docs/baselines.md): every seed runs `n_envs` lanes of the continuing task protocol (docs/tasks.md) at once,
the observation the scaled state and the one-hot task; a seed's episodes are its lanes' episodes in the order they
ended. Budget: each seed gets as many environment steps as the flat agent's seed needed for --episodes episodes
(mean over the flat seeds: "equal environment steps"), or --env-steps. The flat agent is read from --fig7 DIR/flat
where it has the same episodes, else run here (fast) into --out/flat. Writes --out/ppo/metrics.npz
(steps_per_episode, tasks, solved: (seeds, episodes), NaN / -1 / False past a seed's last finished episode;
env_steps: the seed's environment steps when each episode ended), --out/ppo/config.json, --out/summary.json and
--out/ppo_tasks.png (steps per episode over episodes and over environment steps, mean over seeds with 95 %
bootstrap bands; flat, PPO, every skill setting found in --fig7 and each --beside folder).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from imrl_jax import files
from imrl_jax.agents import ppo as P
from imrl_jax.agents.flat import FlatConfig
from imrl_jax.agents.protocol import PhaseConfig
from imrl_jax.analysis.fig7 import episode_windows, smooth, window_stats
from imrl_jax.analysis.results import bootstrap_ci
from imrl_jax.config import to_dict, with_overrides


def load_setting(folder: Path, n_episodes: int) -> dict | None:
    """steps_per_episode, solved (and env_steps where stored) of a results folder with `n_episodes` episodes, or
    None where it has none or another length."""
    path = folder / files.METRICS_FILE
    if not path.exists():
        return None
    arr = files.read_npz(path)
    x = arr["steps_per_episode"]
    if x.ndim != 2 or x.shape[1] != n_episodes:
        print(f"  {folder}: {x.shape[1]} episodes, not {n_episodes}; left out")
        return None
    steps = arr["env_steps"] if "env_steps" in arr else np.cumsum(np.nan_to_num(x), axis=1)  # one car per seed
    return {"steps_per_episode": x, "solved": arr["solved"], "env_steps": np.where(np.isfinite(x), steps, np.nan)}


def flat_results(args, out: Path, seeds) -> dict:
    """The flat agent at --episodes: --fig7 DIR/flat if it has them, else --out/flat (run here where missing)."""
    if args.fig7:
        r = load_setting(Path(args.fig7) / "flat", args.episodes)
        if r is not None:
            print(f"flat: {args.fig7}/flat ({r['steps_per_episode'].shape[0]} seeds)")
            return r
    r = load_setting(out / "flat", args.episodes)
    if r is None:
        from imrl_jax.runtime.tasks import run_flat

        cfg = FlatConfig(protocol=PhaseConfig(n_episodes=args.episodes))
        run_flat(cfg, seeds, progress=True).save(out / "flat")
        r = load_setting(out / "flat", args.episodes)
    return r


def random_results(phase: PhaseConfig, seeds, n_envs: int, budget: int, chunk: int = 20_000) -> tuple:
    """Uniform random actions on the same lanes and budget as PPO (the reference a learner should beat):
    `protocol_results` of n_envs lanes per seed after budget // n_envs steps each."""
    import jax
    import jax.numpy as jnp

    lanes = P.ProtocolLanes(phase)
    p = lanes.default_params
    keys = jnp.stack([jax.random.split(jax.random.PRNGKey(s), n_envs) for s in seeds])
    _, state = jax.vmap(jax.vmap(lambda k: lanes.reset(k, p)))(keys)
    def one(k, st):
        k_act, k_env = jax.random.split(k)
        return lanes.step(k_env, st, lanes.env.random_actions(k_act), p)[1]

    step = jax.vmap(jax.vmap(one))

    @jax.jit
    def run(state, key):
        def body(st, k):
            return step(jax.random.split(k, len(seeds) * n_envs).reshape(len(seeds), n_envs, -1), st), None
        return jax.lax.scan(body, state, jax.random.split(key, chunk))[0]

    for i in range(max(1, budget // n_envs // chunk)):
        state = run(state, jax.random.PRNGKey(10_000 + i))
    return P.protocol_results(state, phase.n_episodes)


def bench(c: P.PPOConfig, steps: int) -> None:
    """Environment steps per second of the PPO training loop (rollout + GAE + updates, compile excluded) for 1 and
    10 seeds vmapped, on the task protocol."""
    lanes = P.ProtocolLanes(PhaseConfig(n_episodes=1_000))
    for n in (1, 10):
        chunk = max(1, steps // c.batch_size // 3)
        _, m = P.train(c, lanes, lanes.default_params, range(n), total_steps=4 * chunk * c.batch_size,
                       chunk_updates=chunk, progress=False)
        t = m["timings"]
        print(f"  {n:2d} seeds x {c.n_envs} lanes: {t['env_steps_per_s']:10,.0f} env-steps/s "
              f"({t['env_steps_per_s'] / n:9,.0f} per seed; first chunk with compile {t['first_chunk_s']:.1f} s)",
              flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=5_000, help="episodes of the protocol (Fig. 7: 5 000)")
    ap.add_argument("--env-steps", type=int, default=0,
                    help="environment steps per seed (default: the flat agent's mean for --episodes)")
    ap.add_argument("--fig7", default=None, help="a fig7_tasks.py output folder to plot beside (and take flat from)")
    ap.add_argument("--beside", action="append", default=[], metavar="FOLDER[=LABEL]",
                    help="another results folder of a setting (its metrics.npz) to plot and compare (repeatable)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a PPOConfig value")
    ap.add_argument("--out", default=None, help="results folder (default results/baselines/ppo_e<episodes>_s<seeds>)")
    ap.add_argument("--label", default="ppo", help="the PPO setting's name in the table and the plot")
    ap.add_argument("--smooth", type=int, default=50, help="moving-average width in episodes for the plot")
    ap.add_argument("--random", action="store_true",
                    help="also run uniform random actions on the same lanes and budget (--out/random)")
    ap.add_argument("--bench", action="store_true", help="only measure env-steps/s of the training loop")
    ap.add_argument("--bench-steps", type=int, default=300_000, help="env steps per seed of the bench")
    args = ap.parse_args(argv)
    for name in ("seeds", "episodes", "smooth"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.env_steps < 0:
        ap.error(f"--env-steps must be >= 0, got {args.env_steps}")
    try:
        config = with_overrides(P.PPOConfig(), args.set)
    except (TypeError, ValueError) as e:
        ap.error(str(e))
    if args.bench:
        return bench(config, args.bench_steps)
    out = Path(args.out or f"results/baselines/ppo_e{args.episodes}_s{args.seeds}")
    try:
        files.check_writable(out)
    except files.FileFormatError as e:
        raise SystemExit(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seeds))
    flat = flat_results(args, out, seeds)
    budget = args.env_steps or int(np.mean(np.nansum(flat["steps_per_episode"], axis=1)))
    phase = PhaseConfig(n_episodes=args.episodes)
    meta = {"ppo": to_dict(config), "protocol": to_dict(phase), "seeds": seeds, "env_steps_per_seed": budget}
    ppo_dir = out / "ppo"
    cached = ppo_dir / files.CONFIG_FILE
    if cached.exists() and {k: files.read_json(cached).get(k) for k in meta} == json.loads(json.dumps(meta)):
        print(f"ppo: cached in {ppo_dir}")
    else:
        print(f"ppo: {len(seeds)} seeds x {config.n_envs} lanes, {budget:,} env steps per seed "
              f"({budget // config.batch_size} updates)", flush=True)
        lanes = P.ProtocolLanes(phase)
        ppo_dir.mkdir(parents=True, exist_ok=True)
        resume = ppo_dir / "checkpoint.npz"  # an interrupted run goes on from its last minute
        try:
            runner, m = P.train(config, lanes, lanes.default_params, seeds, budget, chunk_updates=200,
                                checkpoint=resume, signature=json.loads(json.dumps(meta)))
        except files.FileFormatError as e:
            raise SystemExit(str(e)) from None
        spe, tasks, solved, env_steps = P.protocol_results(runner.env_state, args.episodes)
        files.write_npz(ppo_dir / files.METRICS_FILE, {
            "steps_per_episode": spe, "tasks": tasks, "solved": solved, "env_steps": env_steps,
            "episodes_finished": np.asarray(jax_count(runner)), "entropy": m["entropy"], "reward": m["reward"]})
        files.write_json(cached, meta | {"timings": m["timings"], "run": files.run_info()})
        resume.unlink(missing_ok=True)
    results = {"flat": flat, args.label: load_setting(ppo_dir, args.episodes)}
    if args.random:
        rnd = out / "random"
        if load_setting(rnd, args.episodes) is None:
            spe, tasks, solved, env_steps = random_results(phase, seeds, config.n_envs, budget)
            rnd.mkdir(parents=True, exist_ok=True)
            files.write_npz(rnd / files.METRICS_FILE, {"steps_per_episode": spe, "tasks": tasks, "solved": solved,
                                                       "env_steps": env_steps})
        results["random"] = load_setting(rnd, args.episodes)
    if args.fig7:
        for d in sorted(Path(args.fig7).iterdir()):
            if d.is_dir() and d.name not in ("flat", "ppo", "random"):
                r = load_setting(d, args.episodes)
                if r is not None:
                    results[d.name] = r
    for item in args.beside:
        folder, _, lab = item.partition("=")
        r = load_setting(Path(folder), args.episodes)
        if r is not None:
            results[lab or f"{Path(folder).parent.name}/{Path(folder).name}"] = r
    summary = summarise(results, args.episodes, budget, files.read_json(cached))
    files.write_json(out / "summary.json", summary)
    plot(results, args, out / "ppo_tasks.png")
    print(f"wrote {out / 'summary.json'} and {out / 'ppo_tasks.png'}")


def jax_count(runner) -> np.ndarray:
    """(seeds,) episodes every lane of a seed finished, summed (the record keeps the first --episodes per lane)."""
    return np.asarray(runner.env_state.record.count).sum(axis=1)


def summarise(results: dict, n_episodes: int, budget: int, meta: dict) -> dict:
    windows = episode_windows(n_episodes)
    flat = results["flat"]["steps_per_episode"]
    out = {"env_steps_per_seed": budget, "ppo_timings": meta.get("timings", {}), "settings": {}}
    print(f"\nsteps per episode: mean over seeds [95 % bootstrap CI]; setting - flat (* = CI excludes 0); "
          f"{budget:,} env steps per seed for PPO")
    for k, r in results.items():
        x = r["steps_per_episode"]
        finished = np.isfinite(x).sum(axis=1)
        row = {f"{a}-{b}": window_stats(x, None if k == "flat" else flat, a, b) for a, b in windows}
        # at equal environment steps: successes per 10⁶ steps in each half of the PPO budget (episodes ending later
        # are left out, for every setting)
        half = []
        for lo, hi in ((0, budget / 2), (budget / 2, budget)):
            in_half = (r["env_steps"] > lo) & (r["env_steps"] <= hi)
            half.append(np.sum(r["solved"] & in_half, axis=1) / (budget / 2 / 1e6))
        out["settings"][k] = {"successes_per_1e6_steps": [float(h.mean()) for h in half],
                              "successes_per_1e6_steps_ci95": [list(bootstrap_ci(h)) for h in half],
                              "windows": row, "solved_share": float(np.sum(r["solved"]) / max(finished.sum(), 1)),
                              "episodes_finished_min": int(finished.min()), "episodes_finished_mean":
                                  float(finished.mean()), "env_steps_last_episode_mean":
                                  float(np.mean([np.nanmax(s, initial=0) for s in r["env_steps"]]))}
        cells = []
        for (a, b) in windows:
            w = row[f"{a}-{b}"]
            d = "" if k == "flat" else f" {w['diff']:+.0f}{'*' if w['separated'] else ''}"
            cells.append(f"{a}-{b}: {w['mean']:.0f} [{w['ci95'][0]:.0f}, {w['ci95'][1]:.0f}]{d}")
        sps = out["settings"][k]["successes_per_1e6_steps"]
        print(f"  {k:24s} solved {out['settings'][k]['solved_share']:.2f}, finished {finished.min()}-"
              f"{finished.max()}, successes per 1e6 steps {sps[0]:.1f} / {sps[1]:.1f} | " + " | ".join(cells))
    return out


def band(y: np.ndarray, n_resamples: int = 1_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds (axis 0) and its 95 % percentile-bootstrap band, per column, NaN-aware."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, y.shape[0], (n_resamples, y.shape[0]))
    with np.errstate(invalid="ignore"), __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("ignore", RuntimeWarning)
        means = np.nanmean(y[idx], axis=1)
        return np.nanmean(y, axis=0), np.nanpercentile(means, 2.5, axis=0), np.nanpercentile(means, 97.5, axis=0)


def plot(results: dict, args, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_e, ax_s) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    names = [k for k in results if k not in ("flat", args.label)]
    colours = {k: plt.cm.viridis(v) for k, v in zip(names, np.linspace(0, 0.9, max(1, len(names))), strict=False)}
    colours |= {"flat": "tab:red", args.label: "tab:blue", "random": "tab:grey"}
    label = {"flat": "No skills (flat)", "ppo": "PPO (PureJaxRL style)", "random": "uniform random actions"}
    top = max(np.nanmax(r["env_steps"], initial=1e5) for r in results.values())
    grid = np.logspace(4, np.log10(top), 200)
    for k, r in results.items():
        x = r["steps_per_episode"]
        y = smooth(x, args.smooth)
        m, lo, hi = band(y)
        ep = np.arange(y.shape[1]) + (args.smooth if y.shape[1] < x.shape[1] else 1)
        ax_e.plot(ep, m, color=colours[k], label=label.get(k, k), lw=1.2)
        ax_e.fill_between(ep, lo, hi, color=colours[k], alpha=0.2, lw=0)
        # over environment steps: each seed's smoothed curve read at the steps where its episodes ended
        steps = r["env_steps"][:, -y.shape[1]:]
        per_seed = np.stack([np.interp(grid, s[np.isfinite(s) & np.isfinite(v)], v[np.isfinite(s) & np.isfinite(v)],
                                       left=np.nan, right=np.nan) if np.sum(np.isfinite(s) & np.isfinite(v)) > 1
                             else np.full(grid.shape, np.nan) for s, v in zip(steps, y, strict=True)])
        m, lo, hi = band(per_seed)
        ax_s.plot(grid, m, color=colours[k], lw=1.2)
        ax_s.fill_between(grid, lo, hi, color=colours[k], alpha=0.2, lw=0)
    for ax in (ax_e, ax_s):
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    ax_s.set_xscale("log")
    ax_e.set_xlabel("episode")
    ax_s.set_xlabel("environment steps per seed (PPO: all its lanes)")
    ax_e.set_ylabel(f"steps per episode (moving average of {args.smooth})")
    ax_e.legend(fontsize=8)
    fig.suptitle("Task phase: mean over seeds, 95 % bootstrap band")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
