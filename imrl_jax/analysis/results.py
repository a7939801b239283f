"""Results folders: plain data (JSON, npz without pickles), written atomically so a killed run never leaves a
half-written file that looks finished."""

from __future__ import annotations

import json
import os
import pickle
import platform
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np

METRICS_FILE = "metrics.npz"
CONFIG_FILE = "config.json"


def _atomic_write(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | os.PathLike, obj: Any) -> None:
    blob = json.dumps(obj, indent=2, sort_keys=True, default=str).encode()
    _atomic_write(Path(path), lambda fh: fh.write(blob))


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in arrays.items():
        if v.dtype == object:
            raise TypeError(f"array {k!r} has dtype object; results hold plain numeric data only")
    _atomic_write(Path(path), lambda fh: np.savez_compressed(fh, **arrays))


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def read_json(path: str | os.PathLike) -> Any:
    return json.loads(Path(path).read_text())


def write_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """Pickle a run's state atomically (a half-written checkpoint never replaces a good one). Checkpoints are
    this code's own files, read back only by it; results stay plain data."""
    _atomic_write(Path(path), lambda fh: pickle.dump(state, fh, protocol=pickle.HIGHEST_PROTOCOL))


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    with open(path, "rb") as fh:
        return pickle.load(fh)


def git_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_info() -> dict[str, str]:
    """What produced a result: library versions, git revision, machine."""
    import jax

    return {
        "jax": jax.__version__,
        "git": git_revision(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "backend": jax.default_backend(),
    }


def is_finished(folder: str | os.PathLike) -> bool:
    """A run folder counts as finished once its metrics file exists (it is written last, atomically)."""
    return (Path(folder) / METRICS_FILE).exists()


def mean_sem(x: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error of the mean over `axis`, ignoring NaN (SEM = std with ddof=1 / sqrt(n), n the
    finite entries; 0 where n = 1, NaN where n = 0)."""
    x = np.asarray(x, dtype=np.float64)
    n = np.sum(np.isfinite(x), axis=axis)
    with warnings.catch_warnings():  # all-NaN slices give NaN on purpose
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(x, axis=axis)
        sem = np.nanstd(x, axis=axis, ddof=1) / np.sqrt(np.maximum(n, 1))
    return mean, np.where(n == 1, 0.0, sem)
