"""services.launcher without Ray or an API: the environment a driver gets, how a subprocess
driver's exit and an unknown Ray submission are reported, and stopping a driver by its pid."""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from services.launcher import UNKNOWN, LaunchError, RayJobLauncher, SubprocessLauncher, driver_env
from services.settings import Settings


def test_the_driver_env_carries_the_prefix_the_data_root_and_the_entry(tmp_path):
    env = driver_env(Settings(redis_prefix="pfx", data_root=tmp_path, training_entry="m:f"))
    assert (env["QSGRPO_REDIS_PREFIX"], env["QSGRPO_DATA_ROOT"], env["QSGRPO_TRAINING_ENTRY"]) == \
        ("pfx", str(tmp_path), "m:f")


def test_a_subprocess_driver_that_exits_1_is_reported_failed(tmp_path):
    """Ray's job states: a driver's non-zero exit is FAILED, with its code."""
    launcher = SubprocessLauncher({"QSGRPO_PORT": "not-a-port"}, tmp_path)  # the driver's settings refuse it
    launcher.submit("j", "qsgrpo-x-j-1", resume=False, name="x")
    deadline = time.monotonic() + 60
    while not (status := launcher.status("qsgrpo-x-j-1")).terminal:
        assert time.monotonic() < deadline, status
        time.sleep(0.1)
    assert (status.state, status.message) == ("FAILED", "driver exit code 1")


def test_a_log_file_that_cannot_be_made_is_a_launch_error(tmp_path):
    """Found by review: the log directory and file were made outside the launch's error handling,
    so an OSError there was a 500 and left the job queued with no driver until its grace ran out."""
    (tmp_path / "logs").write_text("a file where the log directory goes")
    with pytest.raises(LaunchError, match="could not start the driver"):
        SubprocessLauncher({}, tmp_path / "logs").submit("j", "qsgrpo-x-j-1", resume=False, name="x")
    (tmp_path / "dir" / "qsgrpo-x-j-1.log").mkdir(parents=True)  # the log's name taken by a directory
    with pytest.raises(LaunchError, match="could not start the driver"):
        SubprocessLauncher({}, tmp_path / "dir").submit("j", "qsgrpo-x-j-1", resume=False, name="x")


def test_a_driver_started_by_an_earlier_api_process_is_stopped_by_its_pid(tmp_path):
    """After an API restart this launcher holds no handle on a running driver; it is stopped by the
    pid the registry recorded (SIGTERM), once that pid is seen to be a driver."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "services.driver"])
    try:
        time.sleep(0.2)
        SubprocessLauncher({}, tmp_path).stop("qsgrpo-x-j-1", driver_pid=proc.pid)
        assert proc.wait(timeout=5) == -signal.SIGTERM
    finally:
        proc.kill()
        proc.wait()


def test_a_submission_ray_does_not_know_is_unknown_not_terminal():
    """A queued job's submission may be on its way: UNKNOWN fails it only after `queued_grace_s`
    (the module docstring), so the status is not terminal. (Ray's job client is a stand-in here.)"""
    class Jobs:
        def get_job_info(self, submission_id):
            raise RuntimeError("Request failed with status code 404: Job qsgrpo-x does not exist.")

    launcher = RayJobLauncher("http://127.0.0.1:1", {}, timeout_s=5)
    launcher._client = Jobs()
    status = launcher.status("qsgrpo-x")
    assert (status.state, status.terminal) == (UNKNOWN, False)
