"""Checkpoints of a post-training job: enough to resume exactly (model, optimiser, scheduler, step,
version, RNG state) and, for an in-process buffer (the CLI's default `memory` backend), the buffer's
entries (`buffer.jsonl`), which `qsgrpo.loop.resume_step` puts back. A Redis buffer (a service job's
default) persists by itself and is not part of a checkpoint.

Layout: `<out_dir>/checkpoints/step_<n>/` holding the learner's state (`learner.pt`, written and read
by this job only, loaded with `weights_only=True`), the policy weights as safetensors (`policy/`, HF
layout, what an engine or an evaluation loads), `meta.json` and, where given, `buffer.jsonl` (one
`BufferEntry` JSON a line); `<out_dir>/checkpoints/latest` names the newest complete one. A
checkpoint is written to a temporary directory, flushed to disk (every file and directory), renamed
into place and the rename flushed, and only then named by `latest`: a crash mid-write, of the
process or of the machine, never leaves a half checkpoint as `latest` (found by review: only
`latest` itself was flushed, so after a power cut it could name a checkpoint whose files the disk
had not yet received, and the job could not resume).

The policy is saved from a CPU copy (`cpu_policy`): a learner's parameters are views of one flat
buffer, which `save_pretrained` clones one by one on their device, the GPU an engine may share
(found by review).
"""
from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path
from typing import Sequence

import torch

from buffer.base import BufferEntry
from learner.model import save_policy

BUFFER_FILE = "buffer.jsonl"


def write_atomic(path: str | Path, text: str) -> None:
    """Replace `path` with `text` so that a crash or a full disk leaves the old file or the new one,
    never a cut one: written beside it, flushed to disk, renamed over it, the rename flushed."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def fsync_dir(directory: Path) -> None:
    """Flush `directory`'s entries (a rename or a new file in it) to disk. A filesystem that cannot
    flush a directory (EINVAL or ENOTSUP: some network and FUSE filesystems) leaves that to itself,
    as git and SQLite do: raising there would fail a write whose rename has already landed."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
            raise
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """Flush every file under `root`, then every directory, deepest first, to disk."""
    for directory, _, files in os.walk(root, topdown=False):
        for name in files:
            fd = os.open(Path(directory) / name, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(directory))


def checkpoint_dir(out_dir: str | Path) -> Path:
    return Path(out_dir) / "checkpoints"


def save_checkpoint(out_dir: str | Path, step: int, learner, tokenizer, extra: dict | None = None,
                    buffer_entries: Sequence[BufferEntry] | None = None) -> Path:
    root = checkpoint_dir(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step}"
    tmp = root / f".tmp_step_{step}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    torch.save(learner.state(), tmp / "learner.pt")
    save_policy(_policy_to_save(learner), tokenizer, tmp / "policy")
    (tmp / "meta.json").write_text(json.dumps({"step": step, "version": learner.version, **(extra or {})}))
    if buffer_entries is not None:
        (tmp / BUFFER_FILE).write_text("".join(e.to_json() + "\n" for e in buffer_entries))
    fsync_tree(tmp)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    fsync_dir(root)
    write_atomic(root / "latest", final.name)
    return final


def _policy_to_save(learner) -> torch.nn.Module:
    """The learner's policy as a CPU module of its own (module docstring); a learner without
    `cpu_policy` (the Ray learner, whose `policy` is such a copy already) gives its `policy`."""
    copy_on_cpu = getattr(learner, "cpu_policy", None)
    model = copy_on_cpu() if callable(copy_on_cpu) else None
    return model if model is not None else learner.policy


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The checkpoint `latest` names; None where there is none yet. ConfigRefused where `latest`
    names one that is not whole (a save writes the step directory before the pointer, so only a
    hand that removed or pruned it leaves that): a resume then started over from step 0, deleting
    the run's metrics, with older complete checkpoints beside it (found by review)."""
    from qsgrpo.config import ConfigRefused

    pointer = checkpoint_dir(out_dir) / "latest"
    if not pointer.exists():
        return None
    path = checkpoint_dir(out_dir) / pointer.read_text().strip()
    if (path / "meta.json").exists():
        return path
    whole = sorted((d for d in checkpoint_dir(out_dir).glob("step_*") if (d / "meta.json").exists()),
                   key=lambda d: int(d.name[5:]) if d.name[5:].isdigit() else -1)
    fix = f"point it at {whole[-1].name}, the newest whole one, or " if whole else ""
    raise ConfigRefused(f"cannot resume: {pointer} names {path.name}, which holds no meta.json (removed?): {fix}"
                        "start the run over without resume")


def load_checkpoint(path: Path, learner) -> dict:
    """Restore the learner in place; returns the checkpoint's meta (step, version, ...)."""
    learner.load_state(torch.load(path / "learner.pt", weights_only=True))
    return json.loads((path / "meta.json").read_text())


def load_buffer_entries(path: Path) -> list[BufferEntry] | None:
    """The buffer entries a checkpoint holds; None where it holds none (a Redis-backed job's)."""
    file = path / BUFFER_FILE
    if not file.exists():
        return None
    return [BufferEntry.from_json(line) for line in file.read_text().splitlines() if line]
