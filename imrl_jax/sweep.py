"""Sweeps: a grid of configs × seeds from one config file, one results folder per config.

A sweep file (TOML or JSON) names the experiment, the seeds, a base config and a grid; dotted keys reach nested
configs:

    experiment = "development"
    seeds = [0, 1, 2, 3]
    [base]
    total_steps = 60000
    snapshot_steps = [10000, 30000, 50000]   # each within total_steps
    [grid]
    motivation = ["novelty", "prediction_error"]   # any name of motivation.base.REGISTRY: "competence_progress"
    "ogahc.psi" = [-0.075, -0.05]

Every config runs its seeds vmapped (with an executor, its seed groups and every other config's side by side on the
executor's workers: `run_sweep(..., executor="ray")`) and writes `<out>/<experiment>/<config-hash>-s<first>-<last>x<n>/`
(named by config and seeds; its run.json holds both). A config whose folder already holds its metrics file is
skipped, so a sweep that was interrupted and started again loses nothing that had finished (files are written
atomically: a killed run never leaves a file that looks finished); the same sweep with other seeds writes other
folders. Every folder is checked before the first config runs: one that holds another run is refused.

Progress goes to the module logger (`logging.getLogger("imrl_jax.sweep")`) at INFO level; a script shows it with
e.g. `logging.basicConfig(level=logging.INFO, format="%(message)s")`.
"""

from __future__ import annotations

import copy
import itertools
import json
import logging
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from imrl_jax import files
from imrl_jax.config import config_hash

log = logging.getLogger(__name__)

SWEEP_KEYS = {"experiment", "seeds", "base", "grid"}


def _set_dotted(d: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    for p in parts[:-1]:
        d = d.setdefault(p, {})
        if not isinstance(d, dict):
            raise ValueError(f"sweep key {key!r}: {p!r} is not a nested config")
    d[parts[-1]] = value


def read_sweep(path: str | Path) -> dict[str, Any]:
    """Parse and check a sweep file (.toml or .json)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"sweep file {path} does not exist")
    text = path.read_bytes()
    try:
        spec = tomllib.loads(text.decode()) if path.suffix == ".toml" else json.loads(text)
    except UnicodeDecodeError as e:
        raise ValueError(f"sweep file {path} is not UTF-8 text: {e}") from None
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:  # their messages give the line and column
        kind = "TOML" if path.suffix == ".toml" else "JSON"
        raise ValueError(f"sweep file {path} is not valid {kind}: {e}") from None
    if not isinstance(spec, dict):
        raise ValueError(f"sweep file {path} must hold a table of keys, got {type(spec).__name__}")
    unknown = sorted(set(spec) - SWEEP_KEYS)
    if unknown:
        raise ValueError(f"unknown sweep key(s) {unknown}; valid keys: {sorted(SWEEP_KEYS)}")
    if "experiment" not in spec:
        raise ValueError("a sweep file must name its 'experiment'")
    seeds = spec.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
        raise ValueError(f"'seeds' must be a non-empty list of integers, got {seeds!r}")
    grid = spec.get("grid", {})
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ValueError(f"grid entry {k!r} must be a non-empty list of values, got {v!r}")
    return {"experiment": spec["experiment"], "seeds": seeds, "base": spec.get("base", {}), "grid": grid}


def expand(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The grid's configs as nested dicts (base updated by each combination), in a stable order."""
    keys = sorted(spec["grid"])
    out = []
    for values in itertools.product(*(spec["grid"][k] for k in keys)):
        d = copy.deepcopy(spec["base"])
        for k, v in zip(keys, values, strict=True):
            _set_dotted(d, k, v)
        out.append(d)
    return out


def default_experiments(processes: int = 1) -> dict[str, tuple[Callable[[dict], Any], Callable[..., Any]]]:
    """The experiments a sweep file can name: name -> (make_config(dict), run(config, seeds, out=folder)).

    processes: each config's seeds split over this many processes (`runtime.development.develop(processes=)`)."""
    from imrl_jax.agents.development import DevelopmentConfig
    from imrl_jax.runtime.development import develop

    return {
        "development": (DevelopmentConfig.from_dict,
                        lambda cfg, seeds, out: develop(cfg, seeds, out=out, progress=False, processes=processes)),
    }


def sweep_folder_name(config: Any, seeds: list[int]) -> str:
    """A config's folder name in a sweep: its hash and its seeds (first, last, count), as
    `runtime.development.run_or_load` names its cache; the folder's run.json tells seed lists of one name apart."""
    return f"{config_hash(config)}-s{seeds[0]}-{seeds[-1]}x{len(seeds)}"


def run_sweep(
    spec: dict[str, Any],
    out: str | Path,
    experiments: dict[str, tuple[Callable[[dict], Any], Callable[..., Any]]] | None = None,
    progress: bool = True,
    executor: Any = None,
) -> list[Path]:
    """Run every config of `spec` not finished yet; returns the config folders in grid order.

    experiments maps a name to (make_config(dict) -> config, run(config, seeds, out=folder));
    default: `default_experiments()`. progress: log each config's start and end (INFO, the module logger).
    executor: a `runtime.executor.Executor` or its name ("local", "ray"): the development configs' seed groups
    all go to it at once (`runtime.development.develop_all`), so the configs run side by side on its workers;
    results are the same as one after another. Without it each config runs in turn (`default_experiments`).
    """
    experiments_given = experiments is not None
    experiments = experiments if experiments is not None else default_experiments()
    name = spec["experiment"]
    if name not in experiments:
        raise ValueError(f"unknown experiment {name!r}; known: {sorted(experiments)}")
    make_config, run = experiments[name]
    configs = [make_config(d) for d in expand(spec)]  # validate every config before running any
    seeds = [int(s) for s in spec["seeds"]]
    files.check_writable(out)
    # Every folder is checked before any config runs: one of another run (config or seeds) is refused.
    folders = [Path(out) / name / sweep_folder_name(cfg, seeds) for cfg in configs]
    finished = [files.check_identity(f, files.RunIdentity(name, cfg, seeds)) and files.is_finished(f)
                for cfg, f in zip(configs, folders, strict=True)]
    for i, folder in enumerate(folders):
        if finished[i] and progress:
            log.info("[sweep] %d/%d %s: finished earlier, skipped", i + 1, len(configs), folder.name)
    todo = [i for i in range(len(configs)) if not finished[i]]
    if executor is not None and name == "development" and not experiments_given:
        from imrl_jax.runtime.development import develop_all
        from imrl_jax.runtime.executor import Executor, make_executor

        for i in todo:
            files.claim(folders[i], files.RunIdentity(name, configs[i], seeds))
        ex = make_executor(executor)
        t0 = time.perf_counter()

        def done(j: int, _res) -> None:
            if progress:
                i = todo[j]
                log.info("[sweep] %d/%d %s: done at %.1f s", i + 1, len(configs), folders[i].name,
                         time.perf_counter() - t0)

        if progress and todo:
            log.info("[sweep] %d configs x %d seeds on %d %s workers", len(todo), len(seeds), ex.workers, ex.name)
        try:
            develop_all([(configs[i], seeds, folders[i]) for i in todo], ex, progress=False, on_done=done)
        finally:
            if not isinstance(executor, Executor):
                ex.close()
        return folders
    for i in todo:
        cfg, folder = configs[i], folders[i]
        if progress:
            log.info("[sweep] %d/%d %s: running %d seeds", i + 1, len(configs), folder.name, len(seeds))
        files.claim(folder, files.RunIdentity(name, cfg, seeds))
        t0 = time.perf_counter()
        run(cfg, seeds, out=folder)
        if progress:
            log.info("[sweep] %d/%d %s: done in %.1f s", i + 1, len(configs), folder.name, time.perf_counter() - t0)
    return folders
