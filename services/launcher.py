"""Starting, stopping, cancelling and resuming jobs: each job runs as its own driver process.

`JobService` is what the routes delegate to. It owns the job lifecycle rules:
- submit: the registry gets a `queued` record, then a launcher starts `python -m services.driver
  --job-id ID --submission-id SID` (the driver marks the job `running` itself, only while SID is
  the job's current submission); a failed submission marks it `failed`.
- cancel: sets the registry's cancel flag, which the driver polls between iterations (the loop
  then returns early and the driver marks `cancelled`). A job still `queued` is stopped and marked
  `cancelled` at once; `force=True` also stops a running driver (SIGTERM; the driver records it).
- resume: a `failed` or `cancelled` job is re-queued and re-submitted with `--resume`, which
  continues from the last checkpoint in its `out_dir`; each submission gets a fresh, readable id
  `qsgrpo-<name>-<job id>-<attempt>`. The requeue claims the next attempt in the same step, only
  from the attempt the resume read: two resumes that race get one attempt between them (the other
  is a conflict), and a cancel before the driver starts leaves that driver nothing to run.
- delete: a finished job (`succeeded`, `failed` or `cancelled`, and its driver exited) loses its
  record, metrics series and listing entry, its claim on its out_dir (which a new job may then name,
  once it holds no run), its share of its toy build's claim and its high-quality buffer in Redis,
  in one registry step that checks the state again (a resume that came first wins: a conflict);
  then the buffer's offer tokens go, and the launcher forgets every attempt's submission (Ray
  deletes its job records). Files on disk stay: the out_dir, the toy build and the drivers' logs.
- list: jobs newest first, each refreshed (below); filtered by state, the filter sees the refreshed
  state and the offset counts matching jobs only (the registry is read a page at a time, each page
  from where the last ended, so jobs created or deleted meanwhile shift nothing); a job deleted
  while the listing reads it is left out.
- logs: the tail of an attempt's driver log, from the launcher (Ray's job log, or the subprocess
  launcher's file); NoLogs (404) where there is none, ClusterUnavailable (503) where Ray cannot tell.
- refresh: a job the registry calls active whose driver the launcher reports finished (killed,
  crashed before recording a result) is marked `failed` (or `cancelled` if a cancel was asked for),
  so a dead driver never leaves a job `running` forever. So is a `running` job whose submission
  the cluster has no record of (`UNKNOWN`: a restarted Ray head forgets its jobs, and the drivers
  ran on it). A `queued` job in that state, or one with no submission recorded at all (the API
  stopped between registering it and launching it), may have its submission on its way from
  another API process, but not for longer than a launch takes: it is failed once its last launch
  (the record's `updated_at`) is `queued_grace_s` old (QSGRPO_QUEUED_GRACE_S, longer than a Ray
  submission's time limit), and only if nothing has written the record since it was judged. Before,
  a driver that died with the API before recording its pid left its job queued for good.

Launchers (the `Launcher` protocol): `RayJobLauncher` (default) submits through Ray job submission
to the cluster's dashboard address; `SubprocessLauncher` runs the driver as a local process where
no Ray cluster exists. A driver runs in a session of its own and outlives an API restart; the
restarted API finds it by the pid the driver recorded (`driver_pid`), so a driver that died
meanwhile fails its job (`UNKNOWN`) and one still running can be force-stopped. A driver that has
not recorded its pid yet (still starting) it finds by its command line (`find_driver`). The driver's
environment carries the registry URL, prefix, data root and training entry, never the API token.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Collection, Iterable, Iterator, Protocol

from buffer.redis_buffer import namespace_key, offer_token_prefix
from qsgrpo.config import JobConfig
from services.registry import (ACTIVE_STATES, MAX_ERROR_CHARS, TERMINAL_STATES, JobNotFound, JobRecord,
                               JobRegistry)
from services.settings import Settings

PROJECT_ROOT = Path(__file__).resolve().parents[1]
RESUMABLE_STATES = frozenset({"failed", "cancelled"})
LOG_TAIL_BYTES = 65_536  # of a driver log, unless a request asks for another tail
LIST_PAGE = 200  # records read at a time by a listing filtered by state
log = logging.getLogger(__name__)


class JobConflict(Exception):
    """The request does not fit the job's state (cancel a finished job, resume a running one)."""


class LaunchError(Exception):
    """The launcher could not start the job's driver. `job_id`: the job a submission registered before
    its launch failed (the job stays, `failed` and resumable), so that the 503 can name it."""

    def __init__(self, message: str, job_id: str | None = None):
        super().__init__(message)
        self.job_id = job_id


class NoLogs(LookupError):
    """No driver log for the attempt asked about (never launched, or unknown to the launcher)."""

    def __str__(self) -> str:
        return str(self.args[0])


class ClusterUnavailable(Exception):
    """The cluster did not answer a question about a submission (or answered with an error)."""


@dataclass(frozen=True)
class DriverStatus:
    state: str  # PENDING / RUNNING / SUCCEEDED / FAILED / STOPPED (Ray's job states), or UNKNOWN
    terminal: bool
    message: str = ""


UNKNOWN = "UNKNOWN"  # the cluster answered and has no record of the submission


class Launcher(Protocol):
    """`driver_pid`: the pid the job's driver recorded when it started (None before)."""

    def submit(self, job_id: str, submission_id: str, *, resume: bool, name: str) -> None: ...

    def stop(self, submission_id: str, driver_pid: int | None = None) -> None: ...

    def status(self, submission_id: str, driver_pid: int | None = None) -> DriverStatus | None:
        """The driver's state, or None where the launcher cannot tell."""

    def forget(self, submission_ids: list[str]) -> None:
        """Drop what the launcher keeps of these finished submissions (a deleted job's); never raises."""

    def logs(self, submission_id: str, tail_bytes: int) -> str:
        """The last `tail_bytes` of the submission's driver log, as UTF-8 text (a character the cut
        splits is replaced); NoLogs if there is none, ClusterUnavailable if the cluster cannot tell."""


def log_tail(data: bytes, tail_bytes: int) -> str:
    return data[-tail_bytes:].decode("utf-8", "replace")


def driver_command(job_id: str, submission_id: str, resume: bool) -> list[str]:
    return ["python", "-m", "services.driver", "--job-id", job_id, "--submission-id", submission_id,
            *(["--resume"] if resume else [])]


def driver_env(settings: Settings) -> dict[str, str]:
    """What the driver needs to find the registry, the data and its training function."""
    env = settings.to_env()
    keep = ("QSGRPO_REDIS_URL", "QSGRPO_REDIS_PREFIX", "QSGRPO_DATA_ROOT", "QSGRPO_TRAINING_ENTRY")
    pythonpath = os.pathsep.join(p for p in (str(PROJECT_ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**{k: env[k] for k in keep}, "PYTHONPATH": pythonpath}


def subprocess_env(env: dict[str, str]) -> dict[str, str]:
    """A local driver's environment: this process's, without the API token, plus `env`."""
    return {**{k: v for k, v in os.environ.items() if k != "QSGRPO_API_TOKEN"}, **env}


class RayTimeout(ClusterUnavailable):
    """The Ray dashboard did not answer a job-SDK call in time (or earlier calls still wait)."""


class RayJobLauncher:
    """Ray job submission: one Ray job per submission, entrypoint = the driver command.

    Ray's job SDK sets no timeout on its requests, and a dashboard that hangs instead of refusing (a
    stopped head, a partitioned network) would hold the API's worker threads: `status` is asked on
    every read of an active job, and stuck submissions and stops fill the same thread pool until
    `/healthz` stops answering. So every SDK call (building the client, submit, stop, status) runs
    on a daemon thread of its own (one that never blocks the process's exit) and gives up after
    `timeout_s`; while `calls` earlier calls are still stuck, a new one gives up at once. A status
    that gives up is "cannot tell" (None), a submission that gives up is a LaunchError (the job is
    marked failed, and its driver, should the submission still land, finds it not queued and does
    not start), and a stop that gives up is a RayTimeout for the caller to log. For `timeout_s`
    after a call gave up, `status` answers "cannot tell" without asking: a listing refreshes its
    active jobs one after another, and each asking a hung dashboard again made a page of N active
    jobs wait N timeouts (until the call slots ran out)."""

    def __init__(self, address: str, env: dict[str, str], timeout_s: float = 10.0, calls: int = 4):
        self._address = address
        self._env = env
        self._client = None
        self._timeout_s = timeout_s
        self._slots = threading.BoundedSemaphore(calls)
        self._gave_up_at: float | None = None  # monotonic time of the last call that gave up

    def _jobs(self):
        # The client contacts the cluster when built; build it on first use (Ray may start later).
        # Read once: a failed call elsewhere may reset `_client` to None meanwhile.
        client = self._client
        if client is None:
            from ray.job_submission import JobSubmissionClient

            client = self._client = JobSubmissionClient(self._address)
        return client

    def _call(self, what: str, fn):
        """`fn()` under the time limit (class docstring): its result, or its exception raised here."""
        if not self._slots.acquire(blocking=False):
            raise RayTimeout(f"{what}: every call to the Ray dashboard at {self._address} is still waiting")
        answer: dict = {}
        answered = threading.Event()

        def run() -> None:
            try:
                answer["value"] = fn()
            except Exception as exc:
                answer["error"] = exc
            finally:
                self._slots.release()
                answered.set()

        threading.Thread(target=run, name="ray-job-sdk", daemon=True).start()
        if not answered.wait(self._timeout_s):
            self._gave_up_at = time.monotonic()
            raise RayTimeout(f"{what}: the Ray dashboard at {self._address} did not answer in {self._timeout_s:g} s")
        if "error" in answer:
            raise answer["error"]
        return answer.get("value")

    def submit(self, job_id: str, submission_id: str, *, resume: bool, name: str) -> None:
        try:
            self._call(f"submit {submission_id}", lambda: self._jobs().submit_job(
                entrypoint=" ".join(driver_command(job_id, submission_id, resume)),
                submission_id=submission_id,
                runtime_env={"env_vars": self._env},
                metadata={"qsgrpo_job_id": job_id, "job_name": name, "resume": str(resume).lower()},
            ))
        except Exception as exc:  # connection refused, auth, duplicate id, no answer: all mean "not started"
            self._client = None
            raise LaunchError(f"Ray job submission to {self._address} failed: {exc}") from exc

    def stop(self, submission_id: str, driver_pid: int | None = None) -> None:  # the pid is a Ray node's
        self._call(f"stop {submission_id}", lambda: self._jobs().stop_job(submission_id))

    def _gave_up_lately(self) -> bool:
        """Whether a call gave up in the last `timeout_s` (class docstring)."""
        gave_up_at = self._gave_up_at
        return gave_up_at is not None and time.monotonic() - gave_up_at < self._timeout_s

    def status(self, submission_id: str, driver_pid: int | None = None) -> DriverStatus | None:
        if self._gave_up_lately():
            return None  # a call gave up moments ago: cannot tell, without waiting on the dashboard again
        try:
            info = self._call(f"status of {submission_id}", lambda: self._jobs().get_job_info(submission_id))
        except RayTimeout as exc:
            log.warning("Ray job status unavailable: %s", exc)
            return None
        except Exception as exc:
            if _no_record(exc):
                return DriverStatus(UNKNOWN, False, f"the Ray cluster at {self._address} has no record of "
                                                    f"submission {submission_id} (was its head restarted?)")
            log.warning("Ray job status for %s unavailable: %s", submission_id, exc)  # unreachable: cannot tell
            self._client = None
            return None
        return DriverStatus(str(info.status.value), info.status.is_terminal(), info.message or "")

    def forget(self, submission_ids: list[str]) -> None:
        """Delete the cluster's records of the submissions (Ray's `delete_job`; the dashboard then no
        longer lists them, and Ray keeps their logs on disk). One the cluster has no record of (never
        submitted, or lost with a restarted head) is skipped; any other refusal is logged, and a call
        that gives up ends the rest, as does one that gave up moments ago (as for `status`)."""
        for sid in submission_ids:
            if self._gave_up_lately():
                log.warning("Ray job records of %s left: the Ray dashboard at %s did not answer moments ago",
                            submission_ids, self._address)
                return
            try:
                self._call(f"delete {sid}", lambda sid=sid: self._jobs().delete_job(sid))
            except RayTimeout as exc:
                log.warning("Ray job records of %s left: %s", submission_ids, exc)
                return
            except Exception as exc:
                if not _no_record(exc):
                    log.warning("could not delete Ray job %s: %s", sid, exc)

    def logs(self, submission_id: str, tail_bytes: int) -> str:
        """Ray's log of the submission (`get_job_logs`: the whole log, cut here to its tail)."""
        try:
            text = self._call(f"logs of {submission_id}", lambda: self._jobs().get_job_logs(submission_id))
        except RayTimeout:
            raise
        except Exception as exc:
            if _no_record(exc):
                raise NoLogs(f"the Ray cluster at {self._address} has no record of submission {submission_id} "
                             "(was its head restarted?)") from None
            self._client = None
            raise ClusterUnavailable(f"logs of {submission_id} from the Ray dashboard at {self._address}: "
                                     f"{exc}") from exc
        return log_tail(text.encode("utf-8", "replace"), tail_bytes)


def _no_record(exc: Exception) -> bool:
    """Whether a job-SDK error is its "does not exist" (an HTTP 404 from the dashboard)."""
    return isinstance(exc, RuntimeError) and "status code 404" in str(exc)


def is_driver(pid: int) -> bool:
    """Whether `pid` is a live job driver (`services.driver`) on this machine; a zombie is not."""
    if Path("/proc/self").exists():
        try:
            return b"services.driver" in Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:  # gone
            return False
    try:  # no /proc (not Linux): liveness only
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def find_driver(submission_id: str) -> int | None:
    """The pid of a live job driver started for `submission_id` on this machine (by any API
    process), or None; always None without /proc. A zombie's command line is empty: not found."""
    proc_root = Path("/proc")
    if not proc_root.exists():
        return None
    wanted = submission_id.encode()
    for entry in proc_root.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if b"services.driver" in argv and any(a == b"--submission-id" and b == wanted for a, b in zip(argv, argv[1:])):
            return int(entry.name)
    return None


class SubprocessLauncher:
    """The driver as a child process of this one (no Ray); logs go to `log_dir/<submission>.log`."""

    def __init__(self, env: dict[str, str], log_dir: Path):
        self._env = env
        self._log_dir = log_dir
        self._procs: dict[str, subprocess.Popen] = {}

    def submit(self, job_id: str, submission_id: str, *, resume: bool, name: str) -> None:
        command = [sys.executable, *driver_command(job_id, submission_id, resume)[1:]]
        try:  # its log file too: one that cannot be made was a 500, the job left queued (found by review)
            self._log_dir.mkdir(parents=True, exist_ok=True)
            with open(self._log_dir / f"{submission_id}.log", "ab") as out:
                proc = subprocess.Popen(command, env=subprocess_env(self._env), cwd=PROJECT_ROOT,
                                        stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        except OSError as exc:
            raise LaunchError(f"could not start the driver: {exc}") from exc
        self._procs[submission_id] = proc
        # Reaped as soon as it exits: `status` polls only active jobs, and a driver that records its
        # own end stays a zombie otherwise. The exit code stays on `proc` for `status`.
        threading.Thread(target=proc.wait, name=f"reap-{submission_id}", daemon=True).start()

    def stop(self, submission_id: str, driver_pid: int | None = None) -> None:
        proc = self._procs.get(submission_id)
        if proc is not None:
            if proc.poll() is None:
                proc.terminate()
        elif driver_pid is not None and is_driver(driver_pid):  # started by an earlier API process
            os.kill(driver_pid, signal.SIGTERM)

    def status(self, submission_id: str, driver_pid: int | None = None) -> DriverStatus | None:
        proc = self._procs.get(submission_id)
        if proc is None:  # not started by this process: another API process's driver
            if driver_pid is None:  # not started yet (or never): found by its command line, or not at all
                pid = find_driver(submission_id)
                if pid is not None:
                    return DriverStatus("PENDING", False, f"driver process {pid} is starting")
                return DriverStatus(UNKNOWN, False, f"no driver process for submission {submission_id} runs on "
                                                    "this machine, and this API process did not start one")
            if is_driver(driver_pid):
                return DriverStatus("RUNNING", False)
            return DriverStatus(UNKNOWN, False, f"driver process {driver_pid}, started before this API process, "
                                                "is gone")
        code = proc.poll()
        if code is None:
            return DriverStatus("RUNNING", False)
        return DriverStatus("SUCCEEDED" if code == 0 else "FAILED", True, f"driver exit code {code}")

    def forget(self, submission_ids: list[str]) -> None:
        """Drop the process handles; the logs stay in `log_dir`, as Ray keeps its jobs' logs."""
        for sid in submission_ids:
            self._procs.pop(sid, None)

    def logs(self, submission_id: str, tail_bytes: int) -> str:
        """The tail of `log_dir/<submission>.log`, read from its end (a log may grow long)."""
        try:
            with open(self._log_dir / f"{submission_id}.log", "rb") as log_file:
                size = log_file.seek(0, os.SEEK_END)
                log_file.seek(max(0, size - tail_bytes))
                return log_tail(log_file.read(tail_bytes), tail_bytes)
        except FileNotFoundError:
            raise NoLogs(f"no driver log for submission {submission_id} in {self._log_dir}") from None


def make_launcher(settings: Settings) -> Launcher:
    env = driver_env(settings)
    if settings.launcher == "subprocess":
        return SubprocessLauncher(env, settings.data_root / "logs")
    return RayJobLauncher(settings.ray_address, env, timeout_s=settings.ray_timeout_s)


def submission_id(record: JobRecord, attempt: int) -> str:
    return f"qsgrpo-{record.name}-{record.id}-{attempt}"


class JobService:
    """The job lifecycle over a registry and a launcher; see the module docstring."""

    def __init__(self, registry: JobRegistry, launcher: Launcher,
                 queued_grace_s: float = Settings.model_fields["queued_grace_s"].default):
        self.registry = registry
        self.launcher = launcher
        self.queued_grace_s = queued_grace_s

    def submit(self, config: JobConfig, job_id: str) -> JobRecord:
        """Register `config` (paths already confined) as job `job_id`, claiming its out_dir and its
        toy build directory (registry.OutDirTaken if either meets another job's), and start its driver."""
        build_dir = config.policy.build_dir()
        record = self.registry.create(config.model_dump(mode="json"), config.name, config.iterations, job_id,
                                      out_dir=config.out_dir, build_dir=None if build_dir is None else str(build_dir))
        # Attempt 1 is claimed in one step, while the job is still queued and unlaunched: a cancel since
        # its registration leaves it cancelled and not launched.
        sid = submission_id(record, 1)
        if self.registry.transition(record.id, ["queued"], "queued", where={"attempts": 0, "submission_id": None},
                                    submission_id=sid, attempts=1, resume=False):
            try:
                self._start(record, sid, resume=False)
            except LaunchError as exc:  # the reply names the job: its out_dir is its own, and it can be resumed
                raise LaunchError(f"job {record.id} is registered, and failed: its driver could not be started "
                                  f"({exc}); resume it with POST /jobs/{record.id}/resume", record.id) from exc
        return self.registry.get(record.id)

    def _start(self, record: JobRecord, sid: str, resume: bool) -> None:
        """Start the driver of submission `sid`, which the record already names; a failed launch fails
        that attempt only. A cancel between the record and the start leaves the driver nothing to do:
        it starts only while the job is queued under `sid` (services/driver.py)."""
        try:
            self.launcher.submit(record.id, sid, resume=resume, name=record.name)
        except LaunchError as exc:  # fails this attempt only (not one a cancel and resume put there meanwhile)
            self.registry.end_unsuccessful(record.id, ["queued"], str(exc), where={"submission_id": sid},
                                           finished_at=time.time())
            raise

    def get(self, job_id: str) -> JobRecord:
        return self.refresh(self.registry.get(job_id))

    def list(self, limit: int = 100, offset: int = 0, states: Collection[str] | None = None) -> list[JobRecord]:
        """Jobs newest first, each reconciled with its driver (`refresh`). With `states`, only those in
        one of them once reconciled, `offset` counting only those: the registry is read a page at a
        time (`list_after`'s cursor) until `limit` are found or the listing ends."""
        if states is None:
            return list(self._refreshed(self.registry.list(limit, offset)))
        found, skip, cursor, page = [], offset, None, max(limit, LIST_PAGE)
        while True:
            records, cursor = self.registry.list_after(page, cursor)
            for record in self._refreshed(records):  # may ask the launcher: none once the page is full
                if record.state not in states:
                    continue
                if skip:
                    skip -= 1
                    continue
                found.append(record)
                if len(found) == limit:
                    return found
            if cursor is None:
                return found

    def _refreshed(self, records: Iterable[JobRecord]) -> Iterator[JobRecord]:
        """`refresh` of each record, less those deleted since they were read (a listing's 404 before:
        a job read as running, then ended and deleted, failed its refresh; found by review)."""
        for record in records:
            try:
                yield self.refresh(record)
            except JobNotFound:
                continue

    def metrics(self, job_id: str) -> list[dict]:
        """The per-iteration series of an existing job (JobNotFound otherwise, not an empty list)."""
        self.registry.get(job_id)
        return self.registry.metrics(job_id)

    def refresh(self, record: JobRecord) -> JobRecord:
        """Reconcile an active record with its driver: a finished driver cannot still be running, and
        a queued job whose launch is overdue with no driver to be found will never run (module docstring)."""
        if record.state not in ACTIVE_STATES:
            return record
        since_launch_s = time.time() - record.updated_at
        overdue = record.state == "queued" and since_launch_s > self.queued_grace_s
        if record.submission_id is None:
            if not overdue:
                return record
            return self._end(record, f"never submitted: no launch was recorded in the {since_launch_s:.0f} s since "
                                     "the job was queued (its API process stopped first?); resume it to try again",
                             where={"updated_at": record.updated_at})
        status = self.launcher.status(record.submission_id, driver_pid=record.driver_pid)
        if status is None:
            return record
        if status.terminal or (status.state == UNKNOWN and record.state == "running"):
            # Only while that submission is the job's: a copy read before a resume (a listing asks about
            # one job after another) would otherwise fail the new attempt with the old one's end.
            return self._end(record, f"driver ended ({status.state}) without recording a result: {status.message}",
                             where={"submission_id": record.submission_id})
        if status.state == UNKNOWN and overdue:  # before the grace, its submission may still be on its way
            return self._end(record, f"driver never started ({status.state}, {since_launch_s:.0f} s after its "
                                     f"launch): {status.message}; resume it to try again",
                             where={"updated_at": record.updated_at})
        return record

    def _end(self, record: JobRecord, error: str, where: dict) -> JobRecord:
        """`failed` with `error` (`cancelled` if a cancel was asked for), iff the record is still in its
        state and holds the values of `where` (it is still the attempt that was judged). The cancel flag
        is read in the same step, not from `record`: a listing's copy may predate a cancel."""
        # Ray's message carries up to 20,000 characters of log
        self.registry.end_unsuccessful(record.id, [record.state], error[:MAX_ERROR_CHARS], where=where,
                                       finished_at=time.time())
        return self.registry.get(record.id)

    def cancel(self, job_id: str, force: bool = False) -> JobRecord:
        record = self.get(job_id)
        if record.state not in ACTIVE_STATES or not self.registry.request_cancel(job_id):
            raise JobConflict(f"job {job_id} is already {self.registry.get(job_id).state}")
        # The attempt the flag reached (a resume may have come since the read), and only while the flag
        # stands: an attempt that ended on it and a resume after (which clears it) leave nothing to stop.
        record = self.registry.get(job_id)
        if not record.cancel_requested or record.state not in ACTIVE_STATES:
            return record
        if record.submission_id is not None and (record.state == "queued" or force):
            try:
                self.launcher.stop(record.submission_id, driver_pid=record.driver_pid)
            except Exception as exc:  # the flag still stops it at the next iteration
                log.warning("could not stop %s: %s", record.submission_id, exc)
        if record.state == "queued":
            self.registry.transition(job_id, ["queued"], "cancelled", finished_at=time.time(),
                                     where={"cancel_requested": True, "submission_id": record.submission_id})
        return self.registry.get(job_id)

    def delete(self, job_id: str) -> None:
        """Remove a finished job (module docstring); JobConflict while it or its driver is still active."""
        record = self.get(job_id)
        if record.state in ACTIVE_STATES:
            raise JobConflict(f"job {job_id} is {record.state}; cancel it and let it end before deleting it")
        if record.submission_id is not None:
            status = self.launcher.status(record.submission_id, driver_pid=record.driver_pid)
            if status is not None and not status.terminal and status.state != UNKNOWN:
                raise JobConflict(f"job {job_id} is {record.state}, but its driver ({record.submission_id}) is still "
                                  f"{status.state}; delete it once the driver exits (seconds)")
        buffer = record.config.get("buffer") or {}
        namespaces = [buffer["namespace"]] if buffer.get("backend") == "redis" and buffer.get("namespace") else []
        # The state is checked again in the same step as the removal: a resume since the read wins.
        # The buffer's offer tokens go after it.
        if not self.registry.delete(job_id, TERMINAL_STATES, keys=[namespace_key(n) for n in namespaces],
                                    key_prefixes=[offer_token_prefix(n) for n in namespaces]):
            raise JobConflict(f"job {job_id} changed state; try again")
        self.launcher.forget([submission_id(record, attempt) for attempt in range(1, record.attempts + 1)])

    def logs(self, job_id: str, attempt: int | None = None, tail_bytes: int = LOG_TAIL_BYTES) -> str:
        """The tail of attempt `attempt`'s driver log (default: the latest attempt's); NoLogs if the job
        has no such attempt or its launcher no log of it."""
        record = self.registry.get(job_id)
        if record.attempts == 0:
            raise NoLogs(f"job {job_id} has not been launched")
        attempt = attempt or record.attempts
        if attempt > record.attempts:
            raise NoLogs(f"job {job_id} has {record.attempts} attempt(s), not {attempt}")
        return self.launcher.logs(submission_id(record, attempt), tail_bytes)

    def resume(self, job_id: str) -> JobRecord:
        record = self.get(job_id)
        if record.state not in RESUMABLE_STATES:
            raise JobConflict(f"job {job_id} is {record.state}; only failed or cancelled jobs resume")
        # One step requeues the job and claims its next attempt, under the new submission id (a refresh
        # in between would otherwise judge the job by the old, finished driver), and only from the
        # attempt this call read: of two resumes, or a resume that read the job before another resume
        # ran, one gets the attempt and the other a conflict, with nothing changed.
        attempt = record.attempts + 1
        sid = submission_id(record, attempt)
        requeued = self.registry.transition(
            job_id, list(RESUMABLE_STATES), "queued", where={"attempts": record.attempts}, attempts=attempt,
            submission_id=sid, resume=True, cancel_requested=False, error=None, summary=None, finished_at=None,
            started_at=None, driver_pid=None)
        if not requeued:
            raise JobConflict(f"job {job_id} changed state; try again")
        self._start(record, sid, resume=True)
        return self.registry.get(job_id)
