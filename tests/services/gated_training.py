"""The fake training loop (tests/services/fake_training.py) behind a start gate.

The job driver imports its training entry before it marks the job `running` and records its pid
(services/driver.py `main`), so importing this module holds a driver exactly where a slow start
(imports, `ray.init`) holds it: it waits until the file named by FAKE_START_GATE exists (no wait
where that variable is unset).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from tests.services.fake_training import run_training

__all__ = ["run_training"]

_gate = os.environ.get("FAKE_START_GATE")
while _gate and not Path(_gate).exists():
    time.sleep(0.05)
