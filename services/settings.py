"""Service settings, read from `QSGRPO_*` environment variables when first asked for (STYLE 10).

Nothing is read at import time: `get_settings()` builds the settings on first use and caches them;
`Settings.from_env(environ)` builds them from any mapping (tests, the local launcher). A plain
pydantic model over `os.environ` rather than pydantic-settings, which is not a project dependency.

| variable                | default                    | meaning                                              |
|-------------------------|----------------------------|------------------------------------------------------|
| QSGRPO_REDIS_URL        | redis://127.0.0.1:6379/0   | the job registry (and the jobs' Redis buffer)        |
| QSGRPO_REDIS_PREFIX     | qsgrpo                     | namespace of every registry key                      |
| QSGRPO_API_TOKEN        | unset                      | bearer token (visible ASCII); auth is on when set    |
| QSGRPO_HOST             | 127.0.0.1                  | API bind address (never 0.0.0.0 unless configured)   |
| QSGRPO_PORT             | 8000                       | API port                                             |
| QSGRPO_DATA_ROOT        | ./data                     | every path in a job config must resolve inside it    |
| QSGRPO_RAY_ADDRESS      | http://127.0.0.1:8265      | Ray dashboard / job-submission address               |
| QSGRPO_RAY_TIMEOUT_S    | 10                         | a Ray job-SDK call that takes longer gives up        |
| QSGRPO_QUEUED_GRACE_S   | 120                        | a queued job with no driver to find fails after this |
| QSGRPO_MAX_BODY_BYTES   | 65536                      | larger request bodies get 413 before parsing         |
| QSGRPO_LAUNCHER         | ray                        | `ray` (job submission) or `subprocess` (no Ray)      |
| QSGRPO_TRAINING_ENTRY   | qsgrpo.run:run_training    | `module:function` the job driver runs                |

`QSGRPO_TRAINING_ENTRY` is operator configuration (like the Ray address), never a job field: a job
body cannot choose what code runs (issue 7). The Ray token is Ray's own `RAY_AUTH_TOKEN`.
"""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal, Mapping

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator

from qsgrpo.config import check_redis_url

ENV_PREFIX = "QSGRPO_"


class Settings(BaseModel):
    # Errors never echo an input: the Redis URL holds a password and api_token is one.
    model_config = ConfigDict(extra="forbid", frozen=True, hide_input_in_errors=True)

    redis_url: str = Field("redis://127.0.0.1:6379/0", description="Redis URL of the job registry.")
    redis_prefix: str = Field("qsgrpo", pattern=r"^[A-Za-z0-9_.:-]+$", description="Registry key namespace.")
    api_token: SecretStr | None = Field(None, description="Bearer token; auth is on exactly when set.")
    host: str = Field("127.0.0.1", description="API bind address.")
    port: int = Field(8000, ge=1, le=65535, description="API port.")
    data_root: Path = Field(Path("data"), validate_default=True,
                            description="Job paths must resolve inside this directory.")
    ray_address: str = Field("http://127.0.0.1:8265", description="Ray dashboard / job-submission address.")
    ray_timeout_s: float = Field(10.0, gt=0, le=600, allow_inf_nan=False,
                                 description="Time limit of one Ray job-SDK call (submit, stop, status).")
    queued_grace_s: float = Field(
        120.0, gt=0, le=86400, allow_inf_nan=False,
        description="A queued job whose driver the launcher cannot find (or that was never submitted) is failed "
                    "this long after its last launch; longer than ray_timeout_s, the most a submission takes.")
    max_body_bytes: int = Field(65536, ge=1024, le=16 * 2**20, description="Request-body limit (413 above).")
    launcher: Literal["ray", "subprocess"] = Field("ray", description="How a job's driver is started.")
    training_entry: str = Field(
        "qsgrpo.run:run_training",
        pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$",
        description="`module:function` the job driver calls with the job config.",
    )

    @field_validator("api_token", mode="before")
    @classmethod
    def _token_is_none_or_visible_ascii(cls, value: object) -> object:
        """None for an empty token; otherwise it must be visible ASCII. A client's header carries it
        byte for byte, which the middleware compares as bytes and FastAPI as Latin-1 text: a token
        with another character could match neither, and every request was a 401 (found by review)."""
        if value in ("", None):
            return None
        text = value.get_secret_value() if isinstance(value, SecretStr) else value
        if isinstance(text, str) and not all("!" <= c <= "~" for c in text):
            raise ValueError("api_token must be visible ASCII (no spaces, no other characters): an HTTP "
                             "header carries it byte for byte")
        return value

    @field_validator("redis_url")
    @classmethod
    def _parsable_redis_url(cls, value: str) -> str:
        """Checked when the settings are built (the API and the driver build them at start), not at the
        first request: a password with `/` or `#` pasted into the URL unencoded made every route a 500."""
        return check_redis_url(value)

    @model_validator(mode="after")
    def _grace_outlasts_a_submission(self) -> "Settings":
        if self.queued_grace_s <= self.ray_timeout_s:
            raise ValueError(f"queued_grace_s ({self.queued_grace_s:g}) must exceed ray_timeout_s "
                             f"({self.ray_timeout_s:g}): a queued job's submission can take that long")
        return self

    @field_validator("data_root")
    @classmethod
    def _absolute_root(cls, value: Path) -> Path:
        return value.expanduser().resolve()

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "Settings":
        """Settings from `QSGRPO_<FIELD>` variables of `environ` (default: the process environment)."""
        environ = os.environ if environ is None else environ
        values = {name: environ[ENV_PREFIX + name.upper()]
                  for name in cls.model_fields if ENV_PREFIX + name.upper() in environ}
        return cls.model_validate(values)

    def to_env(self) -> dict[str, str]:
        """The `QSGRPO_*` variables that rebuild these settings (for child processes)."""
        env = {}
        for name in type(self).model_fields:
            value = getattr(self, name)
            if value is None:
                continue
            text = value.get_secret_value() if isinstance(value, SecretStr) else str(value)
            env[ENV_PREFIX + name.upper()] = text
        return env


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, built from the environment on first call."""
    return Settings.from_env()
