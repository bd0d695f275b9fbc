"""The FastAPI application: wiring only (settings, registry, launcher, middleware, error mapping).

`create_app(settings=None)` builds nothing but the app object; the settings (from the environment
unless given), the Redis registry and the launcher are built on first use and kept on `app.state`,
so importing this module or creating the app reads no environment and opens no connection.

`BearerAuth` answers 401 to a request without the token on any path but the probes
(`routes.OPEN_PATHS`: /healthz, /livez) before its body is read (found by
tests/reliability/test_api_fuzz.py: FastAPI parses a JSON body before it runs dependencies, so
an unauthenticated POST with malformed JSON got a 422 instead of a 401).

Errors map to structured responses: unknown job 404, state conflict 409, a body over
`QSGRPO_MAX_BODY_BYTES` 413 (checked on Content-Length before anything is read, and again while
the body streams in), a registry or cluster that is unreachable after retries 503. Validation
errors keep FastAPI's 422 shape (`detail: [{loc, msg, type, input, ctx}]`), which names the field;
`json_safe` makes every error JSON-encodable first (found by tests/reliability/test_api_fuzz.py:
FastAPI's default handler echoed a lone surrogate or a non-finite number from the body back in
`input` and failed to encode it, a 500): strings that UTF-8 cannot encode keep their escapes,
non-finite floats become the strings "nan"/"inf"/"-inf", long inputs are cut to `MAX_ECHO_CHARS`
and nesting below `MAX_ECHO_DEPTH` levels becomes "..." (a body nested 500 levels deep, about 1 KB,
ran out of recursion while its 422 was encoded: a 500).
"""
from __future__ import annotations

import logging
import math
from typing import Any, Callable

import redis
from fastapi import FastAPI, HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from services.launcher import ClusterUnavailable, JobConflict, JobService, LaunchError, NoLogs, make_launcher
from services.registry import JobNotFound, JobRegistry
from services.routes import OPEN_PATHS, UNAUTHORIZED, health_router, jobs_router, meta_router, token_matches
from services.settings import Settings, get_settings

log = logging.getLogger(__name__)
MAX_ECHO_CHARS = 200
MAX_ECHO_DEPTH = 8


class BodySizeLimit:
    """ASGI middleware: 413 for request bodies larger than `max_bytes()` bytes."""

    def __init__(self, app, max_bytes: Callable[[], int]):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.max_bytes()
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > limit):
            status = 413 if declared.isdigit() else 400
            response = JSONResponse({"detail": f"request body larger than {limit} bytes" if status == 413
                                     else "invalid Content-Length"}, status_code=status)
            return await response(scope, receive, send)
        received = 0

        async def limited_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise HTTPException(413, f"request body larger than {limit} bytes")
            return message

        await self.app(scope, limited_receive, send)


class BearerAuth:
    """ASGI middleware: 401 for every HTTP request but those to `open_paths` without the token."""

    def __init__(self, app, settings: Callable[[], Settings], open_paths: frozenset[str] = OPEN_PATHS):
        self.app = app
        self.settings = settings
        self.open_paths = open_paths

    async def __call__(self, scope, receive, send):
        settings = self.settings()
        if scope["type"] != "http" or scope["path"] in self.open_paths or settings.api_token is None:
            return await self.app(scope, receive, send)
        header = dict(scope["headers"]).get(b"authorization", b"")
        scheme, _, token = header.partition(b" ")  # as fastapi.security.HTTPBearer splits it
        if not (scheme.lower() == b"bearer" and token_matches(settings, token)):
            response = JSONResponse({"detail": UNAUTHORIZED}, status_code=401, headers={"WWW-Authenticate": "Bearer"})
            return await response(scope, receive, send)
        await self.app(scope, receive, send)


class Services:
    """Lazily built settings, registry and job service of one app."""

    def __init__(self, settings: Settings | None):
        self._settings = settings
        self._jobs: JobService | None = None

    @property
    def settings(self) -> Settings:
        if self._settings is None:
            self._settings = get_settings()
        return self._settings

    @property
    def jobs(self) -> JobService:
        if self._jobs is None:
            s = self.settings
            self._jobs = JobService(JobRegistry.from_url(s.redis_url, s.redis_prefix), make_launcher(s),
                                    queued_grace_s=s.queued_grace_s)
        return self._jobs


def _error(status: int) -> Callable:
    async def handler(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=status)
    return handler


async def _launch_failed(request: Request, exc: LaunchError) -> JSONResponse:
    """503; where the job was registered before its launch failed, the body names it (`id`), as a 201
    would: found by review, a client retrying the same body met its own job's out_dir claim (422),
    and one with no out_dir left another failed job on each try, neither told which job it had made."""
    body = {"detail": str(exc), **({} if exc.job_id is None else {"id": exc.job_id})}
    headers = {} if exc.job_id is None else {"Location": f"/jobs/{exc.job_id}"}
    return JSONResponse(body, status_code=503, headers=headers)


def json_safe(value: Any, depth: int = 0) -> Any:
    """`value` with every string UTF-8-encodable and cut to `MAX_ECHO_CHARS` (bytes, a body of another
    content type, decoded with escapes first), every float finite, and dicts and lists nested deeper
    than `MAX_ECHO_DEPTH` replaced by "..."; other types pass as they are."""
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value[:4 * MAX_ECHO_CHARS]).decode("utf-8", "backslashreplace")
    if isinstance(value, str):
        text = value.encode("utf-8", "backslashreplace").decode("utf-8")
        return text if len(text) <= MAX_ECHO_CHARS else text[:MAX_ECHO_CHARS] + "..."
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, (dict, list, tuple)) and depth >= MAX_ECHO_DEPTH:
        return "..."
    if isinstance(value, dict):
        return {json_safe(str(k)): json_safe(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v, depth + 1) for v in value]
    return value


async def _invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
    # Cut first (the body's input may be nested too deep to encode), encode what is not JSON (ctx
    # exceptions), then make the encoder's own strings safe.
    errors = [json_safe(jsonable_encoder(json_safe(e))) for e in exc.errors()]
    return JSONResponse({"detail": errors}, status_code=422)


async def _registry_down(request: Request, exc: Exception) -> JSONResponse:
    log.error("registry unavailable: %s", exc)
    return JSONResponse({"detail": f"job registry unavailable: {type(exc).__name__}"}, status_code=503)


def create_app(settings: Settings | None = None) -> FastAPI:
    # No unauthenticated docs: /openapi.json is served behind the token by `meta_router`.
    app = FastAPI(title="QS-GRPO job API", version="0.1.0", openapi_url=None, docs_url=None, redoc_url=None,
                  description="Post-training jobs (QS-GRPO) on a Ray cluster; state in Redis.")
    app.state.services = Services(settings)
    app.add_middleware(BodySizeLimit, max_bytes=lambda: app.state.services.settings.max_body_bytes)
    app.add_middleware(BearerAuth, settings=lambda: app.state.services.settings)  # outermost: runs first
    app.include_router(health_router)
    app.include_router(jobs_router)
    app.include_router(meta_router)
    app.add_exception_handler(RequestValidationError, _invalid_request)
    app.add_exception_handler(JobNotFound, _error(404))
    app.add_exception_handler(JobConflict, _error(409))
    app.add_exception_handler(LaunchError, _launch_failed)
    app.add_exception_handler(NoLogs, _error(404))
    app.add_exception_handler(ClusterUnavailable, _error(503))
    app.add_exception_handler(redis.exceptions.ConnectionError, _registry_down)
    app.add_exception_handler(redis.exceptions.TimeoutError, _registry_down)
    return app
