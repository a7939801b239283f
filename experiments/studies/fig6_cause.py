"""Why does prediction error explore less than novelty here (paper Fig. 6, §3.3, §4.1.2)? The developmental agent
with extra per-window statistics of the top level's choices, the options' intrinsic rewards and their SMDP returns.

    python experiments/studies/fig6_cause.py --motivation prediction_error --seeds 0-3 --steps 100000
    python experiments/studies/fig6_cause.py --motivation novelty --seeds 0-3 --steps 100000
    python experiments/studies/fig6_cause.py --motivation prediction_error --seeds 0-3 --steps 100000 \
        --set prediction_error.sigma=100 --tag sigma100
    python experiments/studies/fig6_cause.py --table          # the tables of every run in the folder

The agent is `imrl_jax.agents.development` unchanged (default config, `run_development`, same random streams and
metrics); the study's agent only scans `agent_step` inside a wrapper that reads, per step, the top-level values at
the choice points and the option's SMDP accumulator and target at its end, and reduces them per 1 000-step window
on device beside the default reductions (which stay as they are). Writes
results/studies/fig6_cause/<tag>_<motivation>.json (per seed and window) and prints one table per run, per
10 000-step bin: the exploration share of choices (expl; expl|sk at choice points where a skill is available) and
of steps (t_exp); the mean intrinsic reward per step on exploration and on skill steps (r_exp, r_sk) and the shares
of steps within 1 % of the reward's maximum 0 (hi) and of its minimum (lo); the executions' mean duration (d), SMDP
return Σγʲr (G), target G + γᵏ max Q(s') (y) and its standard deviation (sy); at choice points with a skill: Q(s,
explore) and max Q(s, skill) (Q_exp, Q_sk, dQ their difference), the share where exploration is greedy (g_exp),
the share of skill choices whose top-level value there is still the initial 0 (Q0) and of those on slots installed
at the last discovery call (new).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.agents import development as dev
from imrl_jax.config import with_overrides
from imrl_jax.learn import cmac, options, qlearning

OUT = Path("results/studies/fig6_cause")
BIN = 10_000

# Per-window sums of the study (x_ prefix: kept apart from the default reductions).
EXTRA = (
    "n_exp_steps", "n_skill_steps", "r_exp", "r_skill", "hi_exp", "hi_skill", "lo_exp", "lo_skill",
    "end_exp", "end_skill", "dur_exp", "dur_skill", "ret_exp", "ret_skill", "y_exp", "y_skill", "td_exp", "td_skill",
    "choices", "choices_exp", "cp", "cp_exp", "cp_q_exp", "cp_q_skill", "cp_greedy_exp", "cp_tie", "cp_fresh",
    "cp_skill_chosen", "r2_exp", "r2_skill", "y2_exp", "y2_skill",
)


class StudyAgent(dev.DevelopmentAgent):
    """`DevelopmentAgent` whose chunk also reduces the study's statistics (stored on the host in `extra`)."""

    runs: list[StudyAgent] = []

    def __init__(self, config):
        super().__init__(config)
        self._chunk = jax.jit(jax.vmap(self._study_chunk, in_axes=(0, 0)))
        self.extra: list[dict[str, np.ndarray]] = []
        self.fresh: list[np.ndarray] = []
        mc = config.motivation_config
        self.r_max = float(mc.k) if config.motivation == "novelty" else 1.0  # reward range [−r_max, 0]
        StudyAgent.runs.append(self)

    def _study_step(self, st, table):
        avail = options.available_in_cluster(table, st.cluster)
        q_top = cmac.q_values(st.top_cmac, st.top_w, st.s, 0)
        new, lg = self.agent_step(st, table)
        skills = avail.at[options.EXPLORATION].set(False)
        has_skill = skills.any()
        q_skill = qlearning.max_available(q_top, skills)
        q_old = cmac.q_values(st.top_cmac, st.top_w, new.s_start, 0)[lg.option]  # Q(s_start, o) before the update
        avail_next = options.available_in_cluster(table, new.cluster)
        y = qlearning.smdp_target(new.smdp, cmac.q_values(st.top_cmac, st.top_w, new.s, 0), False, avail_next)
        ex = {
            "ended": new.need_choice, "dur": new.smdp.steps, "ret": new.smdp.ret, "y": y, "td": y - q_old,
            "has_skill": has_skill, "q_exp": q_top[options.EXPLORATION], "q_skill": q_skill,
            "q_chosen": q_top[lg.option],
        }
        return new, (lg, ex)

    def _study_chunk(self, st, table):
        c = self.config
        st, (lg, ex) = jax.lax.scan(lambda carry, _: self._study_step(carry, table), st, None, length=c.chunk_steps)
        sums = self._reduce(lg)
        sums.update({f"x_{k}": v for k, v in self._reduce_extra(lg, ex).items()})
        return st, (lg.s, lg.action, lg.s_next), sums

    def _reduce_extra(self, lg, ex):
        c = self.config
        n_win = c.chunk_steps // c.window

        def win(x):
            x = x.astype(jnp.float32)
            return x.reshape((n_win, c.window)).sum(axis=1)

        exp = lg.option == options.EXPLORATION
        sk = ~exp
        r = lg.intrinsic
        hi = r > -0.01 * self.r_max
        lo = r < -0.99 * self.r_max
        end = ex["ended"]
        cp = lg.chose & ex["has_skill"]
        z = jnp.zeros_like(r)
        return {
            "n_exp_steps": win(exp), "n_skill_steps": win(sk),
            "r_exp": win(jnp.where(exp, r, z)), "r_skill": win(jnp.where(sk, r, z)),
            "hi_exp": win(exp & hi), "hi_skill": win(sk & hi), "lo_exp": win(exp & lo), "lo_skill": win(sk & lo),
            "end_exp": win(end & exp), "end_skill": win(end & sk),
            "dur_exp": win(jnp.where(end & exp, ex["dur"], 0)), "dur_skill": win(jnp.where(end & sk, ex["dur"], 0)),
            "ret_exp": win(jnp.where(end & exp, ex["ret"], z)), "ret_skill": win(jnp.where(end & sk, ex["ret"], z)),
            "y_exp": win(jnp.where(end & exp, ex["y"], z)), "y_skill": win(jnp.where(end & sk, ex["y"], z)),
            "td_exp": win(jnp.where(end & exp, ex["td"], z)), "td_skill": win(jnp.where(end & sk, ex["td"], z)),
            "choices": win(lg.chose), "choices_exp": win(lg.chose & exp),
            "cp": win(cp), "cp_exp": win(cp & exp),
            "cp_q_exp": win(jnp.where(cp, ex["q_exp"], z)), "cp_q_skill": win(jnp.where(cp, ex["q_skill"], z)),
            "cp_greedy_exp": win(cp & (ex["q_exp"] > ex["q_skill"])),
            "cp_tie": win(cp & (ex["q_exp"] == ex["q_skill"])),
            "cp_fresh": win(cp & sk & (ex["q_chosen"] == 0.0)), "cp_skill_chosen": win(cp & sk),
            "r2_exp": win(jnp.where(exp, r * r, z)), "r2_skill": win(jnp.where(sk, r * r, z)),
            "y2_exp": win(jnp.where(end & exp, ex["y"] ** 2, z)), "y2_skill": win(jnp.where(end & sk, ex["y"] ** 2, z)),
        }

    def run_chunk(self, st, tables):
        st, transitions, sums = self._chunk(st, tables)
        extra = {k[2:]: sums.pop(k) for k in list(sums) if k.startswith("x_")}
        self.extra.append({k: np.asarray(v) for k, v in jax.device_get(extra).items()})
        return st, transitions, sums

    def reset_slots(self, st, fresh, tables):
        self.fresh.append(np.asarray(fresh, bool))
        return super().reset_slots(st, fresh, tables)


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def run(motivation: str, seeds: list[int], steps: int, overrides: list[str], tag: str) -> Path:
    cfg = with_overrides(dev.DevelopmentConfig.for_steps(steps, motivation=motivation), overrides)
    StudyAgent.runs.clear()
    original = dev.DevelopmentAgent
    dev.DevelopmentAgent = StudyAgent  # run_development builds its agent by this name
    try:
        t0 = time.perf_counter()
        res = dev.run_development(cfg, seeds, out=None, checkpoint_every=None, label=f"{tag} {motivation}")
    finally:
        dev.DevelopmentAgent = original
    agent = StudyAgent.runs[-1]
    extra = {k: np.concatenate([e[k] for e in agent.extra], axis=1) for k in EXTRA}  # (seeds, windows)
    # Skill choices on slots installed within the last 5 000 steps (fresh memories / models and values).
    choices = res.per_skill["choices"]  # (seeds, windows, O)
    period_w = cfg.ogahc.period // cfg.window
    recent = np.zeros_like(choices[..., 0], dtype=float)
    for j, fresh in enumerate(agent.fresh):  # the j-th discovery call, after window (j + 1) * period_w
        start = (j + 1) * period_w
        sl = slice(start, start + period_w)
        recent[:, sl] += (choices[:, sl, :] * fresh[:, None, :]).sum(-1)
    data = {
        "motivation": motivation, "seeds": seeds, "steps": steps, "overrides": overrides, "tag": tag,
        "window": cfg.window, "wall_s": time.perf_counter() - t0,
        "explore_share": res.metrics["explore_share"].tolist(),
        "success_ratio": np.nan_to_num(res.metrics["success_ratio"], nan=-1).tolist(),
        "n_skills": res.metrics["n_skills"].tolist(),
        "n_installed": res.metrics["n_installed"].tolist(),
        "choices_fresh_slots": recent.tolist(),
        "extra": {k: v.tolist() for k, v in extra.items()},
    }
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{tag}_{motivation}.json"
    path.write_text(json.dumps(data))
    return path


def summarise(data: dict, start: int = 20_000) -> dict:
    """Per 10 000-step bin (pooled over seeds) and over [start, end): the table's columns."""
    w = data["window"]
    x = {k: np.asarray(v, float) for k, v in data["extra"].items()}
    for k in EXTRA:  # runs written before a statistic was added
        x.setdefault(k, np.zeros_like(x["choices"]))
    x["fresh"] = np.asarray(data["choices_fresh_slots"], float)
    n_win = x["choices"].shape[1]
    per = BIN // w

    def cols(sl):
        s = {k: v[:, sl].sum() for k, v in x.items()}

        def div(a, b):
            return float(a / b) if b > 0 else float("nan")

        # explore share: the seed mean of each seed's pooled share (as the figure's metric)
        share = np.nanmean(np.where(x["choices"][:, sl].sum(1) > 0,
                                    x["choices_exp"][:, sl].sum(1) / np.maximum(x["choices"][:, sl].sum(1), 1),
                                    np.nan))
        def sd(k, k2, n):  # standard deviation from the sums of x and x² over n items
            return float(np.sqrt(max(s[k2] / s[n] - (s[k] / s[n]) ** 2, 0.0))) if s[n] > 0 else float("nan")

        return {
            "explore_share": float(share),
            "explore_share_cp": div(s["cp_exp"], s["cp"]),
            "r_exp": div(s["r_exp"], s["n_exp_steps"]), "r_skill": div(s["r_skill"], s["n_skill_steps"]),
            "hi_exp": div(s["hi_exp"], s["n_exp_steps"]), "hi_skill": div(s["hi_skill"], s["n_skill_steps"]),
            "sd_r_exp": sd("r_exp", "r2_exp", "n_exp_steps"), "sd_r_skill": sd("r_skill", "r2_skill", "n_skill_steps"),
            "sd_y_exp": sd("y_exp", "y2_exp", "end_exp"), "sd_y_skill": sd("y_skill", "y2_skill", "end_skill"),
            "lo_exp": div(s["lo_exp"], s["n_exp_steps"]), "lo_skill": div(s["lo_skill"], s["n_skill_steps"]),
            "dur_exp": div(s["dur_exp"], s["end_exp"]), "dur_skill": div(s["dur_skill"], s["end_skill"]),
            "ret_exp": div(s["ret_exp"], s["end_exp"]), "ret_skill": div(s["ret_skill"], s["end_skill"]),
            "y_exp": div(s["y_exp"], s["end_exp"]), "y_skill": div(s["y_skill"], s["end_skill"]),
            "td_exp": div(s["td_exp"], s["end_exp"]), "td_skill": div(s["td_skill"], s["end_skill"]),
            "q_exp": div(s["cp_q_exp"], s["cp"]), "q_skill": div(s["cp_q_skill"], s["cp"]),
            "dq": div(s["cp_q_exp"] - s["cp_q_skill"], s["cp"]),
            "greedy_exp": div(s["cp_greedy_exp"], s["cp"]), "tie": div(s["cp_tie"], s["cp"]),
            "fresh_q0": div(s["cp_fresh"], s["cp_skill_chosen"]),
            "fresh_slot": div(s["fresh"], s["choices"] - s["choices_exp"]),
            "exp_time": div(s["n_exp_steps"], s["n_exp_steps"] + s["n_skill_steps"]),
            "choices_per_1k": div(s["choices"] * 1000, (sl.stop - sl.start) * w * x["choices"].shape[0]),
        }

    bins = [cols(slice(i, min(i + per, n_win))) for i in range(0, n_win, per)]
    return {"bins": bins, "pooled": cols(slice(start // w, n_win))}


COLUMNS = [
    ("explore_share", "expl", "{:5.2f}"), ("explore_share_cp", "expl|sk", "{:7.2f}"),
    ("exp_time", "t_exp", "{:5.2f}"), ("r_exp", "r_exp", "{:6.3f}"), ("r_skill", "r_sk", "{:6.3f}"),
    ("hi_exp", "hi_exp", "{:6.2f}"), ("hi_skill", "hi_sk", "{:5.2f}"), ("lo_exp", "lo_exp", "{:6.2f}"),
    ("lo_skill", "lo_sk", "{:5.2f}"), ("dur_exp", "d_exp", "{:5.1f}"), ("dur_skill", "d_sk", "{:6.1f}"),
    ("ret_exp", "G_exp", "{:7.2f}"), ("ret_skill", "G_sk", "{:7.2f}"), ("y_exp", "y_exp", "{:7.2f}"),
    ("y_skill", "y_sk", "{:7.2f}"), ("sd_y_exp", "sy_exp", "{:6.2f}"), ("sd_y_skill", "sy_sk", "{:6.2f}"),
    ("q_exp", "Q_exp", "{:7.2f}"), ("q_skill", "Q_sk", "{:7.2f}"), ("dq", "dQ", "{:6.2f}"),
    ("greedy_exp", "g_exp", "{:5.2f}"), ("fresh_q0", "Q0", "{:5.2f}"), ("fresh_slot", "new", "{:5.2f}"),
]


def table(data: dict) -> str:
    summ = summarise(data)
    head = f"{'bin':>9} " + " ".join(f"{h:>{len(f.format(0.0))}}" for _, h, f in COLUMNS)
    lines = [f"{data['tag']} {data['motivation']} seeds {data['seeds'][0]}-{data['seeds'][-1]} "
             f"{' '.join(data['overrides'])}", head]
    for i, b in enumerate(summ["bins"]):
        lines.append(f"{i * 10:>3}-{(i + 1) * 10:>3}k " + " ".join(f.format(b[k]) for k, _, f in COLUMNS))
    lines.append(f"{'20k-end':>9} " + " ".join(f.format(summ["pooled"][k]) for k, _, f in COLUMNS))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--motivation", default="prediction_error")
    ap.add_argument("--seeds", default="0-3")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--tag", default="default")
    ap.add_argument("--table", action="store_true", help="print the tables of the runs in the folder and stop")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.table:
        for p in sorted(OUT.glob("*.json")):
            if p.name == "summary.json":
                continue
            print(table(json.loads(p.read_text())), "\n")
        return
    from imrl_jax.runtime.cores import single_threaded_xla

    single_threaded_xla()
    path = run(args.motivation, parse_seeds(args.seeds), args.steps, args.set, args.tag)
    print(table(json.loads(path.read_text())))


if __name__ == "__main__":
    main()
