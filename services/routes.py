"""HTTP routes of the job API: validate, delegate to `JobService`, shape the response (STYLE 10).

Every route but the probes `/healthz` (readiness: Redis answers) and `/livez` (liveness: the
server answers; it asks nothing of Redis or Ray) requires `Authorization: Bearer
<QSGRPO_API_TOKEN>` when a token is configured, `/openapi.json` included (401 otherwise,
compared in constant time by `token_matches`). `services.app.BearerAuth` refuses such requests
before their body is read; the `require_token` dependency here declares the scheme in the OpenAPI
schema and checks again.
The `POST /jobs` body is `JobConfig`; its paths are then confined to the data root (422 naming
the field, `services.paths`).
"""
from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from qsgrpo.config import JobConfig
from services.dashboard import render_dashboard
from services.launcher import LOG_TAIL_BYTES, JobService
from services.paths import confine_job_config, out_dir_taken
from services.registry import JobState, OutDirTaken, new_job_id
from services.schemas import Health, JobCreated, JobDetail, JobList, JobSummary, Liveness, MetricsSeries
from services.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="QSGRPO_API_TOKEN")


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.services.settings


def get_jobs(request: Request) -> JobService:
    return request.app.state.services.jobs


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
JobsDep = Annotated[JobService, Depends(get_jobs)]
JobId = Annotated[str, Path(pattern=r"^[0-9a-f]{12}$", description="Job id from POST /jobs.")]


UNAUTHORIZED = "missing or invalid bearer token"


def token_matches(settings: Settings, given: str | bytes) -> bool:
    """Whether `given` is the configured token (always True when auth is off); constant time."""
    if settings.api_token is None:
        return True
    given = given.encode("utf-8", "surrogateescape") if isinstance(given, str) else given
    return hmac.compare_digest(given, settings.api_token.get_secret_value().encode())


def require_token(settings: SettingsDep,
                  credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """401 unless auth is off or the bearer token equals the configured one."""
    if not token_matches(settings, credentials.credentials if credentials else ""):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, UNAUTHORIZED, headers={"WWW-Authenticate": "Bearer"})


OPEN_PATHS = frozenset({"/healthz", "/livez"})  # the probes: no token, nothing but their status
health_router = APIRouter()
meta_router = APIRouter(dependencies=[Depends(require_token)], include_in_schema=False)
jobs_router = APIRouter(prefix="/jobs", tags=["jobs"], dependencies=[Depends(require_token)],
                        responses={401: {"description": "Missing or invalid bearer token"}})


@health_router.get("/healthz", response_model=Health, responses={503: {"model": Health}})
def healthz(jobs: JobsDep):
    try:
        redis_ok = jobs.registry.ping(retry=False)
    except Exception:
        redis_ok = False
    body = Health(status="ok" if redis_ok else "degraded", redis=redis_ok)
    return JSONResponse(body.model_dump(), status_code=200 if redis_ok else 503)


@health_router.get("/livez", response_model=Liveness)
def livez() -> Liveness:
    """200 while the server answers requests, whatever Redis and Ray are doing: a liveness probe on
    /healthz restarted the API through a Redis outage, which a restart cannot mend. A plain `def`, so
    it runs in the thread pool the other routes run in and stops answering when they cannot."""
    return Liveness(status="ok")


@jobs_router.post("", status_code=status.HTTP_201_CREATED, response_model=JobCreated,
                  responses={400: {"description": "Body is not UTF-8 text, or a bad Content-Length"},
                             413: {"description": "Body too large"},
                             503: {"description": "Cannot launch; a job registered first stays, failed and "
                                                  "resumable, and `id` (and the Location header) name it"}})
def create_job(config: JobConfig, settings: SettingsDep, jobs: JobsDep) -> JobCreated:
    job_id = new_job_id()
    confined, errors = confine_job_config(config, settings.data_root, job_id)
    if errors:
        raise RequestValidationError(errors)
    try:
        record = jobs.submit(confined, job_id)
    except OutDirTaken as taken:
        raise RequestValidationError([out_dir_taken(config.out_dir, taken, config.policy.cache_dir)]) from None
    return JobCreated(id=record.id, state=record.state, submission_id=record.submission_id)


@jobs_router.get("", response_model=JobList)
def list_jobs(jobs: JobsDep, limit: Annotated[int, Query(ge=1, le=1000)] = 100,
              offset: Annotated[int, Query(ge=0, le=10**9)] = 0,  # Redis indexes are int64
              state: Annotated[list[JobState] | None, Query(
                  description="Only jobs in these states (repeat it for several); `offset` counts those only.")] = None
              ) -> JobList:
    """Jobs newest first."""
    return JobList(jobs=[JobSummary.of(r) for r in jobs.list(limit, offset, None if state is None else set(state))])


@jobs_router.get("/{job_id}", response_model=JobDetail, responses={404: {"description": "No such job"}})
def get_job(job_id: JobId, jobs: JobsDep) -> JobDetail:
    return JobDetail.of(jobs.get(job_id))


@jobs_router.get("/{job_id}/metrics", response_model=MetricsSeries, responses={404: {"description": "No such job"}})
def get_metrics(job_id: JobId, jobs: JobsDep) -> MetricsSeries:
    return MetricsSeries(id=job_id, series=jobs.metrics(job_id))


@jobs_router.post("/{job_id}/cancel", response_model=JobDetail,
                  responses={404: {"description": "No such job"}, 409: {"description": "Already finished"}})
def cancel_job(job_id: JobId, jobs: JobsDep,
               force: Annotated[bool, Query(description="Also stop a running driver now.")] = False) -> JobDetail:
    return JobDetail.of(jobs.cancel(job_id, force=force))


@jobs_router.post("/{job_id}/resume", response_model=JobDetail,
                  responses={404: {"description": "No such job"},
                             409: {"description": "Not resumable, or another resume took the job first"},
                             503: {"description": "Cannot launch"}})
def resume_job(job_id: JobId, jobs: JobsDep) -> JobDetail:
    return JobDetail.of(jobs.resume(job_id))


@jobs_router.delete("/{job_id}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
                    responses={404: {"description": "No such job"},
                               409: {"description": "Queued or running, or its driver has not exited yet"}})
def delete_job(job_id: JobId, jobs: JobsDep) -> Response:
    """Remove a finished job: its record, metrics series, out_dir claim, high-quality buffer and the Ray
    cluster's records of its submissions. Its files (the out_dir, the drivers' logs) stay on disk."""
    jobs.delete(job_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


MAX_LOG_TAIL = 1 << 20  # bytes of a driver log one request returns at most
Attempt = Annotated[int | None, Query(ge=1, le=10**6, description="Attempt (default: the latest).")]
Tail = Annotated[int, Query(ge=1, le=MAX_LOG_TAIL, description="Bytes from the log's end.")]


@jobs_router.get("/{job_id}/logs", response_class=PlainTextResponse,
                 responses={404: {"description": "No such job, no such attempt, or no log of it"},
                            503: {"description": "The Ray cluster did not answer"}})
def job_logs(job_id: JobId, jobs: JobsDep, attempt: Attempt = None, tail: Tail = LOG_TAIL_BYTES) -> PlainTextResponse:
    """The end of an attempt's driver log (Ray's job log, or the subprocess launcher's log file)."""
    return PlainTextResponse(jobs.logs(job_id, attempt, tail))


@jobs_router.get("/{job_id}/dashboard", response_class=HTMLResponse, responses={404: {"description": "No such job"}})
def dashboard(job_id: JobId, jobs: JobsDep) -> HTMLResponse:
    record = jobs.get(job_id)
    return HTMLResponse(render_dashboard(record, jobs.metrics(job_id)))


@meta_router.get("/openapi.json")
def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())
