"""services.driver's parts that need no registry: the job config it trains, the error text it
records, its Ray gauges and the retry of its end record."""
from __future__ import annotations

import pytest
import redis

from qsgrpo.config import JobConfig
from services import driver


def test_a_redis_buffer_uses_the_services_redis():
    stored = JobConfig.model_validate({"buffer": {"backend": "redis"}}).model_dump(mode="json")
    assert driver.job_config(stored, "redis://svc:7000/0").buffer.url == "redis://svc:7000/0"


def test_an_error_keeps_the_end_of_a_long_traceback():
    """As much of the traceback's end as fits: the frame that raised, not a long cause's message."""
    def final(cause):
        raise ValueError("short") from cause

    try:
        try:
            raise KeyError("y" * 10000)
        except KeyError as cause:
            final(cause)
    except ValueError as exc:
        text = driver.error_text(exc)
    assert text.startswith("ValueError: short") and "in final" in text


def test_ray_gauges_are_tagged_with_the_job_id_and_name_and_a_flush_waits_one_and_a_half_intervals(monkeypatch):
    import ray

    class Gauge:
        made: list = []

        def __init__(self, name, description, tag_keys):
            self.name, self.tag_keys, self.values = name, tag_keys, []
            Gauge.made.append(self)

        def set(self, value, tags):
            self.values.append((value, tags))

    sink = driver.RayMetrics("j1", "name1")
    sink._gauge_cls = Gauge
    sink.emit(1, {"reward": 0.5})
    assert {g.name: g.values for g in Gauge.made}["qsgrpo_reward"] == [(0.5, {"job_id": "j1", "job_name": "name1"})]
    slept = []
    monkeypatch.setattr(driver.time, "sleep", slept.append)
    sink.flush()
    assert slept == [1.5 * max(ray._config.metrics_report_interval_ms(), 1000) / 1000]


@pytest.mark.parametrize("error", [redis.exceptions.TimeoutError, redis.exceptions.ConnectionError])
def test_the_end_record_is_retried_through_an_outage_or_a_partition_for_ten_minutes(monkeypatch, error):
    assert driver.END_RECORD_S == 600.0  # the module docstring's 10 min
    monkeypatch.setattr(driver.time, "sleep", lambda s: None)
    tries = []

    def call():
        tries.append(1)
        if len(tries) == 1:
            raise error("gone")
        return "ok"

    assert driver.persist("x", call, budget_s=5) == "ok" and len(tries) == 2
