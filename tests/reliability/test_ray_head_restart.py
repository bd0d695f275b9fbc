"""The Ray head lost under a running job, then started again (issue 7 item 2).

Under compose the job drivers run on the Ray head, and a restarted head (`restart: unless-stopped`)
has no record of the jobs submitted to the one before it. Here a dedicated, token-authenticated Ray
head runs one job (the fake training loop of tests/services/fake_training.py: a checkpoint every
iteration) for a live API on real Redis. Once the job has checkpointed step 2, the head and every
process under it, the job's driver included, are SIGKILLed, as a crashed node would lose them, and
a new head is started on the same ports. Then:
- while no head answers, the job stays `running` (an unreachable cluster says nothing);
- once the new head answers, the job is reported `failed`, its error naming the lost submission
  (before, it stayed `running` forever: cancel only set the flag, a forced stop failed, and only
  failed or cancelled jobs resume);
- `POST /jobs/{id}/resume` runs it on the new head from its checkpoint to `succeeded`, with every
  step's metrics exactly once.
A second job is still `queued` when the head is lost: its driver is held at its start (the gated
entry of tests/services/gated_training.py, the gate closed after the first job started) and dies
with the head. Before, it stayed queued for good, its submission being possibly still on its way;
now the new head's "no record" fails it once its launch is QSGRPO_QUEUED_GRACE_S old.
"""
from __future__ import annotations

import json
import secrets
import shutil
import signal
import tempfile
import time
from pathlib import Path

import psutil
import pytest

from services.launcher import find_driver
from services.local import free_port, start_ray_head
from tests.services.clusters import RayHead, head_env
from tests.services.fake_training import expected_metrics

pytestmark = [pytest.mark.heavy, pytest.mark.timeout(420)]  # heavy: tests/conftest.py, "Order"
ITERATIONS = 20  # the kill comes at step 2: 18 iterations of 0.3 s (FAKE_ITER_S) to spare
GATED_ENTRY = "tests.services.gated_training:run_training"
QUEUED_GRACE_S = 15.0  # above the default QSGRPO_RAY_TIMEOUT_S (10 s); a first submission takes over 1 s


def kill_tree(pid: int) -> None:
    """SIGKILL `pid` and every process under it at once, and wait until they are gone."""
    root = psutil.Process(pid)
    procs = [root, *root.children(recursive=True)]
    for proc in procs:
        try:
            proc.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(procs, timeout=30)


def test_a_job_on_a_lost_ray_head_is_failed_then_resumes_on_the_new_one(api_factory, figures):
    temp = Path(tempfile.mkdtemp(prefix="qsh", dir="/tmp"))  # short: Ray's socket paths are length-limited
    token = secrets.token_hex(16)
    gcs_port, dashboard_port = free_port(), free_port()
    gate = temp / "gate"  # open for the first job's driver, closed for the second's (on this head only)
    gate.touch()
    first = start_ray_head(gcs_port, dashboard_port, {**head_env(token), "FAKE_START_GATE": str(gate)},
                           temp / "head1.log", temp_dir=temp / "r1", num_cpus=2)
    second = None
    try:
        api = api_factory(GATED_ENTRY, head=RayHead(first, token, temp / "head1.log"),
                          QSGRPO_QUEUED_GRACE_S=str(QUEUED_GRACE_S))
        with api.client() as client:
            job_id = client.post("/jobs", json={"name": "orphan", "iterations": ITERATIONS}).json()["id"]
            running = api.wait_for_state(client, job_id, {"running"})
            gate.unlink()
            waiting = client.post("/jobs", json={"name": "waiting", "iterations": 2}).json()
            deadline = time.monotonic() + 60
            while find_driver(waiting["submission_id"]) is None:  # held at the gate, the job still queued
                assert time.monotonic() < deadline, "the second job's driver did not start"
                time.sleep(0.1)
            out_dir = Path(running["config"]["out_dir"])
            deadline = time.monotonic() + 60
            while not (out_dir / "checkpoint.json").exists() or \
                    json.loads((out_dir / "checkpoint.json").read_text())["step"] < 2:
                assert time.monotonic() < deadline, "no checkpoint of step 2"
                time.sleep(0.1)
            driver_pid = client.get(f"/jobs/{job_id}").json()["driver_pid"]
            kill_tree(first.proc.pid)
            for pid in (driver_pid, find_driver(waiting["submission_id"])):
                if pid is not None and psutil.pid_exists(pid):  # a driver may sit outside the head's process tree
                    kill_tree(pid)
            checkpoint = json.loads((out_dir / "checkpoint.json").read_text())["step"]
            unreachable = client.get(f"/jobs/{job_id}").json()
            assert unreachable["state"] == "running"  # no head answers: the service cannot tell
            assert client.get(f"/jobs/{waiting['id']}").json()["state"] == "queued"

            second = start_ray_head(gcs_port, dashboard_port, head_env(token), temp / "head2.log",
                                    temp_dir=temp / "r2", num_cpus=2)
            lost = client.get(f"/jobs/{job_id}").json()
            assert lost["state"] == "failed", lost
            assert f"no record of submission {lost['submission_id']}" in lost["error"]
            never = api.wait_for_state(client, waiting["id"], {"failed", "running", "succeeded"},
                                       timeout_s=QUEUED_GRACE_S + 30)
            assert never["state"] == "failed" and never["error"].startswith("driver never started (UNKNOWN, "), never
            assert f"no record of submission {waiting['submission_id']}" in never["error"]
            assert client.post(f"/jobs/{job_id}/resume").status_code == 200
            # 240 s: a fresh head starts its first job slowly on a loaded host (a CI run with other work
            # beside it took over 120 s to start the resumed driver)
            done = api.wait_for_state(client, job_id, {"succeeded", "failed"}, timeout_s=240)
            series = client.get(f"/jobs/{job_id}/metrics").json()["series"]
        assert done["state"] == "succeeded", done["error"]
        assert done["summary"]["resumed_from"] == checkpoint and done["attempts"] == 2
        assert [e["step"] for e in series] == list(range(1, ITERATIONS + 1))
        assert series[-1]["reward_mean"] == expected_metrics(ITERATIONS)["reward_mean"]
        figures.update(ray_head_losses_survived=1, resumed_from_step=checkpoint, iterations=ITERATIONS)
    finally:
        for head in (second, first):
            if head is not None:
                head.stop()
        shutil.rmtree(temp, ignore_errors=True)
