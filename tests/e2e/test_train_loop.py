"""End-to-end runs of the one-process training loop on the tiny toy policy and real vLLM (issue 4)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import redis
import torch

from learner.model import load_policy
from qsgrpo.checkpoint import latest_checkpoint
from qsgrpo.config import load_config
from qsgrpo.run import run_training

pytestmark = pytest.mark.timeout(900)


def _job(tmp: Path, cache: Path, **overrides):
    base = {"policy.preset": "tiny", "policy.cache_dir": str(cache), "out_dir": str(tmp / "run"),
            "iterations": 2, "checkpoint_every": 1, "evaluate": False, "data.samples_per_iteration": 3,
            "data.selection_samples": 16, "data.max_hard_samples": 6, "search.k": 2, "search.b": 4,
            "search.max_tokens": 256,
            "group.g": 4, "group.topup_rounds": 1, "optim.lr": 1e-3, "engine.kv_cache_gib": 0.25,
            # the tiny policy never reaches the SPEC's delta_hq (2.05); a lower bar exercises the cache branch
            "buffer.hq_threshold": 0.6}
    base.update(overrides)
    return load_config(overrides=base)


def _rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in load_policy(path).state_dict().items()}


@dataclass
class Trace:
    """What the qs_grpo fixture job did, observed from outside the code under test, per iteration:
    the mini-batch's sample ids, the ids handed to the MCTS with the reward of each one's best
    searched response (tau*_mcts; None if the search returned nothing), and the buffer's Redis hash
    (sample id -> stored JSON) read with a separate client once the iteration has ended."""

    batches: list[list[str]] = field(default_factory=list)
    searched: list[dict[str, float | None]] = field(default_factory=list)
    buffers: list[dict[str, str]] = field(default_factory=list)


@pytest.fixture(scope="module")
def qs_run(tmp_path_factory, toy_cache, redis_server):
    import actor.groups
    import qsgrpo.loop
    from buffer.redis_buffer import KEY_PREFIX

    tmp = tmp_path_factory.mktemp("qs")
    # 4 hard samples, 3 a batch: every iteration is a new epoch's permutation, so iteration 2's batch
    # shares samples with iteration 1's and both branches run (with 6, the two batches are disjoint)
    job = _job(tmp, toy_cache, **{"buffer.backend": "redis", "buffer.url": redis_server, "buffer.namespace": "e2e-qs",
                                  "data.max_hard_samples": 4})
    trace = Trace()
    minibatch, search_many = qsgrpo.loop.minibatch, actor.groups.search_many
    client = redis.Redis.from_url(redis_server, decode_responses=True)

    def recording_minibatch(*args, **kwargs):
        batch = minibatch(*args, **kwargs)
        trace.batches.append([s.sample_id for s in batch])
        trace.searched.append({})
        return batch

    def recording_search_many(engine, tasks, config):
        results = search_many(engine, tasks, config)
        for task, result in zip(tasks, results, strict=True):
            trace.searched[-1][task.sample_id] = None if result.best is None else result.best.reward
        return results

    def on_iteration(step: int, metrics: dict) -> None:
        trace.buffers.append(client.hgetall(f"{KEY_PREFIX}:e2e-qs"))

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(qsgrpo.loop, "minibatch", recording_minibatch)
        mp.setattr(actor.groups, "search_many", recording_search_many)
        summary = run_training(job, on_iteration=on_iteration)
    client.close()
    return job, summary, Path(job.out_dir), trace


def test_qs_grpo_run_updates_weights_and_writes_metrics(qs_run, toy_cache):
    job, summary, run, _ = qs_run
    assert summary["state"] == "succeeded" and summary["step"] == 2
    rows = _rows(run)
    assert [r["step"] for r in rows] == [1, 2]
    assert [r["version"] for r in rows] == [1, 2]  # one policy version per iteration
    for r in rows:
        assert r["groups"] == 3 and r["responses"] >= 3 * 2
        assert r["tokens_generated"] > 0 and r["steps_taken"] == 1
        assert 0.0 <= r["frac_hq"] <= 1.0
    # the first iteration searches every sample (the buffer starts empty) ...
    assert rows[0]["searches"] == 3 and rows[0]["buffer_hits"] == 0
    final = _weights(latest_checkpoint(run) / "policy")
    sft = _weights(Path(toy_cache) / "tiny" / "model")
    assert any(not torch.equal(final[k], sft[k]) for k in sft)  # weights changed
    assert summary["buffer_size"] == rows[-1]["buffer_size"]
    assert rows[-1]["buffer_size"] <= job.data.max_hard_samples
    assert summary["warnings"] == []  # 256 tokens hold the tiny policy's longest SFT response


def test_buffer_fills_with_high_quality_responses(qs_run):
    job, summary, run, _ = qs_run
    rows = _rows(run)
    hq = job.hq_threshold
    writes = sum(r["buffer_writes"] for r in rows)
    assert rows[-1]["buffer_size"] >= 1, "no response reached delta_hq: the tiny policy is too weak for this test"
    assert writes >= rows[-1]["buffer_size"]
    assert any(r["reward_max"] >= hq for r in rows)


def test_a_sample_cached_at_iteration_start_takes_the_cache_branch_without_search(qs_run):
    """SPEC 4: the branch depends only on the buffer at iteration start, i.e. on the buffer as the
    previous iteration left it (nothing writes between iterations; a batch holds distinct samples,
    so no write of the iteration can make another of its samples cached)."""
    job, _, run, trace = qs_run
    rows = _rows(run)
    assert len(trace.batches) == len(trace.buffers) == len(rows) == job.iterations
    hits_after_first = 0
    for i, (row, batch, searched) in enumerate(zip(rows, trace.batches, trace.searched)):
        assert len(set(batch)) == len(batch) == row["groups"]
        at_start = set(trace.buffers[i - 1]) if i else set()  # the run cleared the buffer before iteration 1
        cached = [s for s in batch if s in at_start]
        assert set(searched) == set(batch) - at_start, f"iteration {i + 1}: searched the wrong samples"
        assert row["buffer_hits"] == len(cached), f"iteration {i + 1}"
        assert row["searches"] == len(batch) - len(cached), f"iteration {i + 1}"
        hits_after_first += len(cached) if i else 0
    assert hits_after_first >= 1, "no batch met a cached sample: the cache branch was not exercised"
    assert sum(r["searches"] for r in rows[1:]) >= 1, "no search after the first iteration"


def test_buffer_holds_exactly_the_samples_whose_best_searched_response_reached_delta_hq(qs_run):
    job, _, run, trace = qs_run
    rows = _rows(run)
    hq = job.hq_threshold
    reached: set[str] = set()
    before: dict[str, str] = {}
    for i, (row, searched, after) in enumerate(zip(rows, trace.searched, trace.buffers)):
        reached |= {s for s, best in searched.items() if best is not None and best >= hq}
        assert set(after) == reached, f"iteration {i + 1}"
        assert row["buffer_size"] == len(after)
        new = set(after) - set(before)
        for s in new:  # a new entry is that iteration's tau*_mcts
            assert json.loads(after[s])["reward"] == searched[s], s
        changed = {s for s in before if after[s] != before[s]}  # the cache branch's replacements
        assert row["buffer_writes"] == len(new) + len(changed), f"iteration {i + 1}"
        assert row["buffer_replaced"] == len(changed), f"iteration {i + 1}"
        before = after


def test_buffer_entries_are_real_responses_with_their_rewards(qs_run):
    """Every stored entry, read back from Redis, re-scores to its stored reward and clears delta_hq."""
    from buffer.redis_buffer import RedisBuffer
    from driving.datasets import load_jsonl
    from driving.rewards import total_reward
    from policy.prompting import decode
    from policy.tokenizer import load_tokenizer

    job, _, run, _ = qs_run
    buffer = RedisBuffer.from_url(job.buffer.url, namespace="e2e-qs", threshold=job.hq_threshold)
    samples = {s.sample_id: s for s in load_jsonl(next(Path(job.policy.cache_dir).glob("tiny/data/hard_*.jsonl")))}
    tokenizer = load_tokenizer(Path(job.policy.cache_dir) / "tiny" / "model")
    entries = buffer.items()
    assert len(entries) == _rows(run)[-1]["buffer_size"] >= 1
    for sample_id, entry in entries:
        assert entry.reward >= job.hq_threshold and 0 <= entry.version < job.iterations
        assert total_reward(entry.text, samples[sample_id], job.benchmark) == pytest.approx(entry.reward, abs=1e-9)
        assert decode(tokenizer, entry.token_ids) == entry.text  # the ids are the response's own tokens


def test_resume_continues_at_the_checkpoint_step(qs_run, toy_cache, tmp_path):
    job, _, run, _ = qs_run
    ckpt = latest_checkpoint(run)
    assert ckpt is not None and json.loads((ckpt / "meta.json").read_text())["step"] == 2
    # a longer job resumed from the 2-iteration run's directory continues at step 3
    longer = job.model_copy(update={"iterations": 3})
    resumed_at, steps = [], []  # on_resume (the service drops its series' later steps) comes first
    summary = run_training(longer, resume=True, on_resume=resumed_at.append,
                           on_iteration=lambda step, m: steps.append((resumed_at[:], step)))
    assert summary["resumed_from"] == 2 and summary["step"] == 3
    assert resumed_at == [2] and steps == [([2], 3)]
    rows = _rows(run)
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert rows[2]["version"] == 3


def test_a_resumed_memory_buffer_job_redoes_the_uninterrupted_run(tmp_path, toy_cache):
    """The CLI's default buffer lives in the process: a checkpoint holds its entries, and a resume
    restores them, so iteration 2 takes the same cache branch as the uninterrupted job and ends
    with the same weights. Without the snapshot the resumed job would search the cached samples.
    The job runs 2 iterations, then resumes from its step-1 checkpoint and runs iteration 2 again."""
    job = _job(tmp_path, toy_cache, **{"buffer.backend": "memory",
                                       "data.max_hard_samples": 4})  # iteration 2 meets iteration 1's samples
    run_training(job)
    run = Path(job.out_dir)
    expected, uninterrupted = _rows(run), _weights(latest_checkpoint(run) / "policy")
    assert expected[1]["buffer_hits"] >= 1, "iteration 2 met no cached sample: nothing to restore"
    saved = [json.loads(line) for line in (run / "checkpoints" / "step_1" / "buffer.jsonl").read_text().splitlines()]
    assert len(saved) == expected[0]["buffer_size"] and all(e["reward"] >= job.hq_threshold for e in saved)

    (run / "checkpoints" / "latest").write_text("step_1")  # as if the job had died during iteration 2
    from qsgrpo.run import POLICY_DIGEST, policy_digest

    kept = (run / POLICY_DIGEST).read_text().strip()  # the SFT policy the run started from, which its resume checks
    assert kept == policy_digest(Path(job.policy.cache_dir) / job.policy.preset / "model")
    summary = run_training(job, resume=True)
    assert summary["resumed_from"] == 1 and summary["step"] == 2
    same = ("buffer_hits", "searches", "buffer_size", "buffer_writes", "responses", "reward_mean", "loss")
    assert [{k: r[k] for k in same} for r in _rows(run)] == [{k: r[k] for k in same} for r in expected]
    final = _weights(latest_checkpoint(run) / "policy")
    assert all(torch.equal(final[k], uninterrupted[k]) for k in uninterrupted)


def test_grpo_mode_runs_without_search_or_buffer(tmp_path, toy_cache):
    job = _job(tmp_path, toy_cache, mode="grpo", iterations=3, checkpoint_every=2)
    summary = run_training(job)
    assert summary["state"] == "succeeded"
    rows = _rows(Path(job.out_dir))
    assert len(rows) == 3
    for r in rows:
        assert r["searches"] == 0 and r["buffer_hits"] == 0 and r["buffer_size"] == 0
        assert r["responses"] == 3 * job.group.g  # G direct rollouts per sample
        # this iteration's sampled tokens, not the run's so far: its responses are all it generated
        assert r["tokens_generated"] == round(r["responses"] * r["response_length_mean"])
    # every checkpoint_every iterations, and at the end whether or not that is a multiple
    checkpoints = sorted(p.name for p in (Path(job.out_dir) / "checkpoints").glob("step_*"))
    assert checkpoints == ["step_2", "step_3"]
    assert json.loads((latest_checkpoint(Path(job.out_dir)) / "meta.json").read_text())["step"] == 3


def test_a_budget_below_the_sft_responses_is_warned_about_and_the_job_still_runs(tmp_path, toy_cache, caplog):
    """Every tiny SFT response is 133-256 tokens long; at 128 the policy's responses are cut before
    their answer and score 0. The job runs to the end and says why at its start."""
    manifest = json.loads((Path(toy_cache) / "tiny" / "manifest.json").read_text())
    job = _job(tmp_path, toy_cache, mode="grpo", iterations=1,
               **{"search.max_tokens": 128, "data.samples_per_iteration": 1, "group.g": 2})
    assert job.search.max_tokens < manifest["response_tokens"]["min"]
    with caplog.at_level("WARNING", logger="qsgrpo.run"):
        summary = run_training(job)
    assert summary["state"] == "succeeded"
    [warning] = summary["warnings"]
    assert "search.max_tokens = 128" in warning and f"({manifest['response_tokens']['max']:.0f} tokens" in warning
    assert any(warning in r.getMessage() for r in caplog.records if r.levelname == "WARNING")
    [row] = _rows(Path(job.out_dir))
    assert row["clip_ratio"] == 1.0 and row["reward_mean"] == 0.0
