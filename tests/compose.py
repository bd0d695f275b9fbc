"""The Compose command of this machine, for the tests that validate docker-compose.yml."""
from __future__ import annotations

import shutil
import subprocess


def compose_command() -> list[str] | None:
    """`docker-compose` (v1, Debian's package, what .ci/run installs), else the `docker compose` v2
    plugin (what the README uses), else None."""
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
        if probe.returncode == 0:
            return ["docker", "compose"]
    return None


COMPOSE = compose_command()
NO_COMPOSE = "neither docker-compose nor the docker compose plugin is installed (apt-get install -y docker-compose)"
