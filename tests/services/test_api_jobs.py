"""Jobs through HTTP against a live API, a real Redis and a real local Ray cluster (Ray job
submission), with the fake training loop of `fake_training.py` so timing and metrics are known."""
from __future__ import annotations

import json
import math
import os
import re
import signal
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from tests.services.fake_training import expected_metrics

pytestmark = pytest.mark.heavy  # over a minute (tests/conftest.py, "Order")


def _expected_entry(step: int) -> dict:
    entry = {"step": step, **expected_metrics(step)}
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in entry.items()}


def _post(client, body: dict) -> str:
    reply = client.post("/jobs", json=body)
    assert reply.status_code == 201, reply.text
    return reply.json()["id"]


def _ray_job(ray_head, submission_id: str) -> dict:
    request = urllib.request.Request(f"{ray_head.address}/api/jobs/{submission_id}",
                                     headers={"Authorization": f"Bearer {ray_head.token}"})
    with urllib.request.urlopen(request, timeout=10) as reply:
        return json.loads(reply.read())


def _ray_job_when_done(ray_head, submission_id: str, timeout_s: float = 20.0) -> dict:
    """The Ray job once Ray reports it terminal (the driver records its result just before exiting)."""
    deadline = time.monotonic() + timeout_s
    while (job := _ray_job(ray_head, submission_id))["status"] in ("PENDING", "RUNNING"):
        assert time.monotonic() < deadline, f"Ray job {submission_id} still {job['status']}"
        time.sleep(0.3)
    return job


def _polyline_points(page: str, series: str) -> list[tuple[float, float]]:
    match = re.search(rf'<polyline data-series="{series}"[^>]*points="([^"]+)"', page)
    assert match, f"no {series} polyline"
    return [tuple(map(float, p.split(","))) for p in match.group(1).split()]


def test_job_runs_to_completion_on_ray(api, ray_head):
    with api.client() as client:
        created = client.post("/jobs", json={"name": "happy", "iterations": 4, "seed": 7})
        assert created.status_code == 201, created.text
        job_id = created.json()["id"]
        assert created.json()["submission_id"] == f"qsgrpo-happy-{job_id}-1"
        done = api.wait_for_state(client, job_id, {"succeeded", "failed", "cancelled"})
        series = client.get(f"/jobs/{job_id}/metrics").json()["series"]
        listed = client.get("/jobs").json()["jobs"]
        _ray_job_when_done(ray_head, done["submission_id"])
        logs = client.get(f"/jobs/{job_id}/logs")  # Ray's job log
    assert done["state"] == "succeeded", done["error"]
    assert done["step"] == 4 and done["metrics"] == _expected_entry(4)
    assert done["summary"]["state"] == "succeeded" and done["summary"]["resumed_from"] == 0
    assert done["error"] is None and done["attempts"] == 1
    assert series == [_expected_entry(s) for s in (1, 2, 3, 4)]  # NaN loss at step 1 stored as null
    assert [j["id"] for j in listed if j["id"] == job_id] == [job_id]
    out_dir = Path(done["config"]["out_dir"])
    assert out_dir == api.data_root / "jobs" / job_id
    assert json.loads((out_dir / "checkpoint.json").read_text()) == {"step": 4}
    ray_job = _ray_job_when_done(ray_head, done["submission_id"])  # it really ran as a Ray job
    assert ray_job["status"] == "SUCCEEDED"
    assert ray_job["metadata"] == {"qsgrpo_job_id": job_id, "job_name": "happy", "resume": "false"}
    assert "services.driver --job-id " + job_id in ray_job["entrypoint"]
    assert logs.status_code == 200 and "fake training: step 4\n" in logs.text, logs.text[-2000:]


def test_metrics_reach_ray_and_the_dashboard_page(api, ray_head):
    with api.client() as client:
        job_id = _post(client, {"name": "curves", "iterations": 5})
        api.wait_for_state(client, job_id, {"succeeded"})
        page = client.get(f"/jobs/{job_id}/dashboard")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    html = page.text
    assert "cdn" not in html.lower() and "<script" not in html and html.count("<svg") == 4
    # A chart's series share one y scale: the reward chart's two, the buffer chart's two.
    charts = {"reward_mean": ("reward_mean", "reward_max"), "reward_max": ("reward_mean", "reward_max"),
              "kl_mean": ("kl_mean",), "buffer_size": ("buffer_size", "buffer_hits")}
    for name, shared in charts.items():
        points = _polyline_points(html, name)
        assert len(points) == 5
        # Steps 1..5 evenly over the plot box's x in [64, 624]; each value at y = 188 - 160 * (v - lo) /
        # (hi - lo) (box y in [28, 188], larger values higher), from the driver's own metrics.
        values = [expected_metrics(s)[name] for s in range(1, 6)]
        scale = [expected_metrics(s)[k] for s in range(1, 6) for k in shared]
        lo, hi = min(scale), max(scale)
        assert [p[0] for p in points] == [64.0, 204.0, 344.0, 484.0, 624.0]
        assert [p[1] for p in points] == pytest.approx([188 - 160 * (v - lo) / (hi - lo) for v in values], abs=0.006)

    # The Ray metrics agent exports the driver's Gauges (tagged with the job id) in Prometheus format;
    # the driver waits one export interval before exiting, so the final value gets there too.
    pattern = re.compile(r'^ray_qsgrpo_reward_mean\{[^}]*job_id="' + job_id + r'"[^}]*\} (\S+)$', re.M)
    deadline, seen = time.monotonic() + 30, set()
    while expected_metrics(5)["reward_mean"] not in seen and time.monotonic() < deadline:
        with urllib.request.urlopen(f"http://127.0.0.1:{ray_head.child.metrics_port}/metrics", timeout=10) as r:
            seen |= {float(v) for v in pattern.findall(r.read().decode())}
        time.sleep(0.2)
    assert expected_metrics(5)["reward_mean"] in seen, f"final reward_mean never exported; saw {seen}"
    assert seen <= {expected_metrics(s)["reward_mean"] for s in range(1, 6)}
    # A metric the last iteration did not report is a gap, not the value of an earlier one (a Gauge
    # keeps its last value: found by review, steps 1-3's grad_norm was exported as current). The
    # driver sets it NaN, which Ray's agent exports as no sample at all.
    with urllib.request.urlopen(f"http://127.0.0.1:{ray_head.child.metrics_port}/metrics", timeout=10) as r:
        exported = r.read().decode()
    last = {name: re.findall(r'^ray_qsgrpo_' + name + r'\{[^}]*job_id="' + job_id + r'"[^}]*\} (\S+)$', exported, re.M)
            for name in ("grad_norm", "loss")}
    assert all(math.isnan(float(v)) for v in last["grad_norm"]), last
    assert [float(v) for v in last["loss"]] == [expected_metrics(5)["loss"]], last


def test_cancel_restart_resume(api_factory):
    api = api_factory()
    with api.client() as client:
        short = _post(client, {"name": "short", "iterations": 2})
        long = _post(client, {"name": "long", "iterations": 12})
        running = api.wait_for_state(client, long, {"running"})
        while running["step"] < 2:
            time.sleep(0.1)
            running = client.get(f"/jobs/{long}").json()
        cancel = client.post(f"/jobs/{long}/cancel")
        assert cancel.status_code == 200 and cancel.json()["cancel_requested"] is True
        cancelled = api.wait_for_state(client, long, {"cancelled", "succeeded", "failed"})
        api.wait_for_state(client, short, {"succeeded"})
        assert client.post(f"/jobs/{short}/cancel").status_code == 409  # finished jobs cannot be cancelled
        assert client.post(f"/jobs/{short}/resume").status_code == 409
    assert cancelled["state"] == "cancelled" and 2 <= cancelled["step"] < 12
    api.restart()  # SIGKILL uvicorn, start it again on the same Redis
    with api.client() as client:
        jobs = {j["id"]: j for j in client.get("/jobs").json()["jobs"]}
        assert jobs[short]["state"] == "succeeded" and jobs[long]["state"] == "cancelled"
        assert jobs[long]["step"] == cancelled["step"]
        series_before = client.get(f"/jobs/{long}/metrics").json()["series"]
        assert [e["step"] for e in series_before] == list(range(1, cancelled["step"] + 1))
        resumed = client.post(f"/jobs/{long}/resume")
        assert resumed.status_code == 200, resumed.text
        assert resumed.json()["submission_id"] == f"qsgrpo-long-{long}-2"
        done = api.wait_for_state(client, long, {"succeeded", "failed", "cancelled"})
        series = client.get(f"/jobs/{long}/metrics").json()["series"]
    assert done["state"] == "succeeded", done["error"]
    assert done["attempts"] == 2 and done["cancel_requested"] is False
    assert done["summary"]["resumed_from"] == cancelled["step"]  # continued from the checkpoint
    assert series == [_expected_entry(s) for s in range(1, 13)]


def test_failure_is_recorded_with_its_error(api):
    with api.client() as client:
        job_id = _post(client, {"name": "fail-at-two", "iterations": 3})
        failed = api.wait_for_state(client, job_id, {"failed", "succeeded"})
    assert failed["state"] == "failed" and failed["step"] == 1
    assert failed["error"].startswith("RuntimeError: injected failure at step 2")
    assert "fake_training.py" in failed["error"]  # with the traceback


def test_killed_driver_is_marked_failed_then_resumes_from_its_checkpoint_and_is_deleted(api, ray_head):
    with api.client() as client:
        job_id = _post(client, {"name": "crash", "iterations": 25})
        running = api.wait_for_state(client, job_id, {"running"})
        while running["step"] < 2:
            time.sleep(0.1)
            running = client.get(f"/jobs/{job_id}").json()
        os.kill(running["driver_pid"], signal.SIGKILL)
        failed = api.wait_for_state(client, job_id, {"failed"}, timeout_s=60)
        assert failed["error"].startswith("driver ended (FAILED) without recording a result")
        checkpoint = json.loads((Path(failed["config"]["out_dir"]) / "checkpoint.json").read_text())["step"]
        assert checkpoint == failed["step"]
        assert client.post(f"/jobs/{job_id}/resume").status_code == 200
        done = api.wait_for_state(client, job_id, {"succeeded", "failed"})
        series = client.get(f"/jobs/{job_id}/metrics").json()["series"]
        submissions = [failed["submission_id"], done["submission_id"]]
        for sid in submissions:
            _ray_job_when_done(ray_head, sid)
        deleted = client.delete(f"/jobs/{job_id}")
        gone = client.get(f"/jobs/{job_id}")
    assert done["state"] == "succeeded", done["error"]
    assert done["summary"]["resumed_from"] == checkpoint and done["error"] is None
    assert series == [_expected_entry(s) for s in range(1, 26)]
    # DELETE /jobs/{id} removes the job, and Ray's records of both its submissions with it
    assert submissions == [f"qsgrpo-crash-{job_id}-{n}" for n in (1, 2)]
    assert deleted.status_code == 204 and gone.status_code == 404, deleted.text
    for sid in submissions:
        with pytest.raises(urllib.error.HTTPError) as missing:
            _ray_job(ray_head, sid)
        assert missing.value.code == 404


def test_force_cancel_stops_a_running_driver_now(api, ray_head):
    with api.client() as client:
        job_id = _post(client, {"name": "force", "iterations": 200})
        api.wait_for_state(client, job_id, {"running"})
        started = time.monotonic()
        assert client.post(f"/jobs/{job_id}/cancel", params={"force": "true"}).status_code == 200
        cancelled = api.wait_for_state(client, job_id, {"cancelled", "failed", "succeeded"}, timeout_s=30)
        elapsed = time.monotonic() - started
    assert cancelled["state"] == "cancelled" and cancelled["step"] < 200
    assert elapsed < 15  # far less than the 60 s the remaining iterations would take
    assert _ray_job_when_done(ray_head, cancelled["submission_id"])["status"] == "STOPPED"
