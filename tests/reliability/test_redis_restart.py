"""Redis killed mid-job (issue 7 item 1): the one-process training job (`qsgrpo.run.run_training`,
tiny toy policy, real vLLM, buffer backend "redis") survives two SIGKILLs of its redis-server,
and every buffer entry written before a kill is still there afterwards.

The server is the test's own (`redis_launcher`: AOF on, `appendfsync always`), killed by pid with
SIGKILL and restarted on the same port and data directory by a timer thread while the job runs:
- kill 1 at the end of iteration 1 (from `on_iteration`), so iteration 2's first buffer read
  (`get_many` at iteration start) meets a dead server;
- kill 2 from a timer 0.5 s after iteration 2 ends, i.e. inside iteration 3's rollouts; the job's
  next buffer call is then iteration 3's first `offer` or, without one, its `len`.
A killed server is restarted 1 s after the kill or once the job's buffer client has retried a call
(`call_with_backoff` running an attempt >= 1), whichever is later. A restart on a timer alone
would not do: iteration 3 makes no buffer call from its `get_many` (before kill 2) until its
search ends, seconds after a 1 s outage, so kill 2 would never meet the job. Gated on the retry,
each outage lasts until the job has met it, and the test asserts that it did, once per kill.
Right before each kill the test reads the buffer's raw hash with its own client. Afterwards each
entry read then is present with the same JSON, or with a strictly higher reward (the compare-and-
set replaced it later). The job must end `succeeded` with every iteration's metrics row.

delta_hq is lowered to 0.2 (any valid-format response) for this test only: the tiny policy rarely reaches the navsim
threshold 2.05 in a few iterations, and this test is about durability of the entries, not quality.
"""
from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path

import pytest
import redis

import buffer.redis_buffer
from buffer.redis_buffer import KEY_PREFIX
from driving import rewards

pytestmark = pytest.mark.timeout(600)
ITERATIONS = 4


def toy_job(out_dir: Path, cache: Path, redis_url: str, namespace: str):
    from qsgrpo.config import load_config

    return load_config(overrides={
        "policy.preset": "tiny", "policy.cache_dir": str(cache), "out_dir": str(out_dir), "benchmark": "navsim",
        "iterations": ITERATIONS, "checkpoint_every": 1, "evaluate": False, "data.samples_per_iteration": 3,
        "data.selection_samples": 24, "data.max_hard_samples": 6, "search.k": 2, "search.b": 4, "group.g": 4,
        "group.topup_rounds": 1, "optim.lr": 1e-3, "engine.kv_cache_gib": 0.25, "buffer.backend": "redis",
        "buffer.url": redis_url, "buffer.namespace": namespace})


class Killer:
    """Kills the server by pid (snapshotting the buffer first) and restarts it `down_s` later or
    once the job's buffer client retried a call after the kill, whichever is later (module
    docstring); `retries[k]` counts the job's retry attempts after kill k."""

    def __init__(self, server, key: str, down_s: float = 1.0, max_wait_s: float = 120.0):
        self.server, self.key, self.down_s, self.max_wait_s = server, key, down_s, max_wait_s
        self.snapshots: list[dict[bytes, bytes]] = []
        self.threads: list[threading.Thread] = []
        self.errors: list[BaseException] = []
        self.retries: list[int] = []
        self.retries_before_any_kill = 0
        self._retried: list[threading.Event] = []
        self._lock = threading.Lock()

    def job_retried(self) -> None:
        """Called by the job's client (main thread) for every attempt >= 1 of a buffer call."""
        with self._lock:
            if not self.retries:
                self.retries_before_any_kill += 1
                return
            self.retries[-1] += 1
            self._retried[-1].set()

    def kill_now(self) -> None:
        client = redis.Redis.from_url(self.server.url)
        self.snapshots.append(client.hgetall(self.key))
        client.close()
        retried = threading.Event()
        with self._lock:
            self.retries.append(0)
            self._retried.append(retried)
        self.server.kill()

        def restart() -> None:
            retried.wait(self.max_wait_s)  # no retry in time: restart anyway; the test's assertion says so
            self.server.start()
        self._later(self.down_s, restart)

    def kill_after(self, delay_s: float) -> None:
        self._later(delay_s, self.kill_now)

    def _later(self, delay_s: float, action) -> None:
        def run():
            time.sleep(delay_s)
            try:
                action()
            except BaseException as exc:  # surfaced by the test
                self.errors.append(exc)
        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        self.threads.append(thread)

    def join(self) -> None:
        for retried in self._retried:  # a restart still waiting for a retry happens now
            retried.set()
        for thread in self.threads:
            thread.join(timeout=30)


def test_job_survives_redis_kills_and_keeps_every_entry(redis_launcher, toy_cache, tmp_path, monkeypatch, figures):
    monkeypatch.setitem(rewards.HQ_THRESHOLD, "navsim", 0.2)
    from qsgrpo.run import run_training

    server = redis_launcher(aof=True)
    namespace = f"restart-{uuid.uuid4().hex[:8]}"
    killer = Killer(server, f"{KEY_PREFIX}:{namespace}")
    job = toy_job(tmp_path / "run", toy_cache, server.url, namespace)
    steps: list[int] = []

    first_kill: list[int] = []

    def on_iteration(step: int, metrics: dict) -> None:
        # kill once the buffer holds an entry (between iterations), then again inside the next one
        steps.append(step)
        if not first_kill and metrics["buffer_size"] >= 1 and step < ITERATIONS:
            first_kill.append(step)
            killer.kill_now()
        elif first_kill and step == first_kill[0] + 1 and step < ITERATIONS:
            killer.kill_after(0.5)

    backoff = buffer.redis_buffer.call_with_backoff

    def counting_backoff(op, *args, **kwargs):  # the job's RedisBuffer calls it for every command
        def attempt(n: int):
            if n >= 1:
                killer.job_retried()
            return op(n)
        return backoff(attempt, *args, **kwargs)

    monkeypatch.setattr(buffer.redis_buffer, "call_with_backoff", counting_backoff)
    started = time.perf_counter()
    summary = run_training(job, on_iteration=on_iteration)
    killer.join()
    assert killer.errors == []
    assert summary["state"] == "succeeded" and summary["step"] == ITERATIONS
    assert steps == list(range(1, ITERATIONS + 1))
    rows = [json.loads(r) for r in (Path(job.out_dir) / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == steps
    assert len(killer.snapshots) == 2 and len(killer.snapshots[0]) >= 1, "no entry before the first kill"
    assert len(killer.retries) == 2 and all(n >= 1 for n in killer.retries), \
        f"a kill the job's buffer client never retried through (retries per kill: {killer.retries})"
    after = redis.Redis.from_url(server.url).hgetall(killer.key)
    for snapshot in killer.snapshots:
        for sample_id, raw in snapshot.items():
            assert sample_id in after, f"entry {sample_id!r} lost"
            before_reward, now_reward = json.loads(raw)["reward"], json.loads(after[sample_id])["reward"]
            assert after[sample_id] == raw or now_reward > before_reward, sample_id
    assert summary["buffer_size"] == len(after)
    figures.update(redis_kills_survived=2, entries_before_kills=[len(s) for s in killer.snapshots],
                   entries_after=len(after), job_retries_per_kill=killer.retries, iterations=ITERATIONS,
                   job_seconds=round(time.perf_counter() - started, 1))
