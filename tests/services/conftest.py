"""Live fixtures for the service tests: the API as a real uvicorn process on 127.0.0.1, against
the session's Ray head (`ray_head`) and real Redis (`redis_server`), both from tests/conftest.py,
started with the functions of `services.local` (the README's quick start).

- `api_factory` (module): starts `python -m services` against that Ray head and Redis with its
  own key prefix and data root; `api.restart()` kills (SIGKILL) and restarts it on the same port.
"""
from __future__ import annotations

import os
import secrets
import time
import uuid
from pathlib import Path

import httpx
import pytest

from services.local import free_port, start_api
from tests.services.clusters import RayHead

FAKE_ENTRY = "tests.services.fake_training:run_training"


class Api:
    """A live API process; `client()` talks to it with (or without) the token."""

    def __init__(self, env: dict[str, str], port: int, log: Path, token: str, data_root: Path):
        self.env, self.port, self.log, self.token, self.data_root = env, port, log, token, data_root
        self.child = start_api(env, "127.0.0.1", port, log)

    @property
    def url(self) -> str:
        return self.child.url

    def client(self, token: str | None = "default") -> httpx.Client:
        token = self.token if token == "default" else token
        headers = {"Authorization": f"Bearer {token}"} if token is not None else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)

    def restart(self) -> None:
        self.child.proc.kill()
        self.child.proc.wait(timeout=10)
        self.child = start_api(self.env, "127.0.0.1", self.port, self.log)

    def stop(self) -> None:
        self.child.stop(timeout_s=10)

    @staticmethod
    def wait_exited(pid: int, timeout_s: float = 30.0) -> None:
        """Until process `pid` (a driver) is gone: exited, and reaped rather than left a zombie."""
        deadline = time.monotonic() + timeout_s
        while os.path.exists(f"/proc/{pid}"):
            assert time.monotonic() < deadline, open(f"/proc/{pid}/status").read().splitlines()[:3]
            time.sleep(0.1)

    @staticmethod
    def delete_job(client: httpx.Client, job_id: str, timeout_s: float = 60.0) -> httpx.Response:
        """DELETE /jobs/{id}, asked again while the answer is the 409 of a driver still exiting after its
        job's end; the last reply."""
        deadline = time.monotonic() + timeout_s
        while (reply := client.delete(f"/jobs/{job_id}")).status_code == 409:
            assert "delete it once the driver exits" in reply.json()["detail"] and time.monotonic() < deadline, \
                reply.text
            time.sleep(0.2)
        return reply

    def wait_for_state(self, client: httpx.Client, job_id: str, states: set[str], timeout_s: float = 90.0) -> dict:
        """Poll GET /jobs/{id} until its state is one of `states`; the last body otherwise fails the test."""
        deadline = time.monotonic() + timeout_s
        body: dict = {}
        while time.monotonic() < deadline:
            reply = client.get(f"/jobs/{job_id}")
            assert reply.status_code == 200, reply.text
            body = reply.json()
            if body["state"] in states:
                return body
            time.sleep(0.25)
        raise AssertionError(f"job {job_id} not in {states} after {timeout_s} s: {body}")


@pytest.fixture(scope="module")
def api_factory(request, redis_server, tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("api")
    started: list[Api] = []

    def make(training_entry: str = FAKE_ENTRY, ray: bool = True, head: RayHead | None = None, **settings: str) -> Api:
        """An API on `head` (default: the session's Ray head), or (ray=False) on a Ray address where
        nothing listens."""
        data_root = tmp_path / f"data{len(started)}"
        data_root.mkdir()
        token = secrets.token_urlsafe(16)
        if ray:
            head = head or request.getfixturevalue("ray_head")
            ray_env, ray_address = head.env(), head.address
        else:
            ray_env, ray_address = dict(os.environ), f"http://127.0.0.1:{free_port()}"
        env = {**ray_env, "QSGRPO_REDIS_URL": redis_server, "QSGRPO_API_TOKEN": token,
               "QSGRPO_REDIS_PREFIX": f"test-{uuid.uuid4().hex[:8]}", "QSGRPO_DATA_ROOT": str(data_root),
               "QSGRPO_RAY_ADDRESS": ray_address, "QSGRPO_TRAINING_ENTRY": training_entry,
               "QSGRPO_MAX_BODY_BYTES": "16384", **settings}
        api = Api(env, free_port(), tmp_path / f"api{len(started)}.log", token, data_root)
        started.append(api)
        return api

    yield make
    for api in started:
        api.stop()


@pytest.fixture(scope="module")
def api(api_factory) -> Api:
    """An API on the session's Ray head, running the fake training loop."""
    return api_factory()
