"""The notebook surface: open what the experiments wrote and draw results as figures that display inline.

    res = load_results("results/main/run")          # whatever an experiment wrote, recognised by its files
    plot_graph(res, step=None, seed=0)              # Fig. 4: Isomap of one seed's graph by valley, by cluster, skills
    plot_success(res); plot_explore(res)            # Figs. 5 and 6 (one run or {name: run})
    plot_tasks(task_results, flat_results)          # Fig. 7: steps per episode, moving average, mean ± SEM
    plot_arm_sequence(random_rollout(60))           # the octopus arm
    plot_cluster_shapes(octopus_res); plot_skill_execution(octopus_res)   # Fig. 9's drawing of one skill

Every plot function returns a `matplotlib.figure.Figure` made without pyplot: nothing here switches matplotlib's
backend or leaves figures open, and a notebook displays the returned figure once (`%matplotlib inline`). The
drawing itself is `figures`, `plots` and `envs.octopus_render`; this module only picks the data and lays out axes.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from imrl_jax import files
from imrl_jax.analysis import figures
from imrl_jax.analysis.fig7 import smooth as smooth_episodes
from imrl_jax.analysis.plots import plot_transition_graph
from imrl_jax.analysis.results import mean_sem

SKILL_START, SKILL_END = "#f5d90a", "#d62728"  # Fig. 9: the arm yellow where a skill starts, red where it ends
SUMMARY_FILE = "summary.json"  # an octopus development's numbers
IMAGE_SUFFIXES = (".png", ".gif")


# ---------------------------------------------------------------------------------------------------- results
@dataclasses.dataclass(frozen=True)
class OctopusResults:
    """An octopus developmental period's folder (`run_octopus_development(..., out=)`): summary.json (per seed the
    final skills, clusters, ES generations; timings), per chunk metrics (seeds, chunks) and its snapshots."""

    folder: Path
    config: Any  # OctopusDevelopmentConfig
    seeds: list[int]
    summary: dict[str, Any]
    chunks: dict[str, np.ndarray]  # n_nodes, n_clusters, n_established, n_skills: (seeds, chunks)
    sums: dict[str, np.ndarray]  # whole-run sums per seed (and option slot): successes, failures, steps, ...
    snapshots: dict[int, Path]  # step -> snapshot_<step>.npz


@dataclasses.dataclass(frozen=True)
class FigureFolder:
    """The output folder of a figure or study that holds no run of its own (Figures 5/6, 9, 10, the studies; their
    runs are cached elsewhere): its JSON documents and npz files by name, its pictures."""

    folder: Path
    documents: dict[str, Any]  # file stem -> contents of every *.json
    arrays: dict[str, dict[str, np.ndarray]]  # file stem -> the arrays of every *.npz (never unpickled)
    images: list[Path]

    @property
    def summary(self) -> Any:
        """The contents of summary.json (None without one), where the figure scripts write their numbers."""
        return self.documents.get("summary")


def load_results(folder: str | Path):
    """Open anything the experiments wrote, recognised by its files (npz read with allow_pickle=False, JSON;
    never a pickle), with the checks of the project's own readers:

    - a development run (run.json kind "development", or config.json with final skills): `Results`
      (`agents.development_results.load_results`), e.g. a Figure 5 run under results/development/;
    - a task-phase setting (kind "tasks"): `TaskResults` (`agents.protocol.load_task_results`);
    - an octopus developmental period (kind "octopus_development"): `OctopusResults`;
    - the main job's folder (results/main: a run in `run/`): that run's `Results`;
    - a folder of finished run folders (Figure 7's --out: one setting per folder and "flat"; the development
      cache; a sweep): {folder name: results}, unfinished ones left out with a warning;
    - a figure's or study's folder of JSON and npz files and pictures (Figures 5/6, 9, 10, the studies):
      `FigureFolder`.

    A missing folder raises FileNotFoundError; a folder of none of these kinds, or a damaged or foreign file,
    `files.FileFormatError` naming the folder or file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such results folder")
    loaded = _load_run(folder)
    if loaded is not None:
        return loaded
    if files.is_finished(folder / "run") or (folder / "run" / files.IDENTITY_FILE).exists():
        return load_results(folder / "run")
    runs, unfinished = {}, []
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        if (sub / files.IDENTITY_FILE).exists() or (sub / files.CONFIG_FILE).exists():
            if files.is_finished(sub):
                runs[sub.name] = load_results(sub)
            else:
                unfinished.append(sub.name)
    if unfinished:
        warnings.warn(f"{folder}: left out unfinished runs {unfinished}", stacklevel=2)
    if runs:
        return runs
    images = sorted(p for p in folder.iterdir() if p.suffix in IMAGE_SUFFIXES)
    documents = {p.stem: files.read_json(p) for p in sorted(folder.glob("*.json"))}
    arrays = {p.stem: files.read_npz(p) for p in sorted(folder.glob("*.npz"))}
    if documents or images:
        return FigureFolder(folder, documents, arrays, images)
    raise files.FileFormatError(
        f"{folder}: not a results folder of imrl-jax (no {files.IDENTITY_FILE}, {files.CONFIG_FILE} with "
        f"{files.METRICS_FILE}, run/, finished run folders, JSON files or pictures)"
        + (f"; unfinished runs {unfinished}" if unfinished else ""))


def _load_run(folder: Path):
    """The run in `folder` by its kind, or None where the folder holds no run of its own."""
    from imrl_jax.agents import development_results, octopus_development, protocol

    doc = files.read_identity(folder)  # a damaged run.json raises, naming it
    kind = doc["kind"] if doc is not None else None
    if kind is None:
        if not (folder / files.CONFIG_FILE).exists():
            return None
        meta = files.read_json(folder / files.CONFIG_FILE)  # a folder written before identity files
        kind = (development_results.RUN_KIND if isinstance(meta, dict) and "final_skills" in meta
                else protocol.TASK_KIND if isinstance(meta, dict) and "total_steps" in meta else None)
        if kind is None:
            raise files.FileFormatError(f"{folder / files.CONFIG_FILE}: neither a development nor a task-phase "
                                        f"results file; {files.FIX_FOLDER}")
    if not files.is_finished(folder):
        raise files.FileFormatError(f"{folder}: the {kind} run there is not finished (no {files.METRICS_FILE})")
    if kind == development_results.RUN_KIND:
        return development_results.load_results(folder)
    if kind == protocol.TASK_KIND:
        return protocol.load_task_results(folder)
    if kind == octopus_development.RUN_KIND:
        return _load_octopus(folder)
    raise files.FileFormatError(f"{folder / files.IDENTITY_FILE}: a run of kind {kind!r}, which load_results "
                                f"does not read")


def _load_octopus(folder: Path) -> OctopusResults:
    """An octopus development folder, its summary and metrics checked against its run.json and each other."""
    from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig
    from imrl_jax.agents.octopus_development import run_identity

    summary = files.read_json(folder / SUMMARY_FILE)
    arrays = files.read_npz(folder / files.METRICS_FILE)
    try:
        config = OctopusDevelopmentConfig.from_dict(summary["config"])
        seeds = [int(s) for s in summary["seeds"]]
    except (KeyError, TypeError, ValueError) as e:
        raise files.FileFormatError(f"{folder / SUMMARY_FILE}: no octopus development config and seeds ({e}); "
                                    f"{files.FIX_FOLDER}") from None
    files.verify_results(folder, summary, arrays, None, run_identity(config, seeds))
    chunks = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("chunk/")}
    n_chunks = config.total_steps // config.chunk_steps
    for k, v in chunks.items():
        files.check_shape(folder / files.METRICS_FILE, f"chunk/{k}", v, (len(seeds), n_chunks))
    return OctopusResults(folder, config, seeds, summary, chunks,
                          {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("sum/")},
                          _snapshots(folder))


def _snapshots(folder: Path) -> dict[int, Path]:
    """{step: snapshot_<step>.npz} of a development folder, by step."""
    found = {p.stem.split("_", 1)[1]: p for p in Path(folder).glob("snapshot_*.npz")}
    return {int(k): found[k] for k in sorted(found, key=lambda k: int(k) if k.isdigit() else -1) if k.isdigit()}


def snapshot_path(res, step: int | None = None) -> Path:
    """The snapshot file of a development run (`Results` with a folder, or `OctopusResults`) at `step` (default:
    the last one written), e.g. the task phase's input. Raises ValueError naming the steps there are."""
    folder = getattr(res, "folder", None)
    if folder is None:
        raise ValueError("this run has no folder (run it with out=... or run_or_load) and so no snapshots")
    found = _snapshots(folder)
    if not found:
        raise ValueError(f"{folder}: no snapshot_<step>.npz files")
    step = max(found) if step is None else int(step)
    if step not in found:
        raise ValueError(f"{folder}: no snapshot at step {step}; there are {sorted(found)}")
    return found[step]


# ---------------------------------------------------------------------------------------------- multi-valley
def _figure(figsize):
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def _seed_index(seeds, seed: int) -> int:
    seeds = [int(s) for s in seeds]
    if int(seed) not in seeds:
        raise ValueError(f"seed {seed} is not a seed of this run; its seeds are {seeds}")
    return seeds.index(int(seed))


def _by_name(res) -> dict[str, Any]:
    """{name: development Results}: a mapping as given, one run under its motivation's name."""
    if isinstance(res, Mapping):
        if not res:
            raise ValueError("no results to plot")
        return dict(res)
    return {res.config.motivation: res}


def plot_graph(res, step: int | None = None, seed: int = 0, skills: bool = True):
    """Fig. 4 for one seed: the transition graph kept at `step` (default the last kept; `res.graphs`) as a 2-D
    Isomap embedding, coloured by valley (left) and by OGAHC cluster (right). With `skills`, where `step` is the
    run's last discovery (its end), each skill is an arrow from its source cluster's centre to its target's."""
    if not res.graphs:
        raise ValueError("this run kept no graphs (DevelopmentConfig.graph_steps is empty)")
    step = max(res.graphs) if step is None else int(step)
    if step not in res.graphs:
        raise ValueError(f"no graph kept at step {step}; kept: {sorted(res.graphs)}")
    i = _seed_index(res.seeds, seed)
    if i >= len(res.graphs[step]):  # a seed whose graph had < 2 nodes at a discovery keeps no record
        raise ValueError(f"seed {seed} kept no graph at step {step} (fewer than 2 nodes then)")
    rec = res.graphs[step][i]
    graph = figures.graph_from_record(rec)
    fig = _figure((10, 4.8))
    left, right = fig.subplots(1, 2)
    _, pos = plot_transition_graph(graph, rec["valley"], ax=left, label_name="valley")
    plot_transition_graph(graph, rec["labels"], ax=right, positions=pos, label_name="cluster")
    n_clusters = len(set(rec["labels"].tolist()) - {-1})
    left.set_title(f"seed {seed}, {step} steps: {graph.n_nodes} nodes, by valley")
    title = f"by OGAHC cluster ({n_clusters})"
    if skills and step == res.config.total_steps:
        pairs = res.final_skills[i]
        _skill_arrows(right, pos, rec["labels"], pairs)
        title += f", {len(pairs)} skills"
    right.set_title(title)
    return fig


def _skill_arrows(ax, pos: np.ndarray, labels: np.ndarray, pairs) -> None:
    """Arrows from cluster centre to cluster centre (mean embedded position of the cluster's nodes), bent so that
    the two skills of a pair (a -> b, b -> a) stay apart."""
    from matplotlib.patches import FancyArrowPatch

    centre = {int(c): pos[labels == c].mean(axis=0) for c in np.unique(labels) if c >= 0}
    for a, b in pairs:
        if a in centre and b in centre:
            ax.add_patch(FancyArrowPatch(centre[a], centre[b], arrowstyle="-|>", mutation_scale=14, lw=1.6,
                                         color="k", connectionstyle="arc3,rad=0.2", zorder=4))


def plot_success(res, bin_steps: int = 5_000):
    """Fig. 5: the skills' success ratio over the developmental period, mean ± SEM over seeds in bins of
    `bin_steps`; `res` one development `Results` or {name: Results}."""
    fig = _figure((6, 4))
    figures.draw_success(fig.subplots(), _by_name(res), bin_steps)
    return fig


def plot_explore(res, bin_steps: int = 5_000):
    """Fig. 6: the share of option choices that explore and that practise a skill, mean over seeds; one panel
    per run of `res` (one `Results` or {name: Results})."""
    runs = _by_name(res)
    fig = _figure((5 * len(runs), 3.6))
    figures.draw_explore(np.atleast_1d(fig.subplots(1, len(runs))), runs, bin_steps)
    return fig


def plot_tasks(task_results, flat_results=None, smooth: int = 50, optimum: float | None = None):
    """Fig. 7: steps per episode of the task phase, a moving average over `smooth` episodes (`fig7.smooth`),
    mean ± SEM over seeds, log scale. task_results: one `TaskResults` or {label: TaskResults} (a Figure 7 folder
    from `load_results`; its "flat" entry is taken as the flat agent); flat_results: the flat agent's
    `TaskResults`, drawn red as "No skills"; optimum: a reference line (steps per episode)."""
    import matplotlib

    runs = dict(task_results) if isinstance(task_results, Mapping) else {"skills": task_results}
    if flat_results is None:
        flat_results = runs.pop("flat", None)
    if not runs and flat_results is None:
        raise ValueError("no task-phase results to plot")
    colours = matplotlib.colormaps["viridis"](np.linspace(0, 0.9, max(1, len(runs))))
    curves = [(label, r, c) for (label, r), c in zip(runs.items(), colours, strict=True)]
    if flat_results is not None:
        curves.append(("No skills", flat_results, "tab:red"))
    fig = _figure((6.5, 4.2))
    ax = fig.subplots()
    for label, r, c in curves:
        x = np.asarray(r.steps_per_episode, np.float64)
        y = smooth_episodes(x, smooth)
        mean, sem = mean_sem(y, axis=0)
        ep = np.arange(y.shape[1]) + (smooth if y.shape[1] < x.shape[1] else 1)  # the window's last episode
        ax.plot(ep, mean, color=c, label=label, lw=1.2)
        ax.fill_between(ep, np.maximum(mean - sem, 1), mean + sem, color=c, alpha=0.25, lw=0)
    if optimum is not None:
        ax.axhline(optimum, color="k", ls="--", lw=1, label="optimum")
    ax.set_yscale("log")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"steps per episode (moving average of {smooth})" if smooth > 1 else "steps per episode")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return fig


# ---------------------------------------------------------------------------------------------------- octopus
def _arm():
    from imrl_jax.envs.octopus import OctopusArm

    env = OctopusArm()
    return env, env.developmental_params()


def state_from_obs(obs):
    """The arm's `EnvState` (time 0) from a raw 98-D observation [θ, ω, U_1..U_12 (x, y, vx, vy), L_1..L_12]: a
    graph node or skill-table node is such an observation."""
    import jax.numpy as jnp

    from imrl_jax.envs.octopus import EnvState

    obs = jnp.asarray(obs, jnp.float32)
    n = (obs.shape[-1] - 2) // 8
    if obs.shape != (2 + 8 * n,) or n < 1:
        raise ValueError(f"an octopus observation has 2 + 8·N values, got shape {tuple(obs.shape)}")
    per_node = obs[2:].reshape(2, n, 4)
    return EnvState(theta=obs[0], omega=obs[1], pos=per_node[..., :2], vel=per_node[..., 2:],
                    time=jnp.zeros((), jnp.int32))


@functools.cache
def _arm_step():
    """jit of one step of the arm in developmental mode, (EnvState, action (3,)) -> EnvState: one compile for the
    random rollouts and every skill execution drawn (their loops are short: tens of steps)."""
    import jax

    env, params = _arm()
    return jax.jit(lambda st, a: env.step(jax.random.PRNGKey(0), st, a, params)[1])  # deterministic: key unused


def random_rollout(n_steps: int = 60, seed: int = 0, hold: int = 10):
    """The arm from rest under uniform random actions in [−1, 1]³, each held for `hold` steps (as the exploration
    option acts, docs/octopus.md), developmental mode: an `EnvState` with a leading time axis (n_steps + 1)."""
    import jax
    import jax.numpy as jnp

    if n_steps < 1 or hold < 1:
        raise ValueError(f"n_steps and hold must be >= 1, got {n_steps}, {hold}")
    env, params = _arm()
    _, rest = env.reset(jax.random.PRNGKey(seed), params)
    held = np.asarray(jax.random.uniform(jax.random.PRNGKey(seed), (-(-n_steps // hold), 3), minval=-1.0,
                                         maxval=1.0))
    states = [rest]
    for a in np.repeat(held, hold, axis=0)[:n_steps]:
        states.append(_arm_step()(states[-1], jnp.asarray(a)))
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


def plot_arm_sequence(states, colours=(SKILL_START, SKILL_END), title: str | None = None, targets=None,
                      every: int = 1, alpha: float = 0.45):
    """A trajectory of one arm (an `EnvState` with a leading time axis, or a list) drawn in one axis, every
    `every`-th state and the last, faded from colours[0] (first) to colours[1] (last): the paper's Fig. 9
    drawing (`octopus_render.draw_arm`). targets: points or {label: (x, y)} drawn as stars."""
    from matplotlib.colors import LinearSegmentedColormap

    from imrl_jax.envs.octopus_render import draw_arm, states_list

    frames = states_list(states)
    if not frames:
        raise ValueError("no states to draw")
    keep = sorted(set(range(0, len(frames), max(1, int(every)))) | {len(frames) - 1})
    cmap = LinearSegmentedColormap.from_list("arm", list(colours))
    env, params = _arm()
    fig = _figure((6.5, 4.5))
    ax = fig.subplots()
    for k, t in enumerate(keep):
        draw_arm(ax, env, frames[t], params, targets=targets if k == len(keep) - 1 else None,
                 face=cmap(k / max(1, len(keep) - 1)), alpha=alpha, nodes=False)
    ax.set_title(title or f"{len(frames) - 1} steps, {len(keep)} arms drawn", fontsize=9)
    return fig


def _octopus_seed(source, seed: int, step: int | None):
    """(skill table, the slots' best ES weights (O, 297), skills config) of one seed of an octopus run (its
    snapshot at `step`) or of an octopus snapshot file (`seed` then its index there)."""
    from imrl_jax.agents.octopus_config import OctopusSkillConfig
    from imrl_jax.agents.octopus_development import DOMAIN
    from imrl_jax.learn.options import SkillTable

    if isinstance(source, OctopusResults):
        path, i, skills_cfg = snapshot_path(source, step), _seed_index(source.seeds, seed), source.config.skills
    else:
        path, i, skills_cfg = Path(source), int(seed), OctopusSkillConfig()
    snap = files.load_snapshot(path)
    if "domain" not in snap or str(np.asarray(snap["domain"])) != DOMAIN:
        raise files.FileFormatError(f"{path}: not an octopus development snapshot (no domain entry {DOMAIN!r})")
    if not 0 <= i < snap.n_seeds:
        raise ValueError(f"{path}: seed index {i} out of range (the snapshot holds {snap.n_seeds} seeds)")
    table = SkillTable(**{f: np.asarray(snap[f"table/{f}"][i]) for f in files.TABLE_FIELDS})
    return table, np.asarray(snap["option_w"][i]), skills_cfg


def _medoids(table) -> dict[int, tuple[np.ndarray, int]]:
    """Per cluster of a skill table: (the valid node nearest the cluster's mean, raw units; its node count)."""
    nodes, valid = np.asarray(table.nodes, np.float64), np.asarray(table.node_valid)
    labels = np.asarray(table.node_cluster)
    out = {}
    for c in np.unique(labels[valid]):
        members = nodes[valid & (labels == c)]
        out[int(c)] = (members[np.argmin(((members - members.mean(0)) ** 2).sum(1))], len(members))
    return out


def _skills(table) -> list[tuple[int, int, int]]:
    """(slot, source cluster, target cluster) of every valid skill of a table (slot 0, exploration, left out)."""
    valid = np.asarray(table.option_valid)
    src, dst = np.asarray(table.option_src), np.asarray(table.option_dst)
    return [(int(o), int(src[o]), int(dst[o])) for o in np.flatnonzero(valid) if o != 0]


def plot_cluster_shapes(source, seed: int = 0, step: int | None = None, columns: int = 4):
    """The clusters of an octopus developmental period as arm shapes: per cluster of one seed's skill table (at
    the snapshot of `step`, default the last), the arm of its medoid node (the node nearest the cluster's mean,
    raw units), titled with its node count and the clusters its skills lead to. source: `OctopusResults` or a
    snapshot file (then `seed` is the seed's index in it)."""
    from imrl_jax.envs.octopus_render import draw_arm

    table, _, _ = _octopus_seed(source, seed, step)
    medoids = _medoids(table)
    if not medoids:
        raise ValueError(f"seed {seed}: the skill table holds no nodes")
    skills = _skills(table)
    env, params = _arm()
    cols = min(columns, len(medoids))
    rows = -(-len(medoids) // cols)
    fig = _figure((3.2 * cols, 2.4 * rows))
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, (c, (node, count)) in zip(axes, medoids.items(), strict=False):
        draw_arm(ax, env, state_from_obs(node), params, nodes=False, surface=False)
        to = sorted({d for _, s, d in skills if s == c})
        ax.set_title(f"cluster {c}: {count} nodes" + (f", skills to {to}" if to else ""), fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[len(medoids):]:
        ax.set_axis_off()
    return fig


def execute_skill(source, seed: int = 0, option: int | None = None, step: int | None = None):
    """One execution of a skill of an octopus run with its best ES weights (as the task phase runs it: a = tanh(W
    s + b) on the scaled state, until the arm reaches another cluster or `interrupt_steps` pass). It starts at
    rest where the skill's source cluster is the rest state's, else at its source cluster's medoid node. option:
    the skill's slot (default: the first skill that starts at rest, else the first skill).

    Returns (states: `EnvState` with a leading time axis (steps + 1), info: {option, source, target, steps,
    outcome ("success", "failure" or "interrupted"), clusters (the cluster after each step)})."""
    import jax
    import jax.numpy as jnp

    from imrl_jax.agents.octopus_development import skill_end
    from imrl_jax.envs.scaling import scale
    from imrl_jax.learn import linear, options

    table, weights, skills_cfg = _octopus_seed(source, seed, step)
    skills = _skills(table)
    if not skills:
        raise ValueError(f"seed {seed}: this run found no skills (a longer developmental period finds some)")
    env, params = _arm()
    obs, rest = env.reset(jax.random.PRNGKey(0), params)
    rest_cluster = int(options.nearest_cluster(table, obs.astype(jnp.float32)))
    if option is None:
        option = next((o for o, s, _ in skills if s == rest_cluster), skills[0][0])
    match = [(s, d) for o, s, d in skills if o == int(option)]
    if not match:
        raise ValueError(f"seed {seed}: no skill in slot {option}; skills (slot, source, target): {skills}")
    src, dst = match[0]
    start = rest if src == rest_cluster else state_from_obs(_medoids(table)[src][0])
    theta = jnp.asarray(weights[int(option)])
    tbl = jax.tree.map(jnp.asarray, table)
    states, clusters, outcome = [start], [], "interrupted"
    for t in range(1, skills_cfg.interrupt_steps + 1):  # at most interrupt_steps jitted steps
        obs = env.get_obs(states[-1])
        states.append(_arm_step()(states[-1], linear.policy(theta, scale(obs, env.bounds))))
        cluster = options.nearest_cluster(tbl, env.get_obs(states[-1]).astype(jnp.float32))
        clusters.append(int(cluster))
        code, _, end, cut = skill_end(tbl, jnp.int32(option), cluster, jnp.int32(t), jnp.float32(1.0), skills_cfg)
        if bool(end):
            outcome = "interrupted" if bool(cut) else "success" if int(code) == options.SUCCESS else "failure"
            break
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *states)
    return stacked, {"option": int(option), "source": src, "target": dst, "steps": len(states) - 1,
                     "outcome": outcome, "clusters": clusters}


def plot_skill_execution(source, seed: int = 0, option: int | None = None, step: int | None = None):
    """Fig. 9's drawing of one skill execution (`execute_skill`): the arm at every step, yellow at the start to
    red at the end."""
    states, info = execute_skill(source, seed, option, step)
    return plot_arm_sequence(states, title=f"seed {seed}: skill {info['option']} (cluster {info['source']} → "
                                           f"{info['target']}), {info['steps']} steps, {info['outcome']}")
