"""RayJobLauncher against a Ray dashboard that hangs: status is "cannot tell", submit a LaunchError
and stop a RayTimeout, each within its timeout, and forgetting a deleted job's submissions gives up
after one, as a log's request does; never a held API thread. The hanging dashboard is a socket that
accepts connections and never answers (a stopped head or a partitioned network looks the same to a
client); Ray's job SDK is the real one. A dashboard that refuses connections is ClusterUnavailable
for a log."""
from __future__ import annotations

import socket
import time

import pytest

from services.launcher import ClusterUnavailable, LaunchError, RayJobLauncher, RayTimeout
from tests.services.hung_dashboard import hung_dashboard


def test_a_hanging_dashboard_is_cannot_tell_in_time_and_stuck_calls_are_bounded():
    with hung_dashboard(backlog=16) as address:
        launcher = RayJobLauncher(address, {}, timeout_s=0.5, calls=2)

        def status_s(n: int) -> float:
            started = time.monotonic()
            assert launcher.status(f"qsgrpo-hung-{n}") is None
            return time.monotonic() - started

        assert 0.5 <= status_s(1) < 3.0
        assert status_s(2) < 0.2  # within a timeout of a call giving up, status does not ask again
        time.sleep(0.6)
        assert 0.5 <= status_s(3) < 3.0  # past that window it asks (the second call slot)
        time.sleep(0.6)
        assert status_s(4) < 0.2  # both earlier calls still wait: no third thread


def test_a_hanging_dashboard_fails_a_submission_and_a_stop_in_time():
    with hung_dashboard(backlog=16) as address:
        launcher = RayJobLauncher(address, {}, timeout_s=0.5, calls=4)
        started = time.monotonic()
        with pytest.raises(LaunchError, match="did not answer in 0.5 s"):
            launcher.submit("job1", "qsgrpo-hung-job1-1", resume=False, name="hung")
        with pytest.raises(RayTimeout, match="did not answer in 0.5 s"):
            launcher.stop("qsgrpo-hung-job1-1")
        assert time.monotonic() - started < 3.0
        for n in (2, 3):  # with the two calls above still stuck, four in all
            with pytest.raises(LaunchError):
                launcher.submit(f"job{n}", f"qsgrpo-hung-job{n}-1", resume=False, name="hung")
        started = time.monotonic()
        with pytest.raises(LaunchError, match="still waiting"):  # no fifth thread
            launcher.submit("job4", "qsgrpo-hung-job4-1", resume=False, name="hung")
        assert time.monotonic() - started < 0.2


def test_a_hanging_dashboard_costs_forgetting_a_deleted_jobs_submissions_one_timeout(caplog):
    with hung_dashboard(backlog=16) as address:
        launcher = RayJobLauncher(address, {}, timeout_s=0.5, calls=4)
        started = time.monotonic()
        launcher.forget([f"qsgrpo-hung-job1-{n}" for n in (1, 2, 3)])  # never raises
        elapsed = time.monotonic() - started
        started = time.monotonic()
        launcher.forget(["qsgrpo-hung-job2-1"])  # moments after a call gave up: not asked at all
        again = time.monotonic() - started
    assert 0.5 <= elapsed < 1.0, elapsed  # the first call gives up, and the rest are not asked
    assert again < 0.2, again
    assert "Ray job records of" in caplog.text and "did not answer in 0.5 s" in caplog.text
    assert "did not answer moments ago" in caplog.text


def test_a_hanging_dashboard_is_a_timeout_for_a_log_and_an_unreachable_one_cluster_unavailable():
    with hung_dashboard(backlog=16) as address:
        launcher = RayJobLauncher(address, {}, timeout_s=0.5, calls=4)
        started = time.monotonic()
        with pytest.raises(RayTimeout, match="did not answer in 0.5 s"):
            launcher.logs("qsgrpo-hung-job1-1", 100)
        assert time.monotonic() - started < 3.0
    with socket.socket() as unused:
        unused.bind(("127.0.0.1", 0))
        nobody = f"http://127.0.0.1:{unused.getsockname()[1]}"  # bound, not listening: refused
        with pytest.raises(ClusterUnavailable, match="logs of qsgrpo-none-1"):
            RayJobLauncher(nobody, {}, timeout_s=5).logs("qsgrpo-none-1", 100)
