"""The developmental period on a multi-core CPU, and a cache of finished runs.

`develop` runs `agents.development.run_development` for a list of seeds, split into contiguous groups, one process
per group, each pinned to a core of its own with single-threaded XLA (`cores.map_on_cores`), and merges the
groups' results and snapshots: the same numbers as one process (each seed's run does not depend on the others in
its batch; tested). `run_or_load` keeps finished runs under a folder named by the config's hash and the seeds.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from imrl_jax import files
from imrl_jax.agents.development import (
    CHECKPOINT_FILE,
    DevelopmentConfig,
    Results,
    claim_folder,
    load_results,
    run_development,
    run_identity,
    save_results,
)
from imrl_jax.config import config_hash
from imrl_jax.runtime.cores import map_on_cores

log = logging.getLogger(__name__)


def develop(
    config: DevelopmentConfig,
    seeds: Sequence[int] = (0,),
    out: str | Path | None = None,
    progress: bool = True,
    checkpoint_every: int | None = 25_000,
    processes: int = 1,
    callback: Callable[[dict[str, Any]], None] | None = None,
    label: str | None = None,
) -> Results:
    """The developmental period for every seed, as `run_development`, split over `processes` processes
    (`cores.processes_for(n_seeds)` gives one per core; 1 runs in this process). With `out`, each group runs in
    out/parts/<seeds>/ (its own checkpoint) and the merged results and snapshots are written to `out`; a group
    already finished there is reused. Not with `callback` (it runs in this process)."""
    seeds = [int(s) for s in seeds]
    if not isinstance(processes, int) or isinstance(processes, bool) or processes < 1:
        raise ValueError(f"processes must be a positive int, got {processes!r}")
    if processes == 1 or len(seeds) <= 1:
        return run_development(config, seeds, out=out, progress=progress, callback=callback,
                               checkpoint_every=checkpoint_every, label=label)
    if callback is not None:
        raise ValueError("callback runs in this process: use processes=1 with a callback")
    processes = min(processes, len(seeds))
    t0 = time.perf_counter()
    groups = [[int(x) for x in g] for g in np.array_split(np.asarray(seeds), processes)]
    folder = Path(out) if out is not None else None
    if folder is not None:
        claim_folder(folder, config, seeds)  # before any work: a folder of another run is refused
    part_dirs = [folder / "parts" / f"s{g[0]}-{g[-1]}x{len(g)}" if folder is not None else None for g in groups]
    calls = [((config, g, d, progress, checkpoint_every, f"{config.motivation} seeds {g[0]}-{g[-1]}"), {})
             for g, d in zip(groups, part_dirs, strict=True)]
    parts = map_on_cores(_run_part, calls)
    res = merge_results(parts)
    res.timings["total_s"] = time.perf_counter() - t0
    if folder is not None:
        for step in config.snapshot_steps:
            name = f"snapshot_{step}.npz"
            if all((d / name).exists() for d in part_dirs):
                merged = merge_snapshots([files.load_snapshot(d / name) for d in part_dirs])
                files.save_snapshot(folder / name, merged, step, files.identity_key(files.read_identity(folder)))
        res.folder = folder
        save_results(res, folder)
        shutil.rmtree(folder / "parts", ignore_errors=True)
        (folder / CHECKPOINT_FILE).unlink(missing_ok=True)  # of an earlier one-process try of this run, now done
    return res


def _run_part(config: DevelopmentConfig, seeds: list[int], out: Path | None, progress: bool,
              checkpoint_every: int | None, label: str) -> Results:
    """One group of `develop` (in its worker): reuse a finished part, else run (or resume) it."""
    if out is not None and files.is_finished(out):
        return load_results(out, run_identity(config, seeds))  # refused where it is another run's
    return run_development(config, seeds, out=out, progress=progress, checkpoint_every=checkpoint_every,
                           label=label)


def merge_results(parts: Sequence[Results]) -> Results:
    """Results of runs of one config on disjoint seed groups, as one run over all their seeds (in order).

    Timings: each phase's longest part (the parts run side by side), with every part's own under "parts"."""
    first = parts[0]
    for p in parts[1:]:
        if p.config.to_dict() != first.config.to_dict():
            raise ValueError("merge_results: the parts were run with different configs")
    graphs: dict[int, list[dict[str, np.ndarray]]] = {}
    for p in parts:
        for step, recs in p.graphs.items():
            graphs.setdefault(step, []).extend(recs)
    phases = ("compile_s", "chunks_s", "ifige_s", "ogahc_s", "total_s")
    timings: dict[str, Any] = {k: max(float(p.timings.get(k, 0.0)) for p in parts) for k in phases}
    timings["parts"] = [{**{k: v for k, v in p.timings.items() if k != "parts"}, "n_seeds": len(p.seeds)}
                        for p in parts]
    return Results(
        config=first.config, seeds=[s for p in parts for s in p.seeds], steps=first.steps,
        chunk_steps=first.chunk_steps,
        metrics={k: np.concatenate([p.metrics[k] for p in parts]) for k in first.metrics},
        per_skill={k: np.concatenate([p.per_skill[k] for p in parts]) for k in first.per_skill},
        graphs=graphs, final_skills=[sk for p in parts for sk in p.final_skills], timings=timings,
    )


_PER_SEED_KEYS = ("ifige/", "labels/", "slots/")  # "<prefix><seed index>[/<name>]"; the rest has a seed axis


def merge_snapshots(parts: Sequence[files.Snapshot]) -> dict[str, np.ndarray]:
    """Snapshots (dicts of arrays, as `files.load_snapshot` returns) of disjoint seed groups as one snapshot."""
    merged: dict[str, np.ndarray] = {}
    offset = 0
    for part in parts:
        n = int(part["n_seeds"])
        for k, v in part.items():
            prefix = next((p for p in _PER_SEED_KEYS if k.startswith(p)), None)
            if prefix is not None:
                i, _, rest = k[len(prefix):].partition("/")
                merged[f"{prefix}{int(i) + offset}" + (f"/{rest}" if rest else "")] = v
        offset += n
    for k in parts[0]:
        if k != "n_seeds" and not k.startswith(_PER_SEED_KEYS):
            merged[k] = np.concatenate([p[k] for p in parts])
    merged["n_seeds"] = np.asarray(offset)
    return merged


def run_or_load(config: DevelopmentConfig, seeds: Sequence[int], root: str | Path = "results/development",
                progress: bool = True, processes: int = 1) -> Results:
    """Results of (config, seeds) from `root/<config-hash>-s<seeds>/` if finished there, else run and save them.
    A finished folder there is read only where its identity, config.json and metrics.npz are this run's
    (`load_results`); a folder of another run raises FileFormatError naming it, before any work."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must not be empty")
    tag = f"{config_hash(config)}-s{seeds[0]}-{seeds[-1]}x{len(seeds)}"
    folder = Path(root) / tag
    ident = run_identity(config, seeds)
    if files.is_finished(folder):
        res = load_results(folder, ident)
        for step in config.snapshot_steps:  # a snapshot there of another run is refused too
            if (folder / f"snapshot_{step}.npz").exists():
                files.check_snapshot_of(folder, folder / f"snapshot_{step}.npz")
        if progress:
            log.info("[development %s] loaded finished run from %s", config.motivation, folder)
        return res
    claim_folder(folder, config, seeds)
    return develop(config, seeds, out=folder, progress=progress, processes=processes)
