"""The files of a developmental period: its `Results`, results folder (config.json, metrics.npz, run.json),
snapshots for the task phase and checkpoint signature (formats: docs/runtime.md)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from imrl_jax import files
from imrl_jax.agents.development_config import DevelopmentConfig
from imrl_jax.config import added_at_default
from imrl_jax.envs.multivalley import MultiValley

# Metric names with a (seed, window) layout in Results.metrics.
WINDOW_METRICS = (
    "success_ratio",
    "n_successes",
    "n_failures",
    "explore_share",
    "explore_time_share",
    "n_choices",
    "intrinsic_reward",
)
CHUNK_METRICS = ("n_nodes", "n_clusters", "n_skills", "n_installed")  # n_installed: slots given a new skill


@dataclasses.dataclass
class Results:
    """What `run_development` returns. metrics[name] has shape (n_seeds, n_windows) for window metrics (steps
    at `steps`) and (n_seeds, n_chunks) for chunk metrics (steps at `chunk_steps`)."""

    config: DevelopmentConfig
    seeds: list[int]
    steps: np.ndarray
    chunk_steps: np.ndarray
    metrics: dict[str, np.ndarray]
    per_skill: dict[str, np.ndarray]  # successes/failures (n_seeds, n_windows, O) by option slot
    graphs: dict[int, list[dict[str, np.ndarray]]]  # step -> per-seed {nodes, counts, labels, valley}
    final_skills: list[list[tuple[int, int]]]
    timings: dict[str, float]
    folder: Path | None = None


def _label_valleys(env: MultiValley, nodes_scaled: np.ndarray) -> np.ndarray:
    low, high = env.bounds
    raw = low + nodes_scaled * (high - low)
    return env.valley_index(np.asarray(raw[:, :2]))  # numpy: no compile per graph size


def _graph_record(env, graph, partition, scale=None) -> dict[str, np.ndarray]:
    """One kept graph: nodes in the scaled state (the graph's coordinates divided by `scale`), edges, labels."""
    coo = graph.counts.tocoo()
    nodes = graph.nodes if scale is None else graph.nodes / np.asarray(scale, np.float64)
    extra = {} if scale is None else {"scale": np.asarray(scale, np.float32)}  # graph coordinates = nodes ⊙ scale
    return {
        **extra,
        "nodes": nodes.astype(np.float32),
        "edges": np.stack([coo.row, coo.col]).astype(np.int32),
        "edge_counts": coo.data.astype(np.float32),
        "labels": (partition.labels if partition is not None else np.full(graph.n_nodes, -1)).astype(np.int32),
        "valley": _label_valleys(env, nodes).astype(np.int32),
    }


def chunk_rate(res: Results) -> float:
    """Agent steps/s of the jitted chunks after the first (which compiles), summed over the seeds — and over the
    parts of a run split across processes, which run side by side."""
    steps = res.config.total_steps - res.config.chunk_steps
    parts = res.timings.get("parts", [{**res.timings, "n_seeds": len(res.seeds)}])
    return float(sum(p["n_seeds"] * steps / p["chunks_s"] if p["chunks_s"] > 0 else np.nan for p in parts))


CHECKPOINT_FILE = "checkpoint.npz"
LEGACY_CHECKPOINT_FILE = "checkpoint.pkl"  # written by earlier versions; never read


def _signature(config: DevelopmentConfig, seeds: list[int]) -> dict[str, Any]:
    """What a checkpoint must match to be resumed: the config and the seeds. Nested configs added later
    (`metadata={"added": True}`, e.g. `competence_progress`) are left out at their defaults, so a checkpoint
    written before they existed still resumes."""
    data = config.to_dict()
    for f in dataclasses.fields(config):
        if dataclasses.is_dataclass(getattr(config, f.name)) and added_at_default(config, f):
            del data[f.name]
    return {"config": data, "seeds": list(seeds)}


RUN_KIND = "development"


def run_identity(config: DevelopmentConfig, seeds: Sequence[int]) -> files.RunIdentity:
    """The identity of a development results folder (its run.json): the config and the seeds."""
    return files.RunIdentity(RUN_KIND, config, seeds)


def claim_folder(folder: str | Path, config: DevelopmentConfig, seeds: Sequence[int]) -> bool:
    """Make `folder` the results folder of (config, seeds) before the run (`files.claim`): refused where it is not
    writable or holds another run, or holds snapshots of a run it does not name. Returns True where the run is
    finished there."""
    folder = Path(folder)
    ident = run_identity(config, seeds)
    if (folder.is_dir() and files.read_identity(folder) is None and not (folder / files.CONFIG_FILE).exists()
            and not (folder / CHECKPOINT_FILE).exists() and any(folder.glob("snapshot_*.npz"))):
        raise files.FileFormatError(f"{folder} holds snapshots of a run that it does not name (no "
                                    f"{files.IDENTITY_FILE}, {files.CONFIG_FILE} or checkpoint); {files.FIX_FOLDER}")
    return files.claim(folder, ident)


def _metrics(win_sums, chunk_vals, window: int):
    cat = {k: np.concatenate(v, axis=1) for k, v in win_sums.items()}  # (S, W, ...) per chunk -> all windows
    succ, fail, choices = cat["successes"], cat["failures"], cat["choices"]
    ns, nf = succ[:, :, 1:].sum(-1), fail[:, :, 1:].sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        success_ratio = np.where(ns + nf > 0, ns / np.maximum(ns + nf, 1), np.nan)
        n_choices = choices.sum(-1)
        explore_share = np.where(n_choices > 0, choices[:, :, 0] / np.maximum(n_choices, 1), np.nan)
    metrics = {
        "success_ratio": success_ratio,
        "n_successes": ns,
        "n_failures": nf,
        "explore_share": explore_share,
        "n_choices": n_choices,
        "intrinsic_reward": cat["intrinsic"],
    }
    metrics["explore_time_share"] = cat["explore_steps"] / window
    for k, v in chunk_vals.items():
        metrics[k] = np.asarray(v).T  # (S, n_chunks)
    per_skill = {"successes": succ, "failures": fail, "choices": choices}
    return metrics, per_skill


def save_results(res: Results, folder: Path) -> None:
    """Write config.json and metrics.npz (last) of a run into `folder`, which must be this run's or hold no run
    (`files.ensure_identity`: its run.json is written first where it has none)."""
    folder = Path(folder)
    ident = run_identity(res.config, res.seeds)
    key = files.ensure_identity(folder, ident)
    files.write_json(folder / files.CONFIG_FILE, {
        "config": res.config.to_dict(), "seeds": res.seeds, "timings": res.timings,
        "final_skills": [[list(p) for p in sk] for sk in res.final_skills], "run": files.run_info(),
        files.RUN_KEY: key,
    })
    arrays = {f"metric/{k}": v for k, v in res.metrics.items()}
    arrays.update({f"per_skill/{k}": v for k, v in res.per_skill.items()})
    arrays["steps"] = res.steps
    arrays["chunk_steps"] = res.chunk_steps
    arrays[files.RUN_KEY] = np.asarray(key)
    for step, recs in res.graphs.items():
        for i, rec in enumerate(recs):
            for k, v in rec.items():
                arrays[f"graph/{step}/{i}/{k}"] = v
    files.write_npz(folder / files.METRICS_FILE, arrays)


def save_snapshot(path, agent, carry, tables, slots, graphs, partitions, step: int | None = None,
                  run: str | None = None) -> None:
    """The agent at one step (for the task phase): skill tables, option and top-level values, CMAC offsets, slot
    map, graphs and partitions — plain arrays with a leading seed axis where they have one (`files.Snapshot`)."""
    arrays: dict[str, np.ndarray] = {}
    host = jax.device_get({
        "option_w": carry.option_w, "option_offsets": carry.option_cmac.offsets,
        "top_w": carry.top_w, "top_offsets": carry.top_cmac.offsets,
    })
    arrays.update({k: np.asarray(v) for k, v in host.items()})
    arrays.update(skill_arrays(tables, graphs, partitions, slots))
    arrays["n_seeds"] = np.asarray(len(graphs))
    files.save_snapshot(path, arrays, step, run)


def skill_arrays(tables, graphs, partitions, slots) -> dict[str, np.ndarray]:
    """The snapshot entries of the skill discovery, shared by both domains: table/<field> (the skill tables, a
    leading seed axis), and per seed i ifige/i/<field> (the graph), labels/i (the partition, where there is one)
    and slots/i (k, 3) the (source, target, slot) map."""
    # table/scale only where the tables carry a graph scale (SkillTable.scale; absent means none)
    arrays = {f"table/{k}": np.asarray(v) for k, v in jax.device_get(tables.__dict__).items() if v is not None}
    for i, (g, p, sl) in enumerate(zip(graphs, partitions, slots, strict=True)):
        for k, v in g.to_arrays().items():
            arrays[f"ifige/{i}/{k}"] = v
        if p is not None:
            arrays[f"labels/{i}"] = np.asarray(p.labels)
        arrays[f"slots/{i}"] = np.asarray([[a, b, s] for (a, b), s in sl.items()], np.int32).reshape(-1, 3)
    return arrays


def load_results(folder: str | Path, identity: files.RunIdentity | None = None) -> Results:
    """Read a results folder written by `run_development` (plain JSON and npz). Its files must agree with each
    other and with the run they name (`files.verify_results`), and with `identity` where given (`run_identity`):
    else FileFormatError names the file and what differs."""
    folder = Path(folder)
    meta = files.read_json(folder / files.CONFIG_FILE)
    arrays = files.read_npz(folder / files.METRICS_FILE)
    try:
        config, seeds = DevelopmentConfig.from_dict(meta["config"]), [int(s) for s in meta["seeds"]]
    except (KeyError, TypeError, ValueError) as e:
        raise files.FileFormatError(f"{folder / files.CONFIG_FILE}: no development config and seeds ({e}); "
                                    f"{files.FIX_FOLDER}") from None
    files.verify_results(folder, meta, arrays, identity, run_identity(config, seeds))
    _check_metric_shapes(folder / files.METRICS_FILE, arrays, config, len(seeds))
    metrics = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("metric/")}
    per_skill = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("per_skill/")}
    graphs: dict[int, list[dict[str, np.ndarray]]] = {}
    for k, v in arrays.items():
        if k.startswith("graph/"):
            _, step, i, name = k.split("/")
            recs = graphs.setdefault(int(step), [])
            while len(recs) <= int(i):
                recs.append({})
            recs[int(i)][name] = v
    return Results(
        config=config, seeds=seeds, steps=arrays["steps"],
        chunk_steps=arrays["chunk_steps"], metrics=metrics, per_skill=per_skill, graphs=graphs,
        final_skills=[[tuple(p) for p in sk] for sk in meta["final_skills"]], timings=meta["timings"],
        folder=folder,
    )


def _check_metric_shapes(path: Path, arrays: dict[str, np.ndarray], config: DevelopmentConfig, n_seeds: int) -> None:
    """Refuse a metrics file whose arrays do not have the shapes of its run (another run's file, or a damaged one)."""
    n_win, n_chunks = config.total_steps // config.window, config.total_steps // config.chunk_steps
    for key, shape in (("steps", (n_win,)), ("chunk_steps", (n_chunks,))):
        if key not in arrays:
            raise files.FileFormatError(f"{path}: no {key!r} entry; {files.FIX_FOLDER}")
        files.check_shape(path, key, arrays[key], shape)
    for name in WINDOW_METRICS:
        if f"metric/{name}" in arrays:
            files.check_shape(path, f"metric/{name}", arrays[f"metric/{name}"], (n_seeds, n_win))
    for name in CHUNK_METRICS:
        if f"metric/{name}" in arrays:
            files.check_shape(path, f"metric/{name}", arrays[f"metric/{name}"], (n_seeds, n_chunks))
    for k, v in arrays.items():
        if k.startswith("per_skill/"):
            files.check_shape(path, k, v, (n_seeds, n_win, config.option_capacity))
