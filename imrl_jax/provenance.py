"""What produced a result (`run_info`: library versions, git revision, machine), recorded in results files;
`imrl_jax.files` re-exports both functions."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import jax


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
    return {
        "jax": jax.__version__,
        "git": git_revision(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "backend": jax.default_backend(),
    }
