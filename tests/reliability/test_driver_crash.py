"""A job's driver killed mid-run and resumed through the API (issue 7 item 2). Marked `slow`:
three real training runs (tiny toy policy, real vLLM) as Ray jobs on a live service.

Through HTTP on a live uvicorn, with a token-authenticated Ray head and real Redis: job A and job B
(the same config and seed, buffer backend "redis") are posted. Once A has checkpointed step 2, the
test snapshots A's buffer hash and SIGKILLs A's driver process (its pid from GET /jobs/{id}). The
service reports A `failed`; `POST /jobs/{id}/resume` resubmits it and it runs to `succeeded`. Then:
- it continued from the last checkpoint: `summary.resumed_from` is the checkpoint step at the kill,
  and the metrics series holds every step 1..N exactly once;
- the buffer is intact: every entry of the snapshot is still there (same JSON, or a higher reward);
- up to the checkpoint the run is exact: A's checkpoint weights at that step equal B's;
- and so are the final weights: A (killed, resumed) ends with exactly B's (uninterrupted) weights.
Why the last holds (measured, and what it depends on): the rollout path sets no per-request seed
(actor.groups/actor.search build `SampleRequest`s with `seed=None`), so vLLM samples from the
process's global torch generator; the one-process job runs its engine in-process, and the learner
checkpoint saves and restores exactly that generator's state (`Learner.state()["rng"]`), after
the resumed driver's fresh engine has reseeded it. The resumed run therefore draws the same
random stream as the uninterrupted one. Engines in other processes (Ray rollout actors) keep no
checkpointed generator; they reseed theirs per shard instead (services.ray_backend.shard_seed).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import time
from pathlib import Path

import pytest
import redis

from tests.reliability.helpers import policy_weights

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]
ENTRY = "tests.reliability.crash_training:run_training"
ITERATIONS, KILL_AFTER_CHECKPOINT = 3, 2


def job_body(name: str) -> dict:
    return {"name": name, "benchmark": "navsim", "seed": 7, "iterations": ITERATIONS, "checkpoint_every": 1,
            "evaluate": False, "policy": {"preset": "tiny", "cache_dir": "toy"}, "buffer": {"backend": "redis"},
            "data": {"samples_per_iteration": 3, "selection_samples": 24, "max_hard_samples": 6},
            "search": {"k": 2, "b": 4}, "group": {"g": 4, "topup_rounds": 1}, "optim": {"lr": 1e-3},
            "engine": {"kv_cache_gib": 0.25}}


def latest_step(out_dir: Path) -> int:
    pointer = out_dir / "checkpoints" / "latest"
    return int(pointer.read_text().strip().split("_")[1]) if pointer.exists() else 0


def wait_for_checkpoint(out_dir: Path, step: int, timeout_s: float = 400) -> None:
    deadline = time.monotonic() + timeout_s
    while latest_step(out_dir) < step:
        assert time.monotonic() < deadline, f"no checkpoint {step} in {out_dir}"
        time.sleep(0.1)


def same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)


def test_killed_driver_resumes_from_its_checkpoint_with_the_buffer_intact(api_factory, toy_cache, figures):
    api = api_factory(training_entry=ENTRY, ray=True)
    shutil.copytree(toy_cache, api.data_root / "toy")
    store = redis.Redis.from_url(api.env["QSGRPO_REDIS_URL"])
    with api.client() as client:
        a = client.post("/jobs", json=job_body("crash-a")).json()
        b = client.post("/jobs", json=job_body("crash-b")).json()
        out_a, out_b = (Path(client.get(f"/jobs/{j['id']}").json()["config"]["out_dir"]) for j in (a, b))
        wait_for_checkpoint(out_a, KILL_AFTER_CHECKPOINT)
        key = f"qsgrpo:hq:job-{a['id']}"
        snapshot = store.hgetall(key)
        pid = client.get(f"/jobs/{a['id']}").json()["driver_pid"]
        os.kill(pid, signal.SIGKILL)
        killed_at_step = latest_step(out_a)
        failed = api.wait_for_state(client, a["id"], {"failed", "succeeded"}, timeout_s=120)
        assert failed["state"] == "failed" and failed["step"] < ITERATIONS, failed
        resumed = client.post(f"/jobs/{a['id']}/resume")
        assert resumed.status_code == 200 and resumed.json()["attempts"] == 2, resumed.text
        done_a = api.wait_for_state(client, a["id"], {"succeeded", "failed"}, timeout_s=600)
        done_b = api.wait_for_state(client, b["id"], {"succeeded", "failed"}, timeout_s=600)
        series = client.get(f"/jobs/{a['id']}/metrics").json()["series"]
    assert done_a["state"] == "succeeded" and done_b["state"] == "succeeded", (done_a["error"], done_b["error"])
    assert done_a["summary"]["resumed_from"] == killed_at_step >= KILL_AFTER_CHECKPOINT
    assert [row["step"] for row in series] == list(range(1, ITERATIONS + 1))
    after = store.hgetall(key)
    assert snapshot, "no buffer entry before the kill"
    for sample_id, raw in snapshot.items():
        assert sample_id in after and (after[sample_id] == raw or
                                       json.loads(after[sample_id])["reward"] > json.loads(raw)["reward"])
    assert same_weights(policy_weights(out_a, killed_at_step), policy_weights(out_b, killed_at_step))
    assert same_weights(policy_weights(out_a, ITERATIONS), policy_weights(out_b, ITERATIONS))
    figures.update(driver_crashes_survived=1, resumed_from_step=killed_at_step, iterations=ITERATIONS,
                   buffer_entries_at_kill=len(snapshot), buffer_entries_after=len(after),
                   final_weights_equal_uninterrupted=True)
