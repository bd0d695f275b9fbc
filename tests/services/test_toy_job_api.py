"""The README's toy job end to end through the service: POST it, poll it to completion on the
local Ray cluster with the real training loop (`qsgrpo.run:run_training`, the service default),
read its metrics series and its dashboard page."""
from __future__ import annotations

import math
import os

import pytest

from services.local import TOY_JOB
from services.settings import Settings

# The service's default entry, unless QSGRPO_TEST_TRAINING_ENTRY names another (module:function).
ENTRY = os.environ.get("QSGRPO_TEST_TRAINING_ENTRY", Settings().training_entry)


@pytest.mark.slow
def test_toy_job_runs_to_completion_through_the_api(api_factory):
    api = api_factory(training_entry=ENTRY)
    with api.client() as client:
        created = client.post("/jobs", json=TOY_JOB)
        assert created.status_code == 201, created.text
        job_id = created.json()["id"]
        done = api.wait_for_state(client, job_id, {"succeeded", "failed", "cancelled"}, timeout_s=540)
        series = client.get(f"/jobs/{job_id}/metrics").json()["series"]
        page = client.get(f"/jobs/{job_id}/dashboard")
    assert done["state"] == "succeeded", done["error"]
    assert done["step"] == TOY_JOB["iterations"] and done["summary"]
    assert done["summary"]["warnings"] == []  # the toy budget holds the tiny policy's SFT responses
    assert [entry["step"] for entry in series] == list(range(1, TOY_JOB["iterations"] + 1))
    for entry in series:
        assert {"reward_mean", "kl_mean", "buffer_size"} <= set(entry), entry
        assert entry["reward_mean"] is None or math.isfinite(entry["reward_mean"])
        # Most responses end before the budget (measured 0.125 here at 288 tokens; 0.875-1.0 at 64,
        # where every response scored 0 and the job trained nothing).
        assert entry["clip_ratio"] <= 0.5, entry
    assert page.status_code == 200 and page.text.count('data-series="reward_mean"') >= 1
