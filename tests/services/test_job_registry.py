"""The Redis job registry against real redis-server processes (tests/conftest.py fixtures)."""
from __future__ import annotations

import json
import threading
import time
import uuid

import numpy as np
import pytest
import redis

from services.registry import JobNotFound, JobRegistry, OutDirTaken


@pytest.fixture
def registry(redis_server):
    reg = JobRegistry.from_url(redis_server, prefix=f"t-{uuid.uuid4().hex[:8]}")
    yield reg
    reg.close()


def _job(reg: JobRegistry, name: str = "job", iterations: int = 3):
    return reg.create({"name": name, "iterations": iterations}, name, iterations)


def test_records_are_json_under_the_prefix_and_listed_newest_first(registry, redis_server):
    first = _job(registry, "first")
    time.sleep(0.01)
    second = _job(registry, "second")
    assert [r.id for r in registry.list()] == [second.id, first.id]
    assert registry.get(first.id) == first
    raw = redis.Redis.from_url(redis_server).hgetall(f"{registry._prefix}:job:{first.id}")
    decoded = {k.decode(): json.loads(v) for k, v in raw.items()}  # plain JSON, no pickle
    assert decoded["state"] == "queued" and decoded["config"] == {"name": "first", "iterations": 3}
    other = JobRegistry.from_url(redis_server, prefix="another-prefix")
    assert other.list() == [] and registry.list(limit=1) == [registry.get(second.id)]
    with pytest.raises(JobNotFound, match="no job 'missing'"):
        registry.get("missing")


def test_transitions_are_compare_and_set(registry):
    job = _job(registry)
    assert registry.transition(job.id, ["queued"], "running", started_at=12.5, driver_pid=99)
    assert not registry.transition(job.id, ["queued"], "cancelled")  # lost the race: already running
    state = registry.get(job.id)
    assert (state.state, state.started_at, state.driver_pid) == ("running", 12.5, 99)
    assert registry.transition(job.id, ["running", "queued"], "failed", error="boom")
    assert registry.get(job.id).error == "boom"
    with pytest.raises(JobNotFound):
        registry.transition("missing", ["queued"], "running")


def test_a_transition_can_require_field_values(registry):
    job = _job(registry)
    registry.update(job.id, submission_id="qsgrpo-a-2")
    assert not registry.transition(job.id, ["queued"], "running", where={"submission_id": "qsgrpo-a-1"}, driver_pid=7)
    assert (registry.get(job.id).state, registry.get(job.id).driver_pid) == ("queued", None)  # nothing written
    assert registry.transition(job.id, ["queued"], "running", where={"submission_id": "qsgrpo-a-2"}, driver_pid=8)
    assert (registry.get(job.id).state, registry.get(job.id).driver_pid) == ("running", 8)
    registry.update(job.id, submission_id=None)
    assert not registry.transition(job.id, ["running"], "failed", where={"submission_id": "qsgrpo-a-2"})
    assert registry.transition(job.id, ["running"], "failed", where={"submission_id": None})


class _ReplyLost:
    """Runs the real script, then raises as if the connection dropped before the reply arrived."""

    def __init__(self, script):
        self.script, self.calls = script, 0

    def __call__(self, **kwargs):
        self.calls += 1
        result = self.script(**kwargs)
        if self.calls == 1:
            raise redis.exceptions.ConnectionError("connection reset (reply lost)")
        return result


def test_a_transition_retried_after_a_lost_reply_recognises_its_own_write(registry):
    job = _job(registry)
    registry._transition_script = _ReplyLost(registry._transition_script)
    assert registry.transition(job.id, ["queued"], "running") is True  # not a spurious conflict
    assert registry._transition_script.calls == 2 and registry.get(job.id).state == "running"
    assert registry.transition(job.id, ["queued"], "running") is False  # a new op still sees the state


def test_iteration_metrics_form_an_ordered_series_and_replays_overwrite(registry):
    job = _job(registry)
    for step in (1, 2, 3, 10):
        registry.record_iteration(job.id, step, {"reward_mean": step / 10, "loss": float("nan")})
    registry.record_iteration(job.id, 2, {"reward_mean": np.float32(0.25), "loss": np.float64(1.5)})  # resume replay
    series = registry.metrics(job.id)
    assert [e["step"] for e in series] == [1, 2, 3, 10]  # numeric order, not "1, 10, 2, 3"
    assert series[1] == {"step": 2, "reward_mean": 0.25, "loss": 1.5}
    assert series[0] == {"step": 1, "reward_mean": 0.1, "loss": None}  # NaN is stored as null
    latest = registry.get(job.id)
    assert latest.step == 2 and latest.metrics == series[1]
    registry.record_iteration(job.id, 2, {"reward_mean": 0.3}, drop_later=True)  # a resumed driver's first step
    assert [e["step"] for e in registry.metrics(job.id)] == [1, 2] and registry.metrics(job.id)[1]["reward_mean"] == 0.3


def test_a_job_removed_while_its_driver_writes_gets_no_partial_record_and_the_list_survives_one(
        registry, redis_server):
    """Found by review: a driver's iteration for a job whose hash was removed re-created the hash with
    only step and metrics, which no read decodes, and every GET /jobs then failed with a 500."""
    kept, removed, odd = _job(registry, "kept"), _job(registry, "removed"), _job(registry, "odd")
    store = redis.Redis.from_url(redis_server)
    store.delete(f"{registry._prefix}:job:{removed.id}")
    for write in (lambda: registry.record_iteration(removed.id, 1, {"reward": 1.0}),
                  lambda: registry.drop_steps_after(removed.id, 0)):
        with pytest.raises(JobNotFound):
            write()
    assert not store.exists(f"{registry._prefix}:job:{removed.id}")
    store.hset(f"{registry._prefix}:job:{odd.id}", "state", json.dumps("no such state"))  # written by hand
    assert [r.id for r in registry.list()] == [kept.id]  # the unreadable one is left out, and logged


def test_cancel_flag(registry):
    job = _job(registry)
    assert registry.cancel_requested(job.id) is False
    registry.request_cancel(job.id)
    assert registry.cancel_requested(job.id) is True
    with pytest.raises(JobNotFound):
        registry.cancel_requested("missing")


def test_calls_during_a_redis_restart_retry_until_it_is_back(redis_launcher):
    server = redis_launcher(aof=True)
    reg = JobRegistry.from_url(server.url, prefix="restart", socket_timeout_s=1.0, retries=10, max_backoff_s=0.5)
    job = _job(reg)
    reg.record_iteration(job.id, 1, {"reward_mean": 0.5})
    server.kill()  # SIGKILL: only the AOF survives
    restarter = threading.Timer(0.8, server.start)
    started = time.monotonic()
    restarter.start()
    try:
        again = reg.get(job.id)  # fails while Redis is down, then succeeds after it is back
    finally:
        restarter.join()
    assert time.monotonic() - started >= 0.8
    assert again.step == 1 and reg.metrics(job.id) == [{"step": 1, "reward_mean": 0.5}]
    reg.close()


def test_retries_are_bounded_when_redis_stays_down(redis_launcher):
    server = redis_launcher(aof=False)
    reg = JobRegistry.from_url(server.url, socket_timeout_s=0.5, retries=3, backoff_s=0.05, max_backoff_s=0.1)
    server.stop()
    started = time.monotonic()
    with pytest.raises(redis.exceptions.ConnectionError):
        reg.get("anything")
    assert time.monotonic() - started < 5


def test_no_claimed_out_dir_lies_inside_another(registry):
    """A job in D clears D/checkpoints at its start, which may be another job's out_dir that has
    nothing in it yet (the API's check of the directory sees it empty), so the claim refuses an
    out_dir inside or around another job's, and only at a path boundary."""
    registry.create({}, "a", 1, "aaaaaaaaaaaa", out_dir="/data/runs/x/checkpoints")
    with pytest.raises(OutDirTaken) as around:
        registry.create({}, "b", 1, "bbbbbbbbbbbb", out_dir="/data/runs/x")
    assert (around.value.owner, around.value.claimed, around.value.relation) == \
        ("aaaaaaaaaaaa", "/data/runs/x/checkpoints", "holds")
    assert str(around.value) == "out_dir /data/runs/x holds job aaaaaaaaaaaa's out_dir /data/runs/x/checkpoints"
    registry.create({}, "c", 1, "cccccccccccc", out_dir="/data/runs/y")
    with pytest.raises(OutDirTaken) as inside:
        registry.create({}, "d", 1, "dddddddddddd", out_dir="/data/runs/y/checkpoints")
    assert (inside.value.owner, inside.value.relation) == ("cccccccccccc", "lies inside")
    with pytest.raises(OutDirTaken):
        registry.create({}, "e", 1, "eeeeeeeeeeee", out_dir="/data/runs")
    for i, sibling in enumerate(("/data/runs/xy", "/data/runs/y2", "/data/runs/x-checkpoints")):  # not parents
        registry.create({}, sibling, 1, f"sibling{i:05d}", out_dir=sibling)
    assert sorted(r.name for r in registry.list()) == ["/data/runs/x-checkpoints", "/data/runs/xy", "/data/runs/y2",
                                                       "a", "c"]


def test_no_out_dir_is_or_lies_inside_a_claimed_toy_build_directory_nor_the_reverse(registry):
    """A toy build replaces `<cache_dir>/<preset>` whole when it finishes, and a run's files there make
    it no build to any job on it (the driver refuses such a cache_dir). An out_dir there was accepted
    (found by review): written while a job built there, its checkpoints went with the build; written
    after, every job on that build failed. A job's build directory is claimed with its out_dir, shared
    by every job that builds there, and the two may not meet either way; an out_dir holding a build
    directory is fine (a job clears only its own files there)."""
    registry.create({}, "builds", 1, "aaaaaaaaaaaa", out_dir="/data/jobs/a", build_dir="/data/shared/tiny")
    registry.create({}, "same", 1, "bbbbbbbbbbbb", out_dir="/data/jobs/b", build_dir="/data/shared/tiny")  # shared
    for out_dir in ("/data/shared/tiny", "/data/shared/tiny/run1"):
        with pytest.raises(OutDirTaken) as in_build:
            registry.create({}, "c", 1, "cccccccccccc", out_dir=out_dir)
        assert (in_build.value.kind, in_build.value.owner, in_build.value.claimed) == \
            ("in_build", "aaaaaaaaaaaa", "/data/shared/tiny")
    assert "toy policy build directory /data/shared/tiny" in str(in_build.value)
    registry.create({}, "around", 1, "dddddddddddd", out_dir="/data/shared")  # holds the build: allowed
    registry.create({}, "elsewhere", 1, "eeeeeeeeeeee", out_dir="/data/runs/tiny")
    for build_dir in ("/data/runs/tiny", "/data/runs", "/data"):  # is or holds another job's out_dir
        with pytest.raises(OutDirTaken) as holds:
            registry.create({}, "f", 1, "ffffffffffff", out_dir="/data/jobs/f", build_dir=build_dir)
        assert holds.value.kind == "build_holds" and holds.value.build_dir == build_dir
    assert str(holds.value).startswith("the toy policy build directory /data holds job ")
    with pytest.raises(JobNotFound):
        registry.get("ffffffffffff")  # a refused job leaves nothing, nor a build claim
    registry.create({}, "g", 1, "gggggggggggg", out_dir="/data/jobs/g", build_dir="/data/other/tiny")
    registry.create({}, "g", 1, "gggggggggggg", out_dir="/data/jobs/g", build_dir="/data/other/tiny")  # a retry
    assert sorted(r.id for r in registry.list()) == ["aaaaaaaaaaaa", "bbbbbbbbbbbb", "dddddddddddd", "eeeeeeeeeeee",
                                                     "gggggggggggg"]


def test_a_claim_freed_with_hdel_no_longer_blocks_and_a_lost_index_is_rebuilt(registry, redis_server):
    """deploy/README: `redis-cli HDEL qsgrpo:out_dirs <dir>` frees a claim; the lexical index beside
    the claims (`P:out_dirs:index`, which finds a claimed directory inside a new out_dir) drops such
    a member when it meets it, and is rebuilt from the claims where it is missing."""
    prefix = registry._prefix
    client = redis.Redis.from_url(redis_server)
    registry.create({}, "a", 1, "aaaaaaaaaaaa", out_dir="/data/runs/p/q")
    registry.create({}, "b", 1, "bbbbbbbbbbbb", out_dir="/data/other/r")
    client.delete(f"{prefix}:out_dirs:index")  # e.g. claims made before the index existed
    with pytest.raises(OutDirTaken) as holds:
        registry.create({}, "c", 1, "cccccccccccc", out_dir="/data/runs/p")
    assert holds.value.owner == "aaaaaaaaaaaa"
    assert client.zrange(f"{prefix}:out_dirs:index", 0, -1) == [b"/data/other/r", b"/data/runs/p/q"]
    client.hdel(f"{prefix}:out_dirs", "/data/runs/p/q")
    registry.create({}, "c", 1, "cccccccccccc", out_dir="/data/runs/p")  # around a freed claim
    assert client.zrange(f"{prefix}:out_dirs:index", 0, -1) == [b"/data/other/r", b"/data/runs/p"]
    client.hdel(f"{prefix}:out_dirs", "/data/runs/p")
    registry.create({}, "d", 1, "dddddddddddd", out_dir="/data/runs/p/q/s")  # inside a freed claim
    with pytest.raises(OutDirTaken) as inside:
        registry.create({}, "e", 1, "eeeeeeeeeeee", out_dir="/data/other/r/t")
    assert (inside.value.owner, inside.value.relation) == ("bbbbbbbbbbbb", "lies inside")


def test_an_out_dir_is_claimed_by_one_job_only_even_when_submitted_at_once(registry):
    """A new job clears its out_dir's checkpoints, so the registry gives each out_dir to one job:
    the claim and the record are one script, so a refused job leaves nothing behind, a retry of
    the same create (a lost reply) succeeds, and of many submissions at once exactly one wins."""
    first = registry.create({"n": 1}, "a", 3, "aaaaaaaaaaaa", out_dir="/data/runs/shared")
    with pytest.raises(OutDirTaken) as taken:
        registry.create({"n": 2}, "b", 3, "bbbbbbbbbbbb", out_dir="/data/runs/shared")
    assert (taken.value.owner, taken.value.out_dir) == ("aaaaaaaaaaaa", "/data/runs/shared")
    with pytest.raises(JobNotFound):
        registry.get("bbbbbbbbbbbb")
    assert [r.id for r in registry.list()] == [first.id]
    again = registry.create({"n": 1}, "a", 3, "aaaaaaaaaaaa", out_dir="/data/runs/shared")  # its own claim
    assert again.id == first.id and [r.id for r in registry.list()] == [first.id]
    registry.create({"n": 3}, "c", 3, "cccccccccccc", out_dir="/data/runs/other")
    registry.create({"n": 4}, "d", 3, "dddddddddddd")  # no out_dir: no claim
    winners, refused, barrier = [], [], threading.Barrier(8)

    def submit(i: int) -> None:
        barrier.wait()
        try:
            winners.append(registry.create({"i": i}, f"r{i}", 3, f"race{i:08d}", out_dir="/data/runs/race").id)
        except OutDirTaken as exc:
            refused.append(exc.owner)

    threads = [threading.Thread(target=submit, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(winners) == 1 and refused == winners * 7
    assert {r.id for r in registry.list()} == {first.id, "cccccccccccc", "dddddddddddd", winners[0]}
