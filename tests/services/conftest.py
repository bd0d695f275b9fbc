"""Live fixtures for the service tests: a real Ray head, real Redis (`redis_server` from
tests/conftest.py), and the API as a real uvicorn process on 127.0.0.1, all started with the
functions of `services.local` (the README's quick start).

- `ray_head` (session): `ray start --head --block` with token auth (a random RAY_AUTH_TOKEN), its
  GCS on a free port (not 6379), every other Ray port free, in a short temp dir; fast metrics
  reporting and no drain at shutdown. Training drivers it runs use `FAKE_ITER_S` per iteration.
- `local_ray` (module): a local Ray in this process (`address="local"`, 2 CPUs, no dashboard,
  namespace `qsgrpo-tests`; its GCS takes a random free port, never Redis's 6379), workers
  importing this checkout single-threaded. The first module that asks starts it, for the whole
  session (a cluster start and stop cost about 10 s of this 2-core machine each); after
  every module, each actor it left under a name and each placement group it left is removed, and
  the fixture waits until all 2 CPUs are free again, so each module starts on an empty cluster.
- `api_factory` (module): starts `python -m services` against that Ray head and Redis with its
  own key prefix and data root; `api.restart()` kills (SIGKILL) and restarts it on the same port.
"""
from __future__ import annotations

import os
import secrets
import shutil
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import pytest

from services.local import Child, free_port, start_api, start_ray_head

REPO = Path(__file__).resolve().parents[2]
FAKE_ENTRY = "tests.services.fake_training:run_training"
FAKE_ITER_S = 0.3


class RayHead:
    def __init__(self, child: Child, token: str, log: Path):
        self.child, self.token, self.log = child, token, log

    @property
    def address(self) -> str:
        return self.child.url

    def env(self) -> dict[str, str]:
        return {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": self.token}


LOCAL_RAY_CPUS = 2


@pytest.fixture(scope="session")
def _local_ray_session():
    import ray

    started = time.perf_counter()
    env = {"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "VLLM_LOGGING_LEVEL": "WARNING"}
    ray.init(address="local", num_cpus=LOCAL_RAY_CPUS, include_dashboard=False, log_to_driver=False,
             namespace="qsgrpo-tests", runtime_env={"env_vars": env})
    print(f"ray.init: {time.perf_counter() - started:.1f} s, GCS {ray.get_runtime_context().gcs_address}")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_ray(_local_ray_session):
    yield
    empty_local_ray()


def empty_local_ray(timeout_s: float = 60.0) -> None:
    """Kill every named actor and remove every placement group still on the local Ray, then wait
    until all its CPUs are free (a kill and a removal are released asynchronously)."""
    import ray
    from ray.util.placement_group import PlacementGroup, remove_placement_group

    for name in ray.util.list_named_actors():
        try:
            ray.kill(ray.get_actor(name))
        except ValueError:  # gone meanwhile
            pass
    for group_id, group in ray.util.placement_group_table().items():
        if group["state"] != "REMOVED":
            remove_placement_group(PlacementGroup(ray.PlacementGroupID(bytes.fromhex(group_id))))
    deadline = time.monotonic() + timeout_s
    while ray.available_resources().get("CPU", 0.0) < LOCAL_RAY_CPUS:
        assert time.monotonic() < deadline, f"the local Ray still holds CPUs: {ray.available_resources()}"
        time.sleep(0.1)


def head_env(token: str) -> dict[str, str]:
    """The environment of a test Ray head: token auth, fast metrics, no drain, fake-training pace."""
    return {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token, "FAKE_TRAINING_ITER_S": str(FAKE_ITER_S),
            "RAY_metrics_report_interval_ms": "1000", "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",
            "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="session")
def ray_head():
    temp = Path(tempfile.mkdtemp(prefix="qsr", dir="/tmp"))  # short: Ray's socket paths are length-limited
    token = secrets.token_hex(16)
    log = temp / "ray-head.log"
    child = start_ray_head(free_port(), free_port(), head_env(token), log, temp_dir=temp / "r", num_cpus=2)
    try:
        yield RayHead(child, token, log)
    finally:
        child.stop()
        shutil.rmtree(temp, ignore_errors=True)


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
