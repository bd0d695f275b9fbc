"""The README's toy job end to end through the service: POST it, poll it to completion on the
local Ray cluster with the real training loop (`qsgrpo.run:run_training`, the service default),
read its metrics series and its dashboard page, then delete it (its files stay).

The API's data root starts with the session's tiny toy policy (`toy_cache`) where the job's
default `policy.cache_dir` points, so the driver reuses it instead of building it again (about
50 s of SFT on one thread here; tests/policy/test_build.py covers the build and its reuse). The
job still selects its hard samples, which that cache does not hold for the job's rule."""
from __future__ import annotations

import math
import os
import shutil

import pytest

from services.local import TOY_JOB
from services.settings import Settings

# The service's default entry, unless QSGRPO_TEST_TRAINING_ENTRY names another (module:function).
ENTRY = os.environ.get("QSGRPO_TEST_TRAINING_ENTRY", Settings().training_entry)


@pytest.mark.slow
def test_toy_job_runs_to_completion_through_the_api(api_factory, toy_cache):
    api = api_factory(training_entry=ENTRY)
    policy_cache = api.data_root / ".cache" / "policy"  # TOY_JOB's policy.cache_dir, under the data root
    shutil.copytree(toy_cache, policy_cache)
    given = (policy_cache / "tiny" / "manifest.json").read_bytes()
    with api.client() as client:
        created = client.post("/jobs", json=TOY_JOB)
        assert created.status_code == 201, created.text
        job_id = created.json()["id"]
        done = api.wait_for_state(client, job_id, {"succeeded", "failed", "cancelled"}, timeout_s=540)
        series = client.get(f"/jobs/{job_id}/metrics").json()["series"]
        page = client.get(f"/jobs/{job_id}/dashboard")
        deleted = api.delete_job(client, job_id)
        gone = client.get(f"/jobs/{job_id}")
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
    assert deleted.status_code == 204 and gone.status_code == 404, deleted.text
    # the driver found the policy where the job's relative cache_dir points, and built no other (and the
    # delete left the files)
    assert sorted(api.data_root.rglob("manifest.json")) == [policy_cache / "tiny" / "manifest.json"]
    assert (policy_cache / "tiny" / "manifest.json").read_bytes() == given
