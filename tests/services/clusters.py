"""The Ray clusters of the tests: a token-authenticated head (`RayHead`, `head_env`, used by the
session's `ray_head` fixture in tests/conftest.py and by tests that start heads of their own) and
the clean-up of the session's local Ray between modules (`empty_local_ray`)."""
from __future__ import annotations

import os
import time
from pathlib import Path

from services.local import Child

REPO = Path(__file__).resolve().parents[2]
FAKE_ITER_S = 0.3  # seconds per iteration of the fake training loop (tests/services/fake_training.py)
LOCAL_RAY_CPUS = 2


class RayHead:
    def __init__(self, child: Child, token: str, log: Path):
        self.child, self.token, self.log = child, token, log

    @property
    def address(self) -> str:
        return self.child.url

    def env(self) -> dict[str, str]:
        return {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": self.token}


def head_env(token: str) -> dict[str, str]:
    """The environment of a test Ray head: token auth, fast metrics, no drain, fake-training pace."""
    return {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token, "FAKE_TRAINING_ITER_S": str(FAKE_ITER_S),
            "RAY_metrics_report_interval_ms": "1000", "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",
            "OMP_NUM_THREADS": "1"}


def local_ray_env() -> dict[str, str]:
    """The local Ray's workers import this checkout, single-threaded."""
    return {"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "VLLM_LOGGING_LEVEL": "WARNING"}


def empty_local_ray(timeout_s: float = 60.0) -> None:
    """Kill every named actor and remove every placement group still on the local Ray, then wait
    until all its CPUs are free (a kill and a removal are released asynchronously)."""
    import ray
    from ray.util.placement_group import PlacementGroup

    from services.ray_backend import remove_group

    for name in ray.util.list_named_actors():
        try:
            ray.kill(ray.get_actor(name))
        except ValueError:  # gone meanwhile
            pass
    for group_id, group in ray.util.placement_group_table().items():
        if group["state"] != "REMOVED":
            remove_group(PlacementGroup(ray.PlacementGroupID(bytes.fromhex(group_id))),
                         placed=group["state"] == "CREATED")
    deadline = time.monotonic() + timeout_s
    while ray.available_resources().get("CPU", 0.0) < LOCAL_RAY_CPUS:
        assert time.monotonic() < deadline, f"the local Ray still holds CPUs: {ray.available_resources()}"
        time.sleep(0.1)
