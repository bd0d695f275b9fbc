"""A stand-in for the training loop (`qsgrpo.loop.run_training`) in the service tests.

It is a fake of a *different* component: these tests are about the control plane (HTTP, registry,
Ray job submission, driver), so they need a loop with the same contract whose timing and metrics
are known exactly. Contract kept: `run_training(config, *, resume, on_iteration, should_stop, on_resume)`;
should_stop() is checked between iterations (cancel returns {"state": "cancelled"}); a checkpoint
(`checkpoint.json`, the last completed step) is written into `config.out_dir` every iteration, after
its on_iteration as in the real loop, and `resume=True` continues after it, calling `on_resume(step)`
first. Iteration time: FAKE_TRAINING_ITER_S seconds (default 0.2).
A job whose name starts with "fail" raises at step 2. Metrics of step s are `expected_metrics(s)`.
Each step prints `fake training: step s` (what GET /jobs/{id}/logs shows of the driver).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from qsgrpo.checkpoint import write_atomic


def expected_metrics(step: int) -> dict:
    return {
        "reward_mean": 1.0 - 1.0 / (step + 1),
        "reward_max": 1.0 - 0.25 / (step + 1),
        "kl_mean": 0.01 * step,
        "buffer_size": 2 * step,
        "buffer_hits": step // 2,
        "loss": float("nan") if step == 1 else 0.5 / step,
        **({"grad_norm": 1.0 / step} if step <= 3 else {}),  # not reported later (an update's steps all skipped)
    }


def run_training(config, *, resume=False, on_iteration=None, should_stop=None, on_resume=None) -> dict:
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / "checkpoint.json"
    start = json.loads(checkpoint.read_text())["step"] if resume and checkpoint.exists() else 0
    if resume and on_resume is not None:
        on_resume(start)
    delay = float(os.environ.get("FAKE_TRAINING_ITER_S", "0.2"))
    for step in range(start + 1, config.iterations + 1):
        if should_stop is not None and should_stop():
            return {"state": "cancelled", "step": step - 1}
        time.sleep(delay)
        if config.name.startswith("fail") and step == 2:
            raise RuntimeError(f"injected failure at step {step}")
        # The real loop's order (qsgrpo/loop.py): metrics out (the driver records them), then the
        # checkpoint, so a checkpoint never names a step the registry lacks. The other way round, a driver
        # killed between the two (tests/reliability/test_ray_head_restart.py) resumed past a step whose
        # metrics were never recorded.
        if on_iteration is not None:
            on_iteration(step, expected_metrics(step))
        print(f"fake training: step {step}", flush=True)
        # atomically, as the real loop writes its files: a driver SIGKILLed mid-write left an empty one
        write_atomic(checkpoint, json.dumps({"step": step}))
    return {"state": "succeeded", "steps": config.iterations, "resumed_from": start, "pid": os.getpid()}
