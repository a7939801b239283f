"""The developmental period on many cores or machines, and a cache of finished runs.

`develop` runs `agents.development.run_development` for a list of seeds, split into contiguous groups, each a call
of an executor (`runtime.executor`: local processes pinned one per core with single-threaded XLA, or Ray workers),
and merges the groups' results and snapshots; `develop_all` does that for several runs at once (a sweep). The
numbers are those of one process (each seed's run does not depend on the others in its batch; tested).
`run_or_load` keeps finished runs under a folder named by the config's hash and the seeds.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import shutil
import tempfile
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
from imrl_jax.runtime.executor import Executor, make_executor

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
    executor: Executor | str | None = None,
) -> Results:
    """The developmental period for every seed, as `run_development`, its seeds split into contiguous groups run
    by `executor` (an `executor.Executor`, or "local" / "ray"; default: with `processes` > 1 a local executor of
    that many processes, else this process). With `out` the merged results and snapshots are written to `out`,
    each finished group kept in out/parts/<seeds>/ until then (a group finished there is not run again). Not with
    `callback` (it runs in this process)."""
    seeds = [int(s) for s in seeds]
    if not isinstance(processes, int) or isinstance(processes, bool) or processes < 1:
        raise ValueError(f"processes must be a positive int, got {processes!r}")
    if executor is None and (processes == 1 or len(seeds) <= 1):
        return run_development(config, seeds, out=out, progress=progress, callback=callback,
                               checkpoint_every=checkpoint_every, label=label)
    if callback is not None:
        raise ValueError("callback runs in this process: use processes=1 and no executor with a callback")
    own = not isinstance(executor, Executor)
    ex = make_executor(executor or "local", workers=processes if executor in (None, "local") else None)
    try:
        return develop_all([(config, seeds, out)], ex, progress=progress, checkpoint_every=checkpoint_every,
                           label=label)[0]
    finally:
        if own:
            ex.close()


def seed_groups(n_seeds: int, workers: int, n_runs: int = 1) -> int:
    """Groups per run for `n_runs` runs of `n_seeds` seeds each on `workers` workers: enough calls to fill every
    worker, no more (a group's seeds run vmapped in one call, cheaper per seed than apart)."""
    return max(1, min(n_seeds, -(-workers // max(1, n_runs))))


def develop_all(
    jobs: Sequence[tuple[DevelopmentConfig, Sequence[int], str | Path | None]],
    executor: Executor,
    progress: bool = True,
    checkpoint_every: int | None = 25_000,
    label: str | None = None,
    on_done: Callable[[int, Results], None] | None = None,
) -> list[Results]:
    """Several development runs [(config, seeds, out)] at once: every run's seed groups are calls of `executor`
    (`seed_groups` per run), submitted together in order, so that the runs share the workers. Each run's groups are
    merged once all of them are back (`merge_results`) and written to its `out` (results and snapshots) by this
    process; `on_done(index, results)` then. A group finished in out/parts/ earlier is read, not run. Where the
    workers share this machine's files (`executor.shared_files`) a group runs in its parts folder, where its
    checkpoint survives an interruption; else in a temporary folder of its worker, and this process writes the
    group to parts/ once it is back."""
    t0 = time.perf_counter()
    plans = []
    for config, seeds, out in jobs:
        seeds = [int(s) for s in seeds]
        folder = Path(out) if out is not None else None
        if folder is not None:
            claim_folder(folder, config, seeds)  # before any work: a folder of another run is refused
        n_groups = seed_groups(len(seeds), executor.workers, len(jobs))
        groups = [[int(x) for x in g] for g in np.array_split(np.asarray(seeds), n_groups)]
        dirs = [folder / "parts" / f"s{g[0]}-{g[-1]}x{len(g)}" if folder is not None else None for g in groups]
        plans.append((config, seeds, folder, groups, dirs))
    futures: dict[Any, tuple[int, int]] = {}
    parts: list[list[Any]] = [[None] * len(p[3]) for p in plans]
    for j, (config, _, _, groups, dirs) in enumerate(plans):
        for i, (g, d) in enumerate(zip(groups, dirs, strict=True)):
            if d is not None and files.is_finished(d):
                parts[j][i] = (load_results(d, run_identity(config, g)), _snapshots_of(config, d))
                continue
            tag = f"{label or config.motivation} seeds {g[0]}-{g[-1]}"
            scratch = d if executor.shared_files else None
            f = executor.submit(_run_part, config, g, scratch, progress, checkpoint_every, tag, label=tag)
            futures[f] = (j, i)
    out: list[Results | None] = [None] * len(plans)

    def finish(j: int) -> None:
        config, seeds, folder, groups, dirs = plans[j]
        res = merge_results([r for r, _ in parts[j]])
        res.timings["total_s"] = time.perf_counter() - t0
        if folder is not None:
            for step in config.snapshot_steps:
                snaps = [s.get(step) for _, s in parts[j]]
                if all(s is not None for s in snaps):
                    files.save_snapshot(folder / f"snapshot_{step}.npz", merge_snapshots(snaps), step,
                                        files.identity_key(files.read_identity(folder)))
            res.folder = folder
            save_results(res, folder)
            shutil.rmtree(folder / "parts", ignore_errors=True)
            (folder / CHECKPOINT_FILE).unlink(missing_ok=True)  # of an earlier one-process try of this run, now done
        out[j] = res
        if on_done is not None:
            on_done(j, res)

    for j in range(len(plans)):
        if all(p is not None for p in parts[j]):
            finish(j)
    try:
        for f in cf.as_completed(list(futures)):
            j, i = futures[f]
            res, snaps = f.result()  # ExecutorError names the group
            d = plans[j][4][i]
            if d is not None and not executor.shared_files:  # kept here until the run is merged
                claim_folder(d, plans[j][0], plans[j][3][i])
                for step, snap in snaps.items():
                    files.save_snapshot(d / f"snapshot_{step}.npz", snap, step,
                                        files.identity_key(files.read_identity(d)))
                save_results(res, d)
            parts[j][i] = (res, snaps)
            if all(p is not None for p in parts[j]):
                finish(j)
    finally:
        for f in futures:
            f.cancel()
    return out


def _snapshots_of(config: DevelopmentConfig, folder: Path) -> dict[int, dict[str, np.ndarray]]:
    return {step: dict(files.load_snapshot(folder / f"snapshot_{step}.npz")) for step in config.snapshot_steps
            if (folder / f"snapshot_{step}.npz").exists()}


def _run_part(config: DevelopmentConfig, seeds: list[int], out: Path | None, progress: bool,
              checkpoint_every: int | None, label: str) -> tuple[Results, dict[int, dict[str, np.ndarray]]]:
    """One seed group (in its worker): its results and snapshots as arrays. Runs (or resumes, or reuses) it in
    `out`; without one, in a temporary folder of this worker, removed afterwards."""
    if out is not None and files.is_finished(out):
        return load_results(out, run_identity(config, seeds)), _snapshots_of(config, Path(out))
    if out is not None:
        res = run_development(config, seeds, out=out, progress=progress, checkpoint_every=checkpoint_every,
                              label=label)
        return res, _snapshots_of(config, Path(out))
    with tempfile.TemporaryDirectory(prefix="imrl-jax-part-") as tmp:
        res = run_development(config, seeds, out=Path(tmp) / "run", progress=progress,
                              checkpoint_every=checkpoint_every, label=label)
        res.folder = None
        return res, _snapshots_of(config, Path(tmp) / "run")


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
                progress: bool = True, processes: int = 1, executor: Executor | str | None = None) -> Results:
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
    return develop(config, seeds, out=folder, progress=progress, processes=processes, executor=executor)
