"""Request and response bodies of the job API (STYLE 10: separate request and response models).

The request body of `POST /jobs` is `qsgrpo.config.JobConfig` itself (STYLE 6: the same model
validates the YAML file, the CLI and the API), so it is not redefined here. Responses are built
from registry records and never expose anything the registry does not hold.
"""
from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from pydantic import BaseModel, Field

from services.registry import JobRecord, JobState


def _time(epoch: float | None) -> datetime | None:
    return None if epoch is None else datetime.fromtimestamp(epoch, tz=timezone.utc)


class JobCreated(BaseModel):
    id: str = Field(description="Job id: use it in /jobs/{id}.")
    state: JobState
    submission_id: str | None = Field(description="The Ray job submission id of the driver.")


class JobSummary(BaseModel):
    id: str
    name: str
    state: JobState
    step: int = Field(description="Last completed iteration.")
    iterations: int = Field(description="Iterations the job will run.")
    created_at: datetime
    updated_at: datetime

    @classmethod
    def of(cls, record: JobRecord) -> "JobSummary":
        return cls(id=record.id, name=record.name, state=record.state, step=record.step,
                   iterations=record.iterations, created_at=_time(record.created_at),
                   updated_at=_time(record.updated_at))


class JobDetail(JobSummary):
    metrics: dict[str, Any] = Field(description="Metrics of the last completed iteration.")
    error: str | None = Field(description="Why the job failed, when it did.")
    summary: dict[str, Any] | None = Field(description="The training loop's final summary.")
    submission_id: str | None
    attempts: int = Field(description="Driver submissions so far (1 + resumes).")
    cancel_requested: bool
    driver_pid: int | None = Field(description="Process id of the job's driver on its Ray node.")
    started_at: datetime | None
    finished_at: datetime | None
    config: dict[str, Any] = Field(description="The job config with its paths resolved in the data root.")

    @classmethod
    def of(cls, record: JobRecord) -> "JobDetail":
        return cls(**JobSummary.of(record).model_dump(), metrics=record.metrics, error=record.error,
                   summary=record.summary, submission_id=record.submission_id, attempts=record.attempts,
                   cancel_requested=record.cancel_requested, driver_pid=record.driver_pid,
                   started_at=_time(record.started_at),
                   finished_at=_time(record.finished_at), config=record.config)


class JobList(BaseModel):
    jobs: list[JobSummary]


class MetricsSeries(BaseModel):
    id: str
    series: list[dict[str, Any]] = Field(description="One entry per completed iteration, ordered by step.")


class Health(BaseModel):
    status: str
    redis: bool


class Liveness(BaseModel):
    status: str
