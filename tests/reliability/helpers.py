"""Helpers shared by the reliability tests and their report (no fixtures here: see conftest.py)."""
from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
OUT_ENV = "QSGRPO_RELIABILITY_OUT"  # where the `figures` fixture writes, when set


def policy_weights(out_dir: str | Path, step: int) -> dict:
    """The policy tensors a job's checkpoint of `step` holds (qsgrpo.checkpoint's layout)."""
    from safetensors.torch import load_file

    from qsgrpo.checkpoint import checkpoint_dir

    return load_file(checkpoint_dir(out_dir) / f"step_{step}" / "policy" / "model.safetensors")


def repo_env(**extra: str) -> dict[str, str]:
    """The current environment for a child process that imports this repository."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", **extra}
