"""`JobService` lifecycle rules over a real Redis registry, with a scripted launcher standing in
for the Ray cluster (a fake of a different component: here the driver never starts by itself)."""
from __future__ import annotations

import re
import threading
import time
import uuid

import pytest
import redis

from buffer.base import BufferEntry
from buffer.redis_buffer import RedisBuffer, namespace_key, offer_token_prefix
from qsgrpo.config import JobConfig
from services.launcher import RESUMABLE_STATES, DriverStatus, JobConflict, JobService, LaunchError, NoLogs
from services import launcher as launcher_module
from services.registry import JobNotFound, JobRegistry


class ScriptedLauncher:
    def __init__(self):
        self.submitted: list[tuple[str, str, bool]] = []
        self.stopped: list[str] = []
        self.forgotten: list[str] = []
        self.status_of: dict[str, DriverStatus] = {}
        self.fail_next = False

    def submit(self, job_id, submission_id, *, resume, name):
        if self.fail_next:
            self.fail_next = False
            raise LaunchError("cluster full")
        self.submitted.append((job_id, submission_id, resume))
        self.status_of[submission_id] = DriverStatus("PENDING", False)

    def stop(self, submission_id, driver_pid=None):
        self.stopped.append(submission_id)
        self.status_of[submission_id] = DriverStatus("STOPPED", True, "stopped")

    def status(self, submission_id, driver_pid=None):
        return self.status_of.get(submission_id)

    def forget(self, submission_ids):
        self.forgotten += submission_ids

    def logs(self, submission_id, tail_bytes):
        return f"log of {submission_id}"[-tail_bytes:]


@pytest.fixture
def service(redis_server):
    registry = JobRegistry.from_url(redis_server, prefix=f"life-{uuid.uuid4().hex[:8]}")
    yield JobService(registry, ScriptedLauncher())
    registry.close()


def is_requeue(from_states, to_state) -> bool:
    """Whether a registry transition is a resume's requeue (`JobService.resume`)."""
    return to_state == "queued" and set(from_states) == RESUMABLE_STATES


def _submit(service: JobService, name: str = "job"):
    job_id = uuid.uuid4().hex[:12]
    return _submit_to(service, f"/data/{job_id}", name, job_id)


def _submit_to(service: JobService, out_dir: str, name: str = "job", job_id: str | None = None):
    job_id = job_id or uuid.uuid4().hex[:12]
    return service.submit(JobConfig(name=name, iterations=3, out_dir=out_dir), job_id)


def test_cancelling_a_queued_job_stops_it_at_once(service):
    job = _submit(service)
    assert service.launcher.submitted == [(job.id, f"qsgrpo-job-{job.id}-1", False)]
    cancelled = service.cancel(job.id)
    assert cancelled.state == "cancelled" and cancelled.cancel_requested and cancelled.finished_at
    assert service.launcher.stopped == [job.submission_id]
    with pytest.raises(JobConflict):
        service.cancel(job.id)


def test_cancelling_a_running_job_only_raises_the_flag_unless_forced(service):
    job = _submit(service)
    service.registry.transition(job.id, ["queued"], "running")  # what the driver does
    flagged = service.cancel(job.id)
    assert flagged.state == "running" and flagged.cancel_requested and service.launcher.stopped == []
    service.cancel(job.id, force=True)
    assert service.launcher.stopped == [job.submission_id]
    assert service.get(job.id).state == "cancelled"  # the stopped driver is reconciled as cancelled


def test_a_dead_driver_fails_the_job_which_then_resumes_with_a_new_submission(service):
    job = _submit(service, "crashy")
    service.registry.transition(job.id, ["queued"], "running")
    service.launcher.status_of[job.submission_id] = DriverStatus("FAILED", True, "exit code -9")
    failed = service.get(job.id)
    assert failed.state == "failed" and failed.error == "driver ended (FAILED) without recording a result: exit code -9"
    with pytest.raises(JobConflict):
        service.resume(_submit(service).id)  # queued jobs do not resume
    resumed = service.resume(job.id)
    assert (resumed.state, resumed.attempts, resumed.error, resumed.resume) == ("queued", 2, None, True)
    assert service.launcher.submitted[-1] == (job.id, f"qsgrpo-crashy-{job.id}-2", True)


def test_a_finished_job_is_deleted_with_its_buffer_and_every_attempts_submission_forgotten(service, redis_server):
    job_id = uuid.uuid4().hex[:12]
    namespace = f"job-{job_id}"  # as the service sets it (services/paths.py)
    job = service.submit(JobConfig(name="gone", iterations=3, out_dir=f"/data/{job_id}",
                                   buffer={"backend": "redis", "namespace": namespace}), job_id)
    service.launcher.status_of[job.submission_id] = DriverStatus("FAILED", True, "exit code -9")
    assert service.get(job.id).state == "failed"
    resumed = service.resume(job.id)
    assert service.registry.transition(job.id, ["queued"], "succeeded")  # what the driver does
    store = redis.Redis.from_url(redis_server)
    try:
        buffer = RedisBuffer.from_url(redis_server, namespace, 0.5)  # the job's high-quality buffer
        assert buffer.offer(BufferEntry("sample-1", "text", [1, 2], 1.0, 1, 0.0))
        buffer.close()
        offers = f"{offer_token_prefix(namespace)}*"
        assert len(store.keys(offers)) == 1  # its token, by which a retried offer knows it landed
        # Another job's buffer, whose hash once began with this job's token prefix: it stays.
        rival = RedisBuffer.from_url(redis_server, f"{namespace}:offer:x", 0.5)
        assert rival.offer(BufferEntry("sample-1", "text", [1, 2], 1.0, 1, 0.0))
        with pytest.raises(JobConflict, match="still PENDING; delete it once the driver exits"):
            service.delete(job.id)  # the registry says succeeded; the driver has not exited yet
        service.launcher.status_of[resumed.submission_id] = DriverStatus("SUCCEEDED", True)
        builds = f"{service.registry._prefix}:builds"
        assert store.hget(builds, str(job.config["policy"]["cache_dir"] + "/default")) == job.id.encode()
        service.delete(job.id)
        assert not store.exists(namespace_key(namespace)) and store.keys(offers) == []
        assert len(rival) == 1 and len(store.keys(f"{offer_token_prefix(rival.namespace)}*")) == 1
        rival.clear()
        rival.close()
        assert job.id.encode() not in store.hvals(builds)  # its toy build claim, which no other job shares
    finally:
        store.close()
    with pytest.raises(JobNotFound):
        service.get(job.id)
    assert service.launcher.forgotten == [f"qsgrpo-gone-{job.id}-1", f"qsgrpo-gone-{job.id}-2"]
    assert service.list() == [] and _submit_to(service, f"/data/{job_id}").state == "queued"  # the out_dir is free


def test_an_active_job_is_not_deleted_but_one_whose_driver_died_is(service):
    queued, running = _submit(service), _submit(service)
    service.registry.transition(running.id, ["queued"], "running")
    for job in (queued, running):
        with pytest.raises(JobConflict, match="cancel it and let it end before deleting it"):
            service.delete(job.id)
    assert {r.id for r in service.list()} == {queued.id, running.id}
    service.launcher.status_of[running.submission_id] = DriverStatus("FAILED", True, "exit code -9")
    service.delete(running.id)  # read as failed first (refresh), then removed
    assert [r.id for r in service.list()] == [queued.id] and service.launcher.forgotten == [running.submission_id]


def test_a_listing_by_state_reads_jobs_as_reconciled_and_pages_among_the_matches(service, monkeypatch):
    """GET /jobs?state=...: the filter applies after `refresh` (a running job whose driver died lists as
    failed), and `offset` and `limit` count matching jobs only, over several pages of the registry."""
    monkeypatch.setattr(launcher_module, "LIST_PAGE", 2)
    jobs = {f"j{i}": _submit(service, f"j{i}") for i in range(7)}  # j0 oldest
    ends = {"j0": "running", "j1": "succeeded", "j2": "failed", "j4": "succeeded", "j5": "running", "j6": "cancelled"}
    for name, state in ends.items():
        assert service.registry.transition(jobs[name].id, ["queued"], state)
    service.launcher.status_of[jobs["j0"].submission_id] = DriverStatus("FAILED", True, "exit code -9")

    def names(**query) -> list[str]:
        return [r.name for r in service.list(**query)]

    ended = {"succeeded", "failed", "cancelled"}
    assert names(states={"failed"}) == ["j2", "j0"] and names(states={"running"}) == ["j5"]
    assert names(states=ended) == ["j6", "j4", "j2", "j1", "j0"]
    assert names(states=ended, limit=2, offset=1) == ["j4", "j2"]
    assert names(states=ended, limit=3, offset=4) == ["j0"] and names(states=ended, offset=5) == []
    assert names(states={"queued"}) == ["j3"] and names(states=set()) == []
    assert names(limit=3, offset=1) == ["j5", "j4", "j3"]  # unfiltered: offsets count every job
    refreshed = []
    monkeypatch.setattr(service, "refresh", lambda record: refreshed.append(record.name) or record)
    assert names(states={"cancelled"}, limit=1) == ["j6"] and refreshed == ["j6"]  # not the page's rest


def test_a_listing_leaves_out_a_job_deleted_while_it_was_read_and_repeats_none_created_meanwhile(service,
                                                                                                monkeypatch):
    """Found by review: a job read as running whose driver then ended and which a client then deleted
    failed its refresh, and the whole GET /jobs with it (404); and a listing by state, which reads the
    registry a page at a time, repeated a job when one was created between two pages."""
    monkeypatch.setattr(launcher_module, "LIST_PAGE", 2)
    jobs = [_submit(service, f"j{i}") for i in range(5)]
    for job in jobs:
        assert service.registry.transition(job.id, ["queued"], "running")
    doomed = jobs[3]
    status = service.launcher.status

    def ended_and_deleted_meanwhile(submission_id, driver_pid=None):
        if submission_id == doomed.submission_id:
            assert service.registry.transition(doomed.id, ["running"], "succeeded")
            assert service.registry.delete(doomed.id, ["succeeded"])
            return DriverStatus("UNKNOWN", False, "no record")  # Ray forgot it with the job
        return status(submission_id, driver_pid)

    service.launcher.status = ended_and_deleted_meanwhile
    names = [r.name for r in service.list()]
    assert names == ["j4", "j2", "j1", "j0"]
    list_after, pages = service.registry.list_after, []

    def a_job_is_created_before_each_later_page(limit, cursor=None):
        if cursor is not None:
            _submit(service, f"new{len(pages)}")
        pages.append(cursor)
        return list_after(limit, cursor)

    service.launcher.status = status
    service.registry.list_after = a_job_is_created_before_each_later_page
    assert [r.name for r in service.list(limit=2, offset=2, states={"running"})] == ["j1", "j0"] and len(pages) == 2


def test_a_resume_that_lands_before_a_delete_wins_and_the_job_stays(service):
    job = _submit(service, "contested")
    service.launcher.status_of[job.submission_id] = DriverStatus("FAILED", True, "exit code 1")
    assert service.get(job.id).state == "failed"
    status = service.launcher.status

    def status_after_a_concurrent_resume(submission_id, driver_pid=None):  # a POST .../resume in the gap
        service.launcher.status = status
        service.resume(job.id)
        return status(submission_id, driver_pid)

    service.launcher.status = status_after_a_concurrent_resume
    with pytest.raises(JobConflict, match="changed state"):
        service.delete(job.id)
    kept = service.get(job.id)
    assert (kept.state, kept.attempts) == ("queued", 2) and service.launcher.forgotten == []


def test_logs_are_the_latest_attempts_unless_another_is_named(service):
    job = _submit(service, "logged")
    service.launcher.status_of[job.submission_id] = DriverStatus("FAILED", True, "exit code 1")
    service.get(job.id)
    service.resume(job.id)
    assert service.logs(job.id) == f"log of qsgrpo-logged-{job.id}-2"
    assert service.logs(job.id, attempt=1) == f"log of qsgrpo-logged-{job.id}-1"
    assert service.logs(job.id, attempt=1, tail_bytes=3) == f"{job.id[-1]}-1"
    with pytest.raises(NoLogs, match="has 2 attempt\\(s\\), not 3"):
        service.logs(job.id, attempt=3)
    unlaunched = service.registry.create({}, "unlaunched", 1)
    with pytest.raises(NoLogs, match="has not been launched"):
        service.logs(unlaunched.id)
    with pytest.raises(JobNotFound):
        service.logs("0123456789ab")


def test_a_failed_submission_records_the_job_failed(service):
    service.launcher.fail_next = True
    with pytest.raises(LaunchError) as failed:
        _submit(service, "unlucky")
    (record,) = service.list()
    assert record.state == "failed" and record.error == "cluster full" and record.submission_id.endswith("-1")
    assert failed.value.job_id == record.id and f"POST /jobs/{record.id}/resume" in str(failed.value)
    service.launcher.fail_next = True
    with pytest.raises(LaunchError) as again:  # a resume's launch: the job is the caller's already
        service.resume(record.id)
    assert again.value.job_id is None and str(again.value) == "cluster full"


def test_unknown_driver_status_leaves_the_record_alone(service):
    job = _submit(service)
    service.launcher.status_of.clear()  # e.g. the cluster is unreachable
    assert service.get(job.id).state == "queued"


def test_a_read_between_requeue_and_relaunch_does_not_fail_the_resumed_job(service):
    job = _submit(service, "racy")
    service.registry.transition(job.id, ["queued"], "running")
    service.launcher.status_of[job.submission_id] = DriverStatus("FAILED", True, "exit code -9")
    assert service.get(job.id).state == "failed"
    launch = service.launcher.submit
    seen = []

    def launch_after_a_concurrent_get(job_id, submission_id, **kwargs):  # a GET /jobs/{id} lands in the gap
        seen.append(service.get(job_id).state)
        launch(job_id, submission_id, **kwargs)

    service.launcher.submit = launch_after_a_concurrent_get
    resumed = service.resume(job.id)
    assert seen == ["queued"]
    assert (resumed.state, resumed.submission_id, resumed.error) == ("queued", f"qsgrpo-racy-{job.id}-2", None)


def test_an_earlier_attempts_driver_starting_late_leaves_the_resumed_job_to_its_own(service, redis_server):
    """A cancel whose stop did not take (an API restart forgot the child, `stop_job` failed) leaves
    attempt 1's driver on its way after the job is `cancelled`. Resumed before that driver got to its
    start, the job is `queued` again: before, whichever driver came first took it, so the stale one
    (no --resume: it would delete the checkpoints to resume from) trained while the resumed
    attempt's driver exited and the job was then marked failed. Now a driver starts only while the
    registry names its own submission."""
    from services.driver import run_job

    job = _submit(service, "late")
    first = job.submission_id
    service.launcher.stop = lambda submission_id, driver_pid=None: None  # the stop does not take
    assert service.cancel(job.id).state == "cancelled"
    second = service.resume(job.id).submission_id
    runs: list[bool] = []

    def train(config, *, resume, on_iteration, should_stop):
        runs.append(resume)
        return {"state": "succeeded"}

    assert run_job(service.registry, job.id, train, resume=False, redis_url=redis_server, submission_id=first) == 0
    assert runs == [] and service.registry.get(job.id).state == "queued"  # the stale driver did not start
    assert run_job(service.registry, job.id, train, resume=True, redis_url=redis_server, submission_id=second) == 0
    assert runs == [True] and service.registry.get(job.id).state == "succeeded"


@pytest.mark.parametrize("outage_s, ending", [(10.0, "succeeded"), (0.0, "failed")])
def test_a_training_driver_rides_out_a_redis_outage_of_its_jobs_outage_s(redis_launcher, outage_s, ending):
    """The callbacks' registry calls (the step's read and its record, the cancel check) wait through
    a Redis outage of up to `buffer.outage_s`, as the buffer's calls do; before, the registry's own
    few retries gave up and a restart of the service's Redis failed the job. Each call below meets
    an outage of its own (the server killed, back 1.5 s later). Beyond the budget the job still
    fails, recorded once Redis is back (`persist` of the end)."""
    from services import driver

    server = redis_launcher(aof=True)
    registry = JobRegistry.from_url(server.url, prefix=f"ride-{uuid.uuid4().hex[:8]}", retries=1)
    config = JobConfig(name="ride", iterations=3, buffer={"outage_s": outage_s})
    job = registry.create(config.model_dump(mode="json"), "ride", 3)
    restarts: list[threading.Timer] = []

    def outage():
        for earlier in restarts:
            earlier.join()
        server.kill()
        restarts.append(threading.Timer(1.5, server.start))
        restarts[-1].start()

    record = registry.record_iteration

    def record_after_an_outage(job_id, step, metrics, **kwargs):
        if step == 3 and len(restarts) == 2:  # its first try only: the driver tries again
            outage()
        return record(job_id, step, metrics, **kwargs)

    registry.record_iteration = record_after_an_outage

    def train(config, *, resume, on_iteration, should_stop):
        on_iteration(1, {"reward": 0.5})
        outage()
        on_iteration(2, {"reward": 0.7})  # its read of the job meets the outage
        outage()
        assert not should_stop()  # its read too
        on_iteration(3, {"reward": 0.9})  # its record
        return {"state": "succeeded", "summary": {"steps": 3}}

    try:
        code = driver.run_job(registry, job.id, train, resume=False, redis_url=server.url)
    finally:
        for restart in restarts:
            restart.join()
    now = registry.get(job.id)
    assert (code, now.state) == ((0, "succeeded") if ending == "succeeded" else (1, "failed"))
    assert [m["step"] for m in registry.metrics(job.id)] == ([1, 2, 3] if ending == "succeeded" else [1])
    if ending == "failed":
        assert "ConnectionError" in now.error
    registry.close()


@pytest.mark.parametrize("ending", ["returns", "raises"])
def test_a_replaced_attempts_driver_does_not_end_its_successor(service, redis_server, ending):
    """The service gave up on attempt 1 while its driver still ran (the cluster had no record of it),
    and a resume started attempt 2. Attempt 1's driver then ended and recorded its end over attempt
    2's run: the job read `succeeded` (or `failed`) while attempt 2 trained, and its iterations went
    into attempt 2's series. A driver now records its iterations and its end only while the job is
    its own submission, and stops at the next iteration once it is not."""
    from services.driver import run_job

    job = _submit(service, "replaced")
    first = job.submission_id
    seen = {}  # checked after run_job, which records whatever `train` raises (an AssertionError too)

    def train(config, *, resume, on_iteration, should_stop):
        on_iteration(1, {"attempt": 1})
        seen["stop before"] = should_stop()
        service.launcher.status_of[first] = DriverStatus("UNKNOWN", False, "no record of it")
        seen["refreshed"] = service.get(job.id).state  # a running job the cluster has no record of
        second = service.resume(job.id).submission_id
        seen["second runs"] = service.registry.transition(job.id, ["queued"], "running",
                                                          where={"submission_id": second})
        service.registry.record_iteration(job.id, 1, {"attempt": 2}, drop_later=True)  # attempt 2's first step
        on_iteration(2, {"attempt": 1})  # not recorded, and attempt 1 stops at once
        seen["stop after"] = should_stop()
        if ending == "raises":
            raise RuntimeError("attempt 1 died late")
        return {"state": "succeeded", "attempt": 1}

    run_job(service.registry, job.id, train, resume=False, redis_url=redis_server, submission_id=first)
    assert seen == {"stop before": False, "refreshed": "failed", "second runs": True, "stop after": True}
    now = service.registry.get(job.id)
    assert (now.state, now.submission_id, now.summary, now.error) == \
        ("running", f"qsgrpo-replaced-{job.id}-2", None, None)
    assert [(e["step"], e["attempt"]) for e in service.registry.metrics(job.id)] == [(1, 2)] and now.step == 1


def test_a_resumed_driver_drops_the_series_steps_its_checkpoint_throws_away(service, redis_server):
    """Attempt 1 recorded steps 1-4 and died; its last checkpoint was step 2, so the resumed run redoes
    3 and 4 (metrics.jsonl is cut back the same way, qsgrpo.loop.resume_step). Before, the series
    kept attempt 1's steps 3 and 4 until they were redone, and for good if the resumed run stopped first."""
    from services.driver import run_job

    job = _submit(service, "redo")
    for step in (1, 2, 3, 4):
        service.registry.record_iteration(job.id, step, {"attempt": 1})
    service.registry.transition(job.id, ["queued"], "failed")
    resumed = service.resume(job.id)

    def train(config, *, resume, on_iteration, should_stop):  # resumes from step 2, is cancelled after 3
        on_iteration(3, {"attempt": 2})
        return {"state": "cancelled", "step": 3}

    run_job(service.registry, job.id, train, resume=True, redis_url=redis_server, submission_id=resumed.submission_id)
    series = service.registry.metrics(job.id)
    assert [(e["step"], e["attempt"]) for e in series] == [(1, 1), (2, 1), (3, 2)]
    assert service.registry.get(job.id).step == 3


def test_a_resumed_attempt_that_records_nothing_still_drops_the_thrown_away_steps(service, redis_server):
    """A review's repro: the later steps were dropped only at the resumed driver's first recorded
    iteration, so a resumed run that failed, was cancelled or killed before recording one left the
    interrupted attempt's steps 3 and 4 (and step 4 as the job's) for good, while its metrics.jsonl
    had been cut back to the checkpoint. `on_resume(step)` drops them before the first iteration."""
    from services.driver import run_job

    job = _submit(service, "redo-none")
    for step in (1, 2, 3, 4):
        service.registry.record_iteration(job.id, step, {"attempt": 1})
    service.registry.transition(job.id, ["queued"], "failed")
    resumed = service.resume(job.id)

    def train(config, *, resume, on_iteration, should_stop, on_resume):  # resumes from 2, dies in 3
        on_resume(2)
        raise RuntimeError("died in iteration 3")

    rc = run_job(service.registry, job.id, train, resume=True, redis_url=redis_server,
                 submission_id=resumed.submission_id)
    record = service.registry.get(job.id)
    assert rc == 1 and record.state == "failed" and "died in iteration 3" in record.error
    assert [(e["step"], e["attempt"]) for e in service.registry.metrics(job.id)] == [(1, 1), (2, 1)]
    assert record.step == 2 and record.metrics == {"step": 2, "attempt": 1}


def test_on_resume_goes_only_to_an_entry_that_takes_it():
    from services.driver import takes_keyword

    def plain(config, *, resume, on_iteration, should_stop): ...
    def kw(config, **kwargs): ...
    def named(config, *, resume, on_iteration, should_stop, on_resume=None): ...
    assert (takes_keyword(plain, "on_resume"), takes_keyword(kw, "on_resume"), takes_keyword(named, "on_resume")) == \
        (False, True, True)


def test_a_resume_from_step_0_drops_the_whole_series(service):
    job = _submit(service, "redo-all")
    for step in (1, 2):
        service.registry.record_iteration(job.id, step, {"attempt": 1})
    service.registry.drop_steps_after(job.id, 0)
    assert service.registry.metrics(job.id) == [] and service.registry.get(job.id).step == 0
    assert service.registry.get(job.id).metrics == {}


def test_a_failed_jobs_last_metrics_are_flushed_to_ray_too(service, redis_server):
    """The driver waits for Ray's metrics export before it exits (deploy/README); before, only after a
    success, so a failed job's dashboard lost the iterations before its failure. The sink stands in
    for Ray's metrics agent (a different component); `RayMetrics.flush` is the wait."""
    from services.driver import run_job

    class Sink:
        def __init__(self):
            self.calls: list[str] = []

        def emit(self, step, metrics):
            self.calls.append(f"emit {step}")

        def flush(self):
            self.calls.append("flush")

    def train(config, *, resume, on_iteration, should_stop):
        on_iteration(1, {"reward_mean": 0.5})
        raise RuntimeError("out of memory")

    job, sink = _submit(service, "dies"), Sink()
    assert run_job(service.registry, job.id, train, resume=False, redis_url=redis_server, metrics_sink=sink,
                   submission_id=job.submission_id) == 1
    assert service.registry.get(job.id).state == "failed" and sink.calls == ["emit 1", "flush"]


def test_a_submission_the_cluster_has_no_record_of_fails_a_running_job_but_not_a_queued_one(service):
    from services.launcher import UNKNOWN

    queued, running = _submit(service, "waiting"), _submit(service, "orphan")
    service.registry.transition(running.id, ["queued"], "running")
    for job in (queued, running):  # e.g. a restarted Ray head; a queued job's submission may be in flight
        service.launcher.status_of[job.submission_id] = DriverStatus(UNKNOWN, False, "no record of it")
    assert service.get(queued.id).state == "queued"
    failed = service.get(running.id)
    assert (failed.state, failed.error) == ("failed", "driver ended (UNKNOWN) without recording a result: no record of it")
    assert service.resume(running.id).state == "queued"


def test_a_queued_job_the_cluster_has_no_record_of_fails_once_its_launch_is_overdue(service):
    """A submission in flight (another API process's) is unknown to the cluster only until its
    launch returns; past QSGRPO_QUEUED_GRACE_S after the launch it never will be (a restarted head
    forgot it, its driver died with the API). A queued job the cluster knows stays queued however long."""
    from services.launcher import UNKNOWN

    service.queued_grace_s = 0.3
    lost, pending = _submit(service, "lost"), _submit(service, "pending")
    service.launcher.status_of[lost.submission_id] = DriverStatus(UNKNOWN, False, "no record of it")
    assert service.get(lost.id).state == "queued"  # within the grace
    time.sleep(0.4)
    failed = service.get(lost.id)
    assert failed.state == "failed" and failed.finished_at is not None
    assert re.fullmatch(r"driver never started \(UNKNOWN, 0 s after its launch\): no record of it; resume it to try "
                        r"again", failed.error), failed.error
    assert service.get(pending.id).state == "queued"  # PENDING: its driver is on its way
    assert service.resume(lost.id).state == "queued"


def test_a_job_registered_but_never_launched_fails_once_overdue(service):
    """The API stopped between registering a job and recording its launch: no submission to ask about."""
    service.queued_grace_s = 0.3
    record = service.registry.create({"name": "orphan", "iterations": 1}, "orphan", 1, uuid.uuid4().hex[:12])
    assert service.get(record.id).state == "queued"
    time.sleep(0.4)
    failed = service.get(record.id)
    assert failed.state == "failed" and failed.error.startswith("never submitted: no launch was recorded in the 0 s")
    assert service.launcher.submitted == []


def test_a_launch_recorded_while_the_job_is_judged_keeps_it_queued(service):
    """The failure is conditional on the record being as judged: another API process that launches
    the job at that moment (its `updated_at` moves) wins, and the job stays queued."""
    from services.launcher import UNKNOWN

    service.queued_grace_s = 0.3
    job = _submit(service, "relaunched")
    time.sleep(0.4)
    ask = service.launcher.status

    def status_while_another_api_launches(submission_id, driver_pid=None):
        service.registry.update(job.id, submission_id=submission_id)  # what JobService._launch writes first
        service.launcher.status_of[submission_id] = DriverStatus(UNKNOWN, False, "not yet")
        return ask(submission_id, driver_pid)

    service.launcher.status = status_while_another_api_launches
    assert service.get(job.id).state == "queued"
    service.launcher.status = ask
    assert service.get(job.id).state == "queued"  # that launch is recent
    time.sleep(0.4)
    assert service.get(job.id).state == "failed"  # overdue too, and nothing written since it was judged


def test_a_copy_read_before_a_resume_does_not_fail_the_new_attempt(service):
    """GET /jobs reads a page once, then asks about each job in turn. A job failed and resumed (its
    new driver even started) while the listing worked through the jobs before it was failed again by
    the page's old copy, with the old attempt's end; the end now applies to its own submission only."""
    job = _submit(service, "relisted")
    service.registry.transition(job.id, ["queued"], "running", driver_pid=111)
    service.launcher.status_of[job.submission_id] = DriverStatus("FAILED", True, "driver exit code 1")
    page_copy = service.registry.get(job.id)  # the listing's read
    assert service.get(job.id).state == "failed"  # another request reconciles it
    resumed = service.resume(job.id)
    assert service.registry.transition(job.id, ["queued"], "running", where={"submission_id": resumed.submission_id},
                                       driver_pid=222)  # what attempt 2's driver does
    after = service.refresh(page_copy)
    assert (after.state, after.submission_id, after.driver_pid, after.error) == \
        ("running", resumed.submission_id, 222, None)


def test_a_launch_failure_fails_only_its_own_attempt(service):
    """A submission that fails after a cancel and a resume put a newer attempt in the job's place
    leaves that attempt queued."""
    job = _submit(service, "slow-launch")
    service.cancel(job.id)

    def submit_that_fails_once_the_job_moved_on(job_id, submission_id, *, resume, name):
        if submission_id.endswith("-2"):  # attempt 2's own launch fails while attempt 3 takes its place
            service.launcher.submit = ScriptedLauncher.submit.__get__(service.launcher)
            service.cancel(job_id)
            service.resume(job_id)
            raise LaunchError("timed out")
        ScriptedLauncher.submit(service.launcher, job_id, submission_id, resume=resume, name=name)

    service.launcher.submit = submit_that_fails_once_the_job_moved_on
    with pytest.raises(LaunchError):
        service.resume(job.id)
    now = service.registry.get(job.id)
    assert (now.state, now.submission_id, now.error) == ("queued", f"qsgrpo-slow-launch-{job.id}-3", None)


def test_a_cancel_and_resume_before_a_resumes_launch_give_one_driver_per_attempt(service):
    """Resume A re-queues the job; before A starts its driver, a cancel and resume B arrive. A and B
    each launched attempt 2: two drivers under one submission id, training into one out_dir. The
    requeue now claims the attempt in the same step: A's is attempt 2, which the cancel ends before
    its driver starts (that driver finds the job no longer its own and runs nothing), and B's is
    attempt 3."""
    job = _submit(service, "raced")
    service.cancel(job.id)
    transition = service.registry.transition
    raced = []

    def requeue_then_let_others_in(job_id, from_states, to_state, **kwargs):
        done = transition(job_id, from_states, to_state, **kwargs)
        if is_requeue(from_states, to_state) and not raced:
            raced.append(True)
            assert service.cancel(job_id).state == "cancelled"  # queued, driver not started: at once
            service.resume(job_id)  # B, all of it, before A goes on
        return done

    service.registry.transition = requeue_then_let_others_in
    service.resume(job.id)  # A
    service.registry.transition = transition
    sid = [f"qsgrpo-raced-{job.id}-{attempt}" for attempt in (1, 2, 3)]
    assert raced and [s for _, s, _ in service.launcher.submitted] == [sid[0], sid[2], sid[1]]
    assert service.launcher.stopped == [sid[0], sid[1]]  # the two cancels, each of the attempt it met
    now = service.registry.get(job.id)
    assert (now.state, now.submission_id, now.attempts, now.cancel_requested) == ("queued", sid[2], 3, False)
    # what each driver does first (services/driver.py): only attempt 3's may run the job
    assert not service.registry.transition(job.id, ["queued"], "running", where={"submission_id": sid[1]})
    assert service.registry.transition(job.id, ["queued"], "running", where={"submission_id": sid[2]})


def test_a_listings_copy_from_before_a_cancel_ends_the_job_cancelled_not_failed(service):
    """GET /jobs reads its page, then asks about each job in turn. A force cancel in between stops a
    job's driver; the page's copy, without the cancel flag, ended the job `failed`. The flag is now
    read in the same step as the end."""
    job = _submit(service, "flagged")
    service.registry.transition(job.id, ["queued"], "running", driver_pid=111)
    page_copy = service.registry.get(job.id)
    service.cancel(job.id, force=True)  # the driver is stopped (and dies before it records its end)
    assert service.launcher.stopped == [job.submission_id]
    after = service.refresh(page_copy)
    assert (after.state, after.error, after.cancel_requested) == ("cancelled", None, True)


def test_a_cancel_whose_job_ended_after_its_read_is_a_conflict_and_leaves_no_flag(service):
    """Found by review: cancel read the job running; its driver recorded `succeeded` before the flag
    was written, and the unchecked write gave a finished job the flag and the client a 200."""
    job = _submit(service, "just-done")
    service.registry.transition(job.id, ["queued"], "running", driver_pid=111)
    get = service.registry.get

    def driver_finishes_after_the_read(job_id):
        record = get(job_id)
        if record.state == "running":
            service.registry.transition(job_id, ["running"], "succeeded")
        return record

    service.registry.get = driver_finishes_after_the_read
    with pytest.raises(JobConflict, match=f"job {job.id} is already succeeded"):
        service.cancel(job.id)
    service.registry.get = get
    after = service.get(job.id)
    assert (after.state, after.cancel_requested, service.launcher.stopped) == ("succeeded", False, [])


def test_a_force_cancel_stops_the_attempt_it_flags_not_the_one_it_read(service):
    """Cancel reads attempt 1 running; before it acts, attempt 1 fails and a resume starts attempt 2.
    The cancel stopped attempt 1's (gone) driver and left attempt 2 to the flag alone."""
    job = _submit(service, "moved-on")
    service.registry.transition(job.id, ["queued"], "running", driver_pid=111)
    request_cancel = service.registry.request_cancel

    def attempt_2_runs_first(job_id):
        service.registry.transition(job_id, ["running"], "failed", error="driver exit code 1")
        second = service.resume(job_id)
        service.registry.transition(job_id, ["queued"], "running", where={"submission_id": second.submission_id},
                                    driver_pid=222)
        return request_cancel(job_id)

    service.registry.request_cancel = attempt_2_runs_first
    service.cancel(job.id, force=True)
    assert service.launcher.stopped == [f"qsgrpo-moved-on-{job.id}-2"]


def test_a_cancel_whose_attempt_ended_before_it_acted_leaves_the_next_attempt_alone(service):
    """Cancel flags running attempt 1; its driver sees the flag and ends `cancelled`; a resume (which
    clears the flag) starts attempt 2; only then does the cancel act. It force-stopped attempt 2,
    which no cancel had reached, and the job ended `failed`. A cancel now acts only while its flag
    stands."""
    job = _submit(service, "overtaken")
    service.registry.transition(job.id, ["queued"], "running", driver_pid=111)
    request_cancel = service.registry.request_cancel

    def flag_then_attempt_1_ends_and_2_starts(job_id):
        raised = request_cancel(job_id)
        service.registry.transition(job_id, ["running"], "cancelled")  # attempt 1's driver, on the flag
        second = service.resume(job_id)
        service.registry.transition(job_id, ["queued"], "running", where={"submission_id": second.submission_id},
                                    driver_pid=222)
        return raised

    service.registry.request_cancel = flag_then_attempt_1_ends_and_2_starts
    after = service.cancel(job.id, force=True)
    assert service.launcher.stopped == []
    assert (after.state, after.submission_id, after.cancel_requested) == ("running", f"qsgrpo-overtaken-{job.id}-2", False)


def test_a_resume_that_read_the_job_before_another_resume_ran_is_refused_not_left_queued(service):
    """Resume A reads the failed job (attempt 1); resume B runs whole meanwhile and its launch fails
    (attempt 2, failed again). A's requeue then took the job for an attempt it could not claim: the
    job sat queued with nothing launched until the queued grace failed it as never submitted. The
    requeue now holds only from the attempt A read: A is a conflict, the job stays failed and
    resumable."""
    job = _submit(service, "stale")
    service.registry.transition(job.id, ["queued"], "failed", error="driver exit code 1")
    transition = service.registry.transition
    raced = []

    def b_runs_before_a_requeues(job_id, from_states, to_state, **kwargs):
        if is_requeue(from_states, to_state) and not raced:
            raced.append(True)
            service.launcher.fail_next = True
            with pytest.raises(LaunchError):
                service.resume(job_id)  # B
        return transition(job_id, from_states, to_state, **kwargs)

    service.registry.transition = b_runs_before_a_requeues
    with pytest.raises(JobConflict, match="changed state; try again"):
        service.resume(job.id)  # A
    service.registry.transition = transition
    now = service.registry.get(job.id)
    assert raced and (now.state, now.attempts, now.error) == ("failed", 2, "cluster full")
    assert service.resume(job.id).submission_id == f"qsgrpo-stale-{job.id}-3"


def test_a_job_cancelled_before_its_first_launch_is_not_launched(service):
    """A cancel between the job's registration and its launch record leaves it cancelled, and no
    driver is started for it."""
    create = service.registry.create

    def create_then_cancel(*args, **kwargs):
        record = create(*args, **kwargs)
        assert service.cancel(record.id).state == "cancelled"
        return record

    service.registry.create = create_then_cancel
    job = _submit(service, "early-cancel")
    assert (job.state, job.submission_id, service.launcher.submitted) == ("cancelled", None, [])


def test_an_error_is_recorded_with_its_frames_even_when_its_message_is_long_or_its_str_raises():
    """The message came first and the traceback's last line repeats it, so a 5,000-character message
    left no stack frame in the stored error; an exception whose __str__ raised recorded nothing."""
    from services.driver import HEAD_CHARS, error_text
    from services.registry import MAX_ERROR_CHARS

    def deep():
        raise ValueError("x" * 5000)

    try:
        deep()
    except ValueError as exc:
        text = error_text(exc)
    assert len(text) <= MAX_ERROR_CHARS and text.startswith("ValueError: xxx") and len(text.split("\n")[0]) == HEAD_CHARS
    assert 'in deep' in text and "File " in text

    class Unprintable(Exception):
        def __str__(self):
            raise RuntimeError("no str")

    try:
        raise Unprintable()
    except Unprintable as exc:
        text = error_text(exc)
    assert "Unprintable" in text.split("\n")[0]


def test_a_driver_records_its_result_through_a_redis_outage_longer_than_the_registrys_retries(redis_launcher):
    """The registry retries for about 7 s; a run that ended while Redis was down for longer exited
    without its result, and the service then failed the job with its summary lost. (Here the
    registry retries for 0.15 s, and the outage lasts 2 s.)"""
    import threading

    from services.driver import run_job

    server = redis_launcher()
    registry = JobRegistry.from_url(server.url, prefix="outage", retries=2, backoff_s=0.05)
    job = JobService(registry, ScriptedLauncher()).submit(JobConfig(name="outage", iterations=1, out_dir="/data/o"), "o1")
    restarted = threading.Timer(2.0, server.start)

    def train(config, *, resume, on_iteration, should_stop):
        on_iteration(1, {"reward_mean": 0.5})
        server.kill()  # AOF: the record so far survives
        restarted.start()
        return {"state": "succeeded", "steps": 1}

    try:
        assert run_job(registry, job.id, train, resume=False, redis_url=server.url, submission_id=job.submission_id) == 0
    finally:
        restarted.join()
    done = registry.get(job.id)
    assert (done.state, done.summary, done.step) == ("succeeded", {"state": "succeeded", "steps": 1}, 1)
    registry.close()


def test_a_driver_that_cannot_start_its_job_records_why(service, redis_server):
    """A training entry that does not import (or a stored config that no longer validates, or
    ray.init) failed before the driver's recording began: the job stayed queued, and the service
    later failed it with only the driver's exit code."""
    from services.driver import main
    from services.settings import Settings

    job = _submit(service, "no-entry")
    settings = Settings(redis_url=redis_server, redis_prefix=service.registry._prefix,
                        training_entry="no_such_module:run_training")
    assert main(["--job-id", job.id, "--submission-id", "an-older-one"], settings=settings) == 1
    assert service.registry.get(job.id).state == "queued"  # another submission's driver changes nothing
    assert main(["--job-id", job.id, "--submission-id", job.submission_id], settings=settings) == 1
    failed = service.registry.get(job.id)
    assert failed.state == "failed" and failed.error.startswith("ModuleNotFoundError: No module named 'no_such_module'")


def test_the_services_own_error_is_cut_to_the_registrys_limit(service):
    """Ray's message for a failed entrypoint carries up to 20,000 characters of its log."""
    from services.registry import MAX_ERROR_CHARS

    job = _submit(service, "chatty")
    service.registry.transition(job.id, ["queued"], "running")
    service.launcher.status_of[job.submission_id] = DriverStatus("FAILED", True, "log line\n" * 2500)
    failed = service.get(job.id)
    assert failed.state == "failed" and len(failed.error) == MAX_ERROR_CHARS


def _cancel_lands_before(monkeypatch, nth_end: int) -> None:
    """A cancel request reaches the registry just before the `nth_end` write (1 = the first) that ends
    a job, a transition to `failed` or `cancelled`, by any JobRegistry (the driver's `main` opens its own)."""
    transition, ends = JobRegistry.transition, []

    def racing(self, job_id, from_states, to_state, **kwargs):
        if to_state in ("failed", "cancelled"):
            ends.append(to_state)
            if len(ends) == nth_end:
                self.request_cancel(job_id)
        return transition(self, job_id, from_states, to_state, **kwargs)

    monkeypatch.setattr(JobRegistry, "transition", racing)


@pytest.mark.parametrize("nth_end", [1, 2])
def test_a_cancel_that_lands_as_a_driver_records_its_failure_ends_the_job_cancelled(service, redis_server,
                                                                                   monkeypatch, nth_end):
    """The driver's failure path read the cancel flag and then wrote `failed`: a cancel (POST
    /jobs/{id}/cancel, or a force cancel whose stop is what made training raise) that landed between
    the read and the write ended the job `failed`, though a cancel had been asked for. The flag is now
    read in the same step as each write, as the service's own end does (`JobService._end`); nth_end = 2
    lands the cancel between the first two tries."""
    from services.driver import run_job

    job = _submit(service, f"race-{nth_end}")

    def train(config, *, resume, on_iteration, should_stop):
        on_iteration(1, {"reward": 0.5})
        raise RuntimeError("stopped mid-iteration")

    _cancel_lands_before(monkeypatch, nth_end)
    code = run_job(service.registry, job.id, train, resume=False, redis_url=redis_server,
                   submission_id=job.submission_id)
    now = service.registry.get(job.id)
    assert (code, now.state, now.cancel_requested, now.error) == (0, "cancelled", True, None)


def test_a_driver_that_cannot_start_a_job_being_cancelled_ends_it_cancelled(service, redis_server, monkeypatch):
    """The same race before the job runs: a queued job's cancel raises the flag and then ends the job;
    the driver's could-not-start failure in between ended it `failed`."""
    from services.driver import main
    from services.settings import Settings

    job = _submit(service, "race-start")
    settings = Settings(redis_url=redis_server, redis_prefix=service.registry._prefix,
                        training_entry="no_such_module:run_training")
    _cancel_lands_before(monkeypatch, 1)
    assert main(["--job-id", job.id, "--submission-id", job.submission_id], settings=settings) == 1
    now = service.registry.get(job.id)
    assert (now.state, now.cancel_requested, now.error) == ("cancelled", True, None)


def test_a_launch_that_fails_as_a_cancel_lands_ends_the_job_cancelled(service, monkeypatch):
    """The same race where the service records a failed launch (found by a review of the driver's fix)."""
    service.launcher.fail_next = True
    _cancel_lands_before(monkeypatch, 1)
    with pytest.raises(LaunchError):
        _submit(service, "race-launch")
    [job] = service.registry.list()
    assert (job.state, job.cancel_requested, job.error) == ("cancelled", True, None)


@pytest.mark.parametrize("ending, code", [("cancelled", 0), ("failed", 1), ("succeeded", 0)])
def test_a_driver_whose_end_write_landed_but_whose_reply_was_lost_knows_its_own_write(
        service, redis_server, monkeypatch, caplog, ending, code):
    """`persist` tried a lost-reply end write again as a new write, which then found the job ended, by
    the first: the driver logged that it had recorded nothing and exited 1 for a job it had ended
    `cancelled` (found by review, session 31). The tries now share one op id, which the registry's
    script knows for its own."""
    import logging

    import redis

    from services.driver import run_job

    job = _submit(service, f"lost-{ending}")
    method = "transition" if ending == "succeeded" else "end_unsuccessful"
    real, calls = getattr(JobRegistry, method), []

    def reply_lost(self, job_id, from_states, *args, **kwargs):
        result = real(self, job_id, from_states, *args, **kwargs)
        if from_states == ["running"]:  # the end write, not the start
            calls.append(result)
            if len(calls) == 1:
                raise redis.exceptions.ConnectionError("connection reset (reply lost)")
        return result

    monkeypatch.setattr(JobRegistry, method, reply_lost)

    def train(config, *, resume, on_iteration, should_stop):
        if ending == "cancelled":
            service.registry.request_cancel(job.id)
        if ending != "succeeded":
            raise RuntimeError("stopped")
        return {"state": "succeeded"}

    with caplog.at_level(logging.WARNING, logger="services.driver"):
        assert run_job(service.registry, job.id, train, resume=False, redis_url=redis_server,
                       submission_id=job.submission_id) == code
    assert len(calls) == 2 and calls[1] == calls[0] and calls[0] in (ending, True)  # the retry saw its own write
    assert not [r for r in caplog.records if "recorded no failure" in r.message or "not recorded" in r.message]
    assert service.registry.get(job.id).state == ending


def test_a_stored_config_that_no_longer_validates_is_recorded_as_the_failure(service, redis_server):
    """A job stored by an older version whose config this one refuses: the driver records the
    validation error as the job's failure (not a crash that leaves it queued)."""
    from services.driver import main
    from services.settings import Settings

    job = _submit(service, "stale")
    service.registry.update(job.id, config={"no_such_field": 1})
    settings = Settings(redis_url=redis_server, redis_prefix=service.registry._prefix,
                        training_entry="tests.services.fake_training:run_training")
    assert main(["--job-id", job.id, "--submission-id", job.submission_id], settings=settings) == 1
    failed = service.registry.get(job.id)
    assert failed.state == "failed" and "ValidationError" in failed.error.split("\n")[0], failed.error
