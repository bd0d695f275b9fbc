"""Checkpoints of a post-training job: enough to resume exactly (model, optimiser, scheduler, step,
version, RNG state). The buffer is not part of a checkpoint: a Redis buffer (a service job's default)
persists by itself; a memory buffer (the CLI's default) starts empty on resume.

Layout: `<out_dir>/checkpoints/step_<n>/` holding the learner's state (`learner.pt`, written and read
by this job only, loaded with `weights_only=True`), the policy weights as safetensors (`policy/`, HF
layout, what an engine or an evaluation loads) and `meta.json`; `<out_dir>/checkpoints/latest` names
the newest complete one. A checkpoint is written to a temporary directory and renamed into place,
so a crash mid-write never leaves a half checkpoint as `latest`.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch

from learner.model import save_policy


def checkpoint_dir(out_dir: str | Path) -> Path:
    return Path(out_dir) / "checkpoints"


def save_checkpoint(out_dir: str | Path, step: int, learner, tokenizer, extra: dict | None = None) -> Path:
    root = checkpoint_dir(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step}"
    tmp = root / f".tmp_step_{step}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    torch.save(learner.state(), tmp / "learner.pt")
    save_policy(learner.policy, tokenizer, tmp / "policy")
    (tmp / "meta.json").write_text(json.dumps({"step": step, "version": learner.version, **(extra or {})}))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    (root / "latest.tmp").write_text(final.name)
    os.replace(root / "latest.tmp", root / "latest")
    return final


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    pointer = checkpoint_dir(out_dir) / "latest"
    if not pointer.exists():
        return None
    path = checkpoint_dir(out_dir) / pointer.read_text().strip()
    return path if (path / "meta.json").exists() else None


def load_checkpoint(path: Path, learner) -> dict:
    """Restore the learner in place; returns the checkpoint's meta (step, version, ...)."""
    learner.load_state(torch.load(path / "learner.pt", weights_only=True))
    return json.loads((path / "meta.json").read_text())
