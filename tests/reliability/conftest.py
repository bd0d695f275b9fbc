"""Shared fixtures of the reliability tests (issue 7); helpers they import are in helpers.py.

- `figures` (function): a dict a test fills with the numbers it measured (writes/s, requests
  tried, 5xx seen, faults survived ...). At teardown it is printed and, when the environment
  variable QSGRPO_RELIABILITY_OUT names a directory, written there as `<test name>.json`; that is
  how `python -m tests.reliability.report` collects the figures of docs/RELIABILITY.md.
- `api_factory`: the live-service fixture of tests/services/conftest.py (a uvicorn API process on
  127.0.0.1), reused as it is; `ray_head` and `local_ray` come from tests/conftest.py.
"""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import pytest

from tests.reliability.helpers import OUT_ENV
from tests.services.conftest import api_factory  # noqa: F401


@pytest.fixture
def figures(request):
    values: dict = {}
    yield values
    if not values:
        return
    record = {"test": request.node.nodeid, **values}
    print(f"\nfigures {request.node.name}: {json.dumps(values)}", file=sys.stderr)
    out = os.environ.get(OUT_ENV)
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", request.node.name)
        (Path(out) / f"{name}.json").write_text(json.dumps(record, indent=2, sort_keys=True))
