"""The job driver: `python -m services.driver --job-id ID [--submission-id SID] [--resume]`, one
process per job.

It reads the job's config from the registry, marks the job `running` (only if it is still
`queued`, and, given `--submission-id`, still the registry's current submission: a job cancelled
before its driver started is left alone, and so is the driver of an earlier attempt that starts
late, after a cancel that could not stop it and a resume), and calls the training entry
(`QSGRPO_TRAINING_ENTRY`, default `qsgrpo.run:run_training`) with callbacks that
- `on_iteration(step, metrics)`: append the metrics to the registry and set one Ray Gauge per
  metric (`qsgrpo_<name>`, tagged with the job id and name; exported as `ray_qsgrpo_<name>` by the
  Ray metrics agent for the dashboard's Prometheus/Grafana), when running under Ray;
- `should_stop()`: read the job's cancel flag, so a cancel stops the loop between iterations;
- `on_resume(step)`, passed only to an entry that takes it (`qsgrpo.run:run_training` does): a
  resumed run calls it with the checkpoint step it continues from, before its first iteration, and
  the registry's series drops the later steps, which the interrupted attempt's work after that
  checkpoint had recorded (also if the resumed run stops before recording one; an entry without it
  gets the same drop at its first recorded step).
It then records `succeeded` (with the loop's summary), `cancelled`, or `failed` with the error,
and (under Ray) waits 1.5 metrics export intervals so the last values reach the dashboard, whatever
the end (a failed or cancelled job's last iterations are what its dashboard is looked at for),
unless a force-cancel's SIGKILL comes first (Ray's `stop_job` sends it `RAY_JOB_STOP_WAIT_TIME_S`
after the SIGTERM, 3 s by default, where the wait is 15 s: the end state is recorded before it).
SIGTERM (Ray's `stop_job`, `docker stop`) becomes SystemExit, so a stopped driver still records
`cancelled` (if a cancel was asked for) or `failed`. The end (and a failure before the job runs: a
stored config that no longer validates, a training entry that does not import, `ray.init`) is
recorded through a Redis outage of up to `END_RECORD_S` (10 min); the callbacks' registry calls,
like the Redis buffer's, ride out one of up to `buffer.outage_s` (60 s by default), so a restart
of the service's Redis does not fail a training job. A job's Redis buffer uses the service's
Redis: `buffer.url` is filled in from `QSGRPO_REDIS_URL` here, never taken from the body.
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import logging
import math
import os
import re
import signal
import sys
import time
import traceback
import uuid
from contextlib import contextmanager
from typing import Any, Callable, Iterator, TypeVar

import redis

from qsgrpo.config import JobConfig
from qsgrpo.jsondata import jsonable
from services.registry import MAX_ERROR_CHARS, JobRecord, JobRegistry
from services.settings import Settings, get_settings

log = logging.getLogger("services.driver")
TrainFn = Callable[..., dict]


def load_entry(entry: str) -> TrainFn:
    """The function named by `module:function` (operator configuration, never a job field)."""
    module_name, _, attr = entry.partition(":")
    return getattr(importlib.import_module(module_name), attr)


class RayMetrics:
    """One `ray.util.metrics.Gauge` per metric name, created on first use, tagged with the job. A
    Gauge cannot be unset, and Ray keeps exporting its last value: a metric an iteration does not
    report (an update whose steps were all skipped reports no loss or KL) or reports as non-finite
    (stored as null) is set to NaN, which Ray's agent does not export: a gap in Prometheus, as on the
    job page (found by review: the previous iteration's loss and KL were exported as current)."""

    def __init__(self, job_id: str, job_name: str):
        from ray.util.metrics import Gauge

        self._gauge_cls = Gauge
        self._tags = {"job_id": job_id, "job_name": job_name}
        self._gauges: dict[str, Any] = {}

    def emit(self, step: int, metrics: dict[str, Any]) -> None:
        reported = set()
        for name, value in {"step": step, **metrics}.items():
            if isinstance(value, bool) or not (value is None or isinstance(value, (int, float))):
                continue  # not a number (a list, a text): no gauge
            key = "qsgrpo_" + re.sub(r"[^A-Za-z0-9_]", "_", name)
            if key not in self._gauges:
                self._gauges[key] = self._gauge_cls(key, description=f"QS-GRPO {name} per iteration",
                                                    tag_keys=tuple(self._tags))
            self._gauges[key].set(float(value) if value is not None and math.isfinite(value) else math.nan,
                                  tags=self._tags)
            reported.add(key)
        for key in self._gauges.keys() - reported:
            self._gauges[key].set(math.nan, tags=self._tags)

    def flush(self) -> None:
        """Wait 1.5 export intervals (Ray exports gauges every `metrics_report_interval_ms`, at least
        1 s) so the last iteration's values leave this process before it exits."""
        import ray

        try:
            interval_s = max(ray._config.metrics_report_interval_ms(), 1000) / 1000
        except Exception:  # private API: fall back to Ray's default interval
            interval_s = 10.0
        time.sleep(1.5 * interval_s)


def connect_ray_metrics(job_id: str, job_name: str) -> RayMetrics | None:
    """Join the Ray cluster this driver was submitted to (RAY_ADDRESS is set by Ray job submission)."""
    if not os.environ.get("RAY_ADDRESS"):
        return None
    import ray

    if not ray.is_initialized():
        # One namespace per job: actors named after the job (services/ray_backend.py) never collide.
        ray.init(address=os.environ["RAY_ADDRESS"], namespace=f"qsgrpo-{job_id}", log_to_driver=False)
    return RayMetrics(job_id, job_name)


@contextmanager
def sigterm_as_exit() -> Iterator[None]:
    """SIGTERM raises SystemExit in the main thread for the duration (installed after ray.init,
    whose worker otherwise handles SIGTERM itself)."""
    def handler(signum, frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def job_config(stored: dict[str, Any], redis_url: str) -> JobConfig:
    config = JobConfig.model_validate(stored)
    if config.buffer.backend == "redis":
        config = config.model_copy(update={"buffer": config.buffer.model_copy(update={"url": redis_url})})
    return config


HEAD_CHARS = 2000  # of an error's message, so that the traceback's tail keeps room in MAX_ERROR_CHARS


def error_text(exc: BaseException) -> str:
    """`Type: message` (cut to HEAD_CHARS), then as much of the traceback's end as fits, stack frames
    first (the traceback's own last line repeats the message). Never raises: a message whose
    `__str__` fails is named by its type alone."""
    try:
        head = traceback.format_exception_only(exc)[-1].strip()
    except Exception:  # noqa: BLE001 - the error's own __str__ may raise
        head = f"{type(exc).__name__}: <message unavailable>"
    head = head[:HEAD_CHARS]
    try:
        frames = "".join(traceback.format_exception(exc)[:-1])  # the stack, without the message line
    except Exception:  # noqa: BLE001
        frames = ""
    return (head + "\n" + frames[-(MAX_ERROR_CHARS - len(head) - 1):])[:MAX_ERROR_CHARS]


END_RECORD_S = 600.0  # how long a driver keeps trying to record its job's end through a Redis outage
T = TypeVar("T")


def persist(what: str, call: Callable[[], T], budget_s: float = END_RECORD_S) -> T:
    """`call()` (a registry read or write), retried through a Redis outage for `budget_s` on top of the
    registry's own few seconds of retries: a driver that exits without recording its end leaves the
    service only "driver ended without recording a result", the summary or the error lost."""
    deadline, delay = time.monotonic() + budget_s, 1.0
    while True:
        try:
            return call()
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as exc:
            if time.monotonic() + delay > deadline:
                raise
            log.warning("could not record %s (%s); trying again in %.0f s", what, exc, delay)
            time.sleep(delay)
            delay = min(2 * delay, 10.0)


def run_job(registry: JobRegistry, job_id: str, train: TrainFn, *, resume: bool, redis_url: str,
            metrics_sink: RayMetrics | None = None, submission_id: str | None = None) -> int:
    """Run job `job_id` to a recorded end state; returns the process exit code. With `submission_id`,
    only while the registry names that submission (module docstring)."""
    record = registry.get(job_id)
    config = job_config(record.config, redis_url)
    where = {"submission_id": submission_id} if submission_id is not None else None
    if not registry.transition(job_id, ["queued"], "running", where=where, started_at=time.time(),
                               driver_pid=os.getpid()):
        now = registry.get(job_id)
        log.warning("job %s is %s with submission %s; this driver (submission %s) is not starting", job_id,
                    now.state, now.submission_id, submission_id)
        return 0

    recorded: list[int] = []

    def riding_out(what: str, call: Callable[[], T]) -> T:
        """A registry call while the job trains, through a Redis outage of up to `buffer.outage_s`
        (the buffer's calls wait as long): a restart of the service's Redis no longer fails the job."""
        return persist(what, call, budget_s=config.buffer.outage_s)

    def replaced(now: JobRecord) -> bool:
        """Whether the job has moved on to another submission (the service gave up on this driver and
        resumed the job): this driver then records nothing more and stops at the next iteration."""
        return submission_id is not None and now.submission_id != submission_id

    def on_iteration(step: int, metrics: dict[str, Any]) -> None:
        if replaced(riding_out("the job", lambda: registry.get(job_id))):
            log.warning("job %s is no longer submission %s's; step %d is not recorded", job_id, submission_id, step)
            return
        # The first step this driver records drops any later ones: a resume redoes them from its checkpoint.
        drop_later = not recorded
        riding_out(f"step {step}", lambda: registry.record_iteration(job_id, step, metrics, drop_later=drop_later))
        recorded.append(step)
        if metrics_sink is not None:
            try:
                metrics_sink.emit(step, jsonable(metrics))
            except Exception:  # monitoring must never stop training
                log.exception("Ray metrics emit failed at step %d", step)

    def should_stop() -> bool:
        now = riding_out("the job", lambda: registry.get(job_id))  # one read for the flag and the submission
        return now.cancel_requested or replaced(now)

    callbacks: dict[str, Callable] = {"on_iteration": on_iteration, "should_stop": should_stop}
    if takes_keyword(train, "on_resume"):
        callbacks["on_resume"] = lambda step: riding_out("the resume", lambda: registry.drop_steps_after(job_id, step))
    try:
        return _train_and_record(registry, job_id, train, config, resume, callbacks, where)
    finally:
        if metrics_sink is not None and recorded:
            metrics_sink.flush()


def takes_keyword(fn: Callable, name: str) -> bool:
    """Whether `fn` accepts keyword argument `name` (by name or through **kwargs)."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # no signature to read: pass only the contract's own callbacks
        return False
    return any(p.name == name and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) or p.kind == p.VAR_KEYWORD
               for p in params)


def _train_and_record(registry: JobRegistry, job_id: str, train: TrainFn, config: JobConfig, resume: bool,
                      callbacks: dict[str, Callable], where: dict | None = None) -> int:
    """`train`, then its end state in the registry, only while the job holds `where` (this driver's
    submission: an attempt the service has given up on and replaced must not end its successor); the
    exit code."""
    try:
        with sigterm_as_exit():
            summary = train(config, resume=resume, **callbacks)
    except BaseException as exc:  # noqa: BLE001 - every way out is recorded, SystemExit included
        log.error("job %s failed:\n%s", job_id, traceback.format_exc())
        error, op = error_text(exc), uuid.uuid4().hex  # one op for persist's tries: a lost reply's write is ours
        ended = persist("the end", lambda: registry.end_unsuccessful(job_id, ["running"], error, where=where, op=op,
                                                                     finished_at=time.time()))
        if ended is None:
            now = persist("the job", lambda: registry.get(job_id))
            log.warning("job %s is %s (submission %s); this driver (%s) recorded no failure over it", job_id,
                        now.state, now.submission_id, where)
        return 0 if ended == "cancelled" else 1
    summary = jsonable(dict(summary or {}))
    state = "cancelled" if summary.get("state") == "cancelled" else "succeeded"
    op = uuid.uuid4().hex
    if not persist("the result", lambda: registry.transition(job_id, ["running"], state, where=where, op=op,
                                                             summary=summary, finished_at=time.time())):
        log.warning("job %s is no longer this driver's (%s); its result is not recorded", job_id, where)
    return 0


def main(argv: list[str] | None = None, settings: Settings | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.driver", description=__doc__.splitlines()[0])
    parser.add_argument("--job-id", required=True, help="Registry id of the job to run.")
    parser.add_argument("--submission-id", help="Start only while the registry names this submission.")
    parser.add_argument("--resume", action="store_true", help="Continue from the last checkpoint.")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = settings or get_settings()
    registry = JobRegistry.from_url(settings.redis_url, settings.redis_prefix)
    record = registry.get(args.job_id)
    try:  # what can fail before the job runs: a stored config that no longer validates, the entry, Ray
        job_config(record.config, settings.redis_url)
        train = load_entry(settings.training_entry)
        sink = connect_ray_metrics(record.id, record.name)
    except Exception as exc:
        # Recorded here, as a failure of this submission only: otherwise the job stayed queued until
        # the service failed it with no more than the driver's exit code.
        log.error("job %s could not start:\n%s", record.id, traceback.format_exc())
        where = {"submission_id": args.submission_id} if args.submission_id is not None else None
        error, op = error_text(exc), uuid.uuid4().hex
        persist("the failure", lambda: registry.end_unsuccessful(record.id, ["queued"], error, where=where, op=op,
                                                                 finished_at=time.time()))
        return 1
    return run_job(registry, args.job_id, train, resume=args.resume, redis_url=settings.redis_url,
                   metrics_sink=sink, submission_id=args.submission_id)


if __name__ == "__main__":
    sys.exit(main())
