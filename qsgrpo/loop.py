"""The QS-GRPO controller (the paper's Algorithm 1), in one process.

Each iteration: pi_old = the learner's current version (the engines hold exactly it) -> a
mini-batch of hard samples -> the rollout side builds one group per sample (no-cache branch:
MCTS; cache branch: direct rollouts against the buffer; or plain GRPO groups) -> the learner
recomputes reference log-probs and updates (the old log-probs come from the update's first
forward pass, under pi_old: learner.learner) -> the new weights go to every engine before the
next iteration. The loop only calls named methods of a `Rollouts` backend and the learner;
`services/ray_backend.py` provides the same methods over Ray actors, so this code is the same
on one CPU and on a Ray cluster of GPU nodes.

The mini-batch of iteration i depends only on (seed, i), so a resumed job sees the same batches.
"""
from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Callable, Collection, Protocol, Sequence

from actor.groups import Group
from buffer.base import HighQualityBuffer
from driving.schema import Sample
from qsgrpo import jsondata
from qsgrpo.checkpoint import latest_checkpoint, load_buffer_entries, load_checkpoint, save_checkpoint, write_atomic
from qsgrpo.config import ConfigRefused, JobConfig
from qsgrpo.metrics import group_metrics

log = logging.getLogger(__name__)


class Rollouts(Protocol):
    """The rollout side as the controller sees it (one local worker or a pool of Ray actors)."""

    def rollout(self, samples: Sequence[Sample], version: int) -> tuple[list[Group], dict]: ...
    def push_weights(self, state_dict: dict, version: int) -> None: ...
    def buffer_size(self) -> int: ...
    def generated_tokens(self) -> int: ...


def minibatch(samples: Sequence[Sample], iteration: int, size: int, seed: int) -> list[Sample]:
    """Iteration i's samples: epoch-wise permutations seeded by (seed, epoch), sliced by i."""
    import numpy as np

    n = len(samples)
    per_epoch = max(1, n // min(size, n))
    epoch, slot = divmod(iteration, per_epoch)
    order = np.random.default_rng([seed, epoch]).permutation(n)
    take = order[slot * min(size, n): (slot + 1) * min(size, n)]
    return [samples[i] for i in take]


def train(job: JobConfig, rollouts: Rollouts, learner, hard: Sequence[Sample], tokenizer, *,
          start: int = 0, on_iteration: Callable[[int, dict], None] | None = None,
          should_stop: Callable[[], bool] | None = None, snapshot_buffer: HighQualityBuffer | None = None,
          processor=None, eos_ids: Collection[int] | None = None) -> dict:
    """Iterations `start` .. job.iterations-1; returns {"state", "step"}. `snapshot_buffer`: a buffer
    whose entries every checkpoint holds (an in-process one: a Redis buffer persists by itself).
    `processor`: a VLM policy's, which its checkpoints hold instead of the bare tokenizer (so that
    a checkpoint loads as the policy it is). `eos_ids`: the ids a generation ends on (for
    `clip_ratio`; `actor.vllm_engine.eos_token_ids`), by default the tokenizer's EOS."""
    if eos_ids is None:
        eos_ids = {i for i in [getattr(tokenizer, "eos_token_id", None)] if i is not None}
    out = Path(job.out_dir)
    metrics_path = out / "metrics.jsonl"
    hq = job.hq_threshold
    step = start
    for iteration in range(start, job.iterations):
        if should_stop is not None and should_stop():
            return {"state": "cancelled", "step": step}
        t0 = time.perf_counter()
        tokens0 = rollouts.generated_tokens()
        batch = minibatch(hard, iteration, job.data.samples_per_iteration, job.seed)
        groups, rollout_stats = rollouts.rollout(batch, learner.version)            # pi_old = current version
        t1 = time.perf_counter()
        train_groups = [to_train_group(g) for g in groups if g.members]
        ref = learner.ref_logprobs(train_groups)                                   # teacher-forced, frozen reference
        t_logp = time.perf_counter()
        update = learner.update(train_groups, None, ref)  # clipped, KL-regularised; pi_old log-probs from its 1st pass
        t2 = time.perf_counter()
        rollouts.push_weights(learner.export_weights(), learner.version)           # before the next iteration
        t3 = time.perf_counter()
        step = iteration + 1
        update = {("optimizer_step" if k == "step" else k): v for k, v in update.items()
                  if k not in ("version", "groups", "responses")}
        metrics = {**group_metrics(groups, hq, job.search.max_tokens, eos_ids),
                   **rollout_stats, **update, "step": step,
                   "version": learner.version, "buffer_size": rollouts.buffer_size(),
                   "tokens_generated": rollouts.generated_tokens() - tokens0,
                   "time_rollout": t1 - t0, "time_logprobs": t_logp - t1, "time_update": t2 - t_logp, "time_weight_push": t3 - t2,
                   "time_iteration": t3 - t0}
        with metrics_path.open("a") as f:  # on disk before the checkpoint that may follow (found by review: a
            f.write(jsondata.dumps(metrics) + "\n")  # power loss could keep step s and lose rows <= s)
            f.flush()
            os.fsync(f.fileno())
        if on_iteration is not None:
            on_iteration(step, metrics)
        if step % job.checkpoint_every == 0 or step == job.iterations:
            entries = None if snapshot_buffer is None else [e for _, e in snapshot_buffer.items()]
            save_checkpoint(out, step, learner, processor if processor is not None else tokenizer, {"job": job.name},
                            buffer_entries=entries)
        log.info("iteration %d: reward %.3f (best %.3f), loss %.4f, kl %.5f, %.1fs", step,
                 metrics["reward_mean"], metrics["reward_best_mean"], metrics.get("loss", float("nan")),
                 metrics.get("kl_mean", float("nan")), metrics["time_iteration"])
    return {"state": "succeeded", "step": step}


def to_train_group(group: Group):
    """The learner's view of a group: prompt, frames, response token ids, rewards, the pi_old
    version. Every member must carry the same version, so that the learner's stale-version check
    (SPEC 6) covers all of them (a cached tau* is re-scored under pi_old and carries it too)."""
    from learner.learner import StaleGroupError, TrainGroup

    versions = {m.version for m in group.members}
    if len(versions) != 1:
        raise StaleGroupError(f"group of sample {group.sample_id} mixes pi_old versions {sorted(versions)}")
    if not all(m.token_ids for m in group.members):  # the engine had no room after the prompt (vllm_engine)
        raise ConfigRefused(f"engine.max_model_len: the prompt of sample {group.sample_id} ({len(group.prompt_ids)} "
                            "tokens) leaves no room for a response; raise it (a resume may) or drop the sample")
    return TrainGroup(prompt_ids=list(group.prompt_ids), responses=[list(m.token_ids) for m in group.members],
                      rewards=[m.reward for m in group.members], version=versions.pop(),
                      images=tuple(group.images))


def resume_step(job: JobConfig, learner, snapshot_buffer: HighQualityBuffer | None = None) -> int:
    """Restore the newest checkpoint of `job.out_dir` into the learner, and into `snapshot_buffer`
    (cleared first) the buffer entries it holds; the step to continue from."""
    path = latest_checkpoint(job.out_dir)
    if path is None:  # nothing to continue from: the run starts over, and so does its series
        drop_metrics_after(job.out_dir, 0)
        return 0
    meta = load_checkpoint(path, learner)
    if snapshot_buffer is not None:
        entries = load_buffer_entries(path)
        snapshot_buffer.clear()
        if entries is None:
            log.warning("checkpoint %s holds no buffer entries (written without a snapshot): the buffer starts "
                        "empty, and the resumed job searches samples the interrupted one had cached", path)
        else:
            snapshot_buffer.offer_many(entries)
    drop_metrics_after(job.out_dir, int(meta["step"]))  # those iterations will be run again
    return int(meta["step"])


def drop_metrics_after(out_dir: str | Path, step: int) -> None:
    """Keep the rows of `out_dir/metrics.jsonl` up to `step`. A row cut short (the process died while
    appending it) is dropped too: only the last row can be, and it is always after the checkpoint."""
    metrics_path = Path(out_dir) / "metrics.jsonl"
    if not metrics_path.exists():
        return
    kept = []
    for row in metrics_path.read_text().splitlines():
        try:
            if json.loads(row)["step"] <= step:
                kept.append(row)
        except (ValueError, KeyError, TypeError):
            log.warning("dropping a metrics row that does not parse: %.80r", row)
    write_atomic(metrics_path, "".join(r + "\n" for r in kept))  # a crash here keeps every row
